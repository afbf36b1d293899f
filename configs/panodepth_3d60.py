"""PanoDepth on 3D60 (360D), the paper's setting, for GPUs.

  panojax-train --config panodepth_3d60 --workdir runs/3d60 \
      --config.data.root /data/3d60 \
      --config.data.train_list /data/3d60/splits/v1/3D60_train.txt \
      --config.data.val_list /data/3d60/splits/v1/3D60_val.txt \
      --config.data.test_list /data/3d60/splits/v1/3D60_test.txt

panojax ships no split lists (their licences do not say they may be copied): take the dataset's
own (github.com/VCL3D/3D60, `splits/`) or UniFuse's (github.com/alibaba/UniFuse-Unidirectional-
Fusion, `UniFuse/datasets/3d60_*.txt`); the reader takes either form (one path, or rgb and
depth columns, per line, relative to data.root). `panojax-check-data` with the same flags reads
every file before a long run.

256x512, N = 2 levels (D1 = 48, D2 = 24), M = 3 synthesised views at -0.24 / +0.24 / +0.4 m,
omega = (1, 0.02), Adam 2e-4 (coarse) / 5e-4 (stereo), batch 8, x0.5 every 30 epochs, 10 epochs
of the coarse net alone then 200 end to end. The paper reports on 360D (Table 1): Abs Rel 0.0456,
RMSE 0.1955, delta1 0.9830, delta2 0.9957, delta3 0.9984.
Epochs here are in steps: 360D has about 35,977 panoramas (train split ~ 34,679).
"""

from panojax.configs.base import base_config, paper_schedule

STEPS_PER_EPOCH = 34_679 // 8


def get_config(arg=None):
  c = base_config()
  c.data.name = "3d60"
  return paper_schedule(c, STEPS_PER_EPOCH)
