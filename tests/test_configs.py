"""Every shipped config (and variant) builds its model; the data fields are consistent."""

import importlib

import numpy as np
import pytest
from flax import nnx

from panojax.models import panodepth
from panojax.training import workdir as wd

CONFIGS = [("quickstart", None), ("quickstart", "sweep"), ("quickstart", "coarse_only"), ("tiny", None),
           ("tiny", "stereo"), ("panodepth_3d60", None), ("panodepth_stanford2d3d", None),
           ("stereo_3d60", None), ("stereo_3d60", "one_level"), ("stereo_3d60", "disparity")]


@pytest.mark.parametrize("name,arg", CONFIGS)
def test_config_builds(name, arg):
  c = importlib.import_module(f"configs.{name}").get_config(arg)
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0)))
  assert panodepth.num_params(model) > 0
  np.testing.assert_allclose(np.asarray(c.data.views, np.float32).reshape(-1, 3),
                             np.asarray(c.model.views, np.float32).reshape(-1, 3))
  wd.check_loop_config(c)
  assert c.train.num_steps > 0


def test_unknown_variant_is_refused():
  with pytest.raises(ValueError, match="unknown variant"):
    importlib.import_module("configs.quickstart").get_config("bogus")
