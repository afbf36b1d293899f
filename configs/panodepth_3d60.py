"""PanoDepth on 3D60 (360D), the paper's setting, for GPUs.

  python bin/train.py --config configs/panodepth_3d60.py --workdir runs/3d60 \
      --config.data.root=/data/3d60 --config.data.train_list=splits/3d60_train.txt \
      --config.data.val_list=splits/3d60_val.txt --config.data.test_list=splits/3d60_test.txt

256x512, N = 2 levels (D1 = 48, D2 = 24), M = 3 synthesised views at -0.24 / +0.24 / +0.4 m,
omega = (1, 0.02), Adam 2e-4 (coarse) / 5e-4 (stereo), batch 8, x0.5 every 30 epochs, 10 epochs
of the coarse net alone then 200 end to end. The paper reports on 360D (Table 1): Abs Rel 0.0456,
RMSE 0.1955, delta1 0.9830, delta2 0.9957, delta3 0.9984.
Epochs here are in steps: 360D has about 35,977 panoramas (train split ~ 34,679).
"""

from configs.base import base_config, paper_schedule

STEPS_PER_EPOCH = 34_679 // 8


def get_config(arg=None):
  c = base_config()
  c.data.name = "3d60"
  return paper_schedule(c, STEPS_PER_EPOCH)
