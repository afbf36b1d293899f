"""PanoDepth on Stanford2D3D (official fold 1), the paper's setting, for GPUs.

  panojax-train --config panodepth_stanford2d3d --workdir runs/s2d3d \
      --config.data.root /data/stanford2d3d --config.data.cache_dir /fast/disk/s2d3d-256

(`data.cache_dir`, optional: the 4096x2048 PNGs are decoded once, then read at 256x512.) The
area folders give the split; UniFuse's lists (`UniFuse/datasets/stanford2d3d_{train,test}.txt`
in github.com/alibaba/UniFuse-Unidirectional-Fusion, not shipped here) work too, with
--config.data.train_list and --config.data.test_list: validation is then every 10th panorama
of the training list.

Areas 1-4 and 6 train (1,040 panoramas), 5a + 5b test (373); 256x512 (resized, nearest for
depth); the settings of configs/panodepth_3d60.py otherwise. The paper reports (Table 1,
Stanford2D3D): Abs Rel 0.0972, RMSE 0.3747, delta1 0.9001, delta2 0.9701, delta3 0.9900; its
appendix table "one-stage vs two-stage" gives Abs Rel 0.1030 for PanoDepth (D1 = 48, D2 = 24)
and 0.1264 for CoordNet alone.
"""

from panojax.configs.base import base_config, paper_schedule

STEPS_PER_EPOCH = 1040 // 8


def get_config(arg=None):
  c = base_config()
  c.data.name = "stanford2d3d"
  return paper_schedule(c, STEPS_PER_EPOCH, checkpoint_epochs=5)
