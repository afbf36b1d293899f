"""PanoDepth on Matterport3D (UniFuse's 1024x512 panoramas and splits), for GPUs.

  panojax-train --config panodepth_matterport3d --workdir runs/mp3d \
      --config.data.root /data/matterport3d \
      --config.data.train_list lists/matterport3d_train.txt \
      --config.data.val_list lists/matterport3d_val.txt \
      --config.data.test_list lists/matterport3d_test.txt

The lists are UniFuse's (`UniFuse/datasets/matterport3d_*.txt` in
github.com/alibaba/UniFuse-Unidirectional-Fusion, not shipped here): "rgb depth" per line,
relative to data.root, depth as 16-bit PNG in 1/4000 m (0 = invalid). Hold a validation list
out of the training list if you have none: the best checkpoint must not be chosen on the test
split (a val_list equal to the test_list is refused). `panojax-check-data` with the same flags
reads every file first.

256x512 and the schedule of configs/panodepth_3d60.py (the paper reports no numbers on
UniFuse's Matterport3D). Epochs are in steps: UniFuse's training list
has about 7,800 panoramas.
"""

from panojax.configs.base import base_config, paper_schedule

STEPS_PER_EPOCH = 7_800 // 8


def get_config(arg=None):
  c = base_config()
  c.data.name = "matterport3d"
  return paper_schedule(c, STEPS_PER_EPOCH)
