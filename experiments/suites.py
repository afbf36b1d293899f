"""The ablation tables: for each suite its rows, the paper's matching row (measured on other
data: 3D60 / Stanford2D3D at 256x512, full width), the orderings the paper claims on Abs Rel,
and the seeds it runs. The rows themselves are experiments/ablations.py's."""

from experiments.ablations import GT_VIEWS_ROWS, LONG_SEEDS, STAGES_SEEDS, STEREO_SEEDS


def _paper(abs_rel, sq_rel, rmse, rmse_log, d1, d2, d3, params=None, label=""):
  return dict(
    label=label,
    abs_rel=abs_rel,
    sq_rel=sq_rel,
    rmse=rmse,
    rmse_log=rmse_log,
    delta1=d1,
    delta2=d2,
    delta3=d3,
    params=params,
  )


# suite -> title, the paper's table, rows with the paper's matching row, and claimed orderings
# (better, worse) on Abs Rel.
SUITES = {
  "stages": dict(
    title="Claim 1: two stages beat one (paper Table 7, Stanford2D3D)",
    paper_table="Table 7",
    seeds=STAGES_SEEDS,
    rows={
      "coarse_only": _paper(
        0.1264, 0.0888, 0.4456, 0.2084, 0.8533, 0.9558, 0.9813, "6.1M", "CoordNet"
      ),
      "coarse_refine": _paper(
        0.1165, 0.0794, 0.4186, 0.1927, 0.8668, 0.9615, 0.9852, "12.2M", "CoordNet with Refinement"
      ),
      "panodepth": _paper(
        0.1030, 0.0635, 0.4001, 0.1828, 0.8821, 0.9682, 0.9877, "16.6M", "PanoDepth"
      ),
      "panodepth_prior": None,
    },
    claims=[("panodepth", "coarse_only"), ("panodepth", "coarse_refine")],
  ),
  "swl": dict(
    title="Claim 2: the SWL beats sampling on disparity (paper Table 2, 3D60 stereo)",
    paper_table="Table 2",
    seeds=STEREO_SEEDS,
    rows={
      "disparity_1level": _paper(
        0.0433,
        0.0252,
        0.2541,
        0.1340,
        0.9722,
        0.9833,
        0.9900,
        label="(1) PSMNet, sample on disparity, D=64",
      ),
      "swl_1level": _paper(
        0.0253, 0.0222, 0.2268, 0.0686, 0.9756, 0.9874, 0.9976, label="(3) one-level, D=32"
      ),
      "stereo_base": _paper(
        0.0178, 0.0064, 0.1415, 0.0519, 0.9928, 0.9976, 0.9990, label="(5) two-level, D1=48, D2=24"
      ),
    },
    claims=[("swl_1level", "disparity_1level"), ("stereo_base", "swl_1level")],
  ),
  "cascade": dict(
    title="Claim 3: two cascade levels beat one, more planes help (paper Table 6); "
    "`swl_1level_half` is one level at the two-level output's 1/2 resolution (the paper's "
    "one-level rows output at 1/4)",
    paper_table="Table 6",
    seeds=STEREO_SEEDS,
    rows={
      "planes_1x16": _paper(
        0.0253, 0.0222, 0.2268, 0.0686, 0.9756, 0.9874, 0.9976, label="1 level, D=32"
      ),
      "swl_1level": _paper(
        0.0236, 0.0102, 0.1860, 0.0626, 0.9854, 0.9960, 0.9984, label="1 level, D=48"
      ),
      "planes_1x32": _paper(
        0.0229, 0.0087, 0.1731, 0.0606, 0.9900, 0.9969, 0.9987, label="1 level, D=64"
      ),
      "planes_2x16_8": _paper(
        0.0186, 0.0069, 0.1491, 0.0544, 0.9920, 0.9974, 0.9989, label="2 levels, D1=32, D2=16"
      ),
      "stereo_base": _paper(
        0.0178, 0.0064, 0.1415, 0.0519, 0.9928, 0.9976, 0.9990, label="2 levels, D1=48, D2=24"
      ),
      "planes_2x32_16": _paper(
        0.0166, 0.0062, 0.1419, 0.0513, 0.9933, 0.9976, 0.9989, label="2 levels, D1=64, D2=32"
      ),
      "swl_1level_half": None,
    },
    claims=[
      ("planes_2x16_8", "planes_1x16"),
      ("stereo_base", "swl_1level"),
      ("planes_2x32_16", "planes_1x32"),
      ("swl_1level", "planes_1x16"),
      ("planes_1x32", "swl_1level"),
      ("stereo_base", "planes_2x16_8"),
      ("planes_2x32_16", "stereo_base"),
      ("stereo_base", "swl_1level_half"),  # two levels beat one at equal output resolution
    ],
  ),
  "directions": dict(
    title="Claim 4: vertical baselines beat horizontal ones (paper appendix, stereo "
    "directions); rigs compared without roll and flip, which a fixed horizontal "
    "baseline cannot take, and what they add to the vertical rig",
    paper_table="appendix table 'stereo directions'",
    seeds=STEREO_SEEDS,
    rows={
      "warp_exact_fixed": _paper(
        0.0553, 0.0220, 0.2561, 0.0995, 0.9625, 0.9926, 0.9977, label="V 0.24m, V -0.24m"
      ),
      "warp_exact": None,
      "views_horizontal": _paper(
        0.0937, 0.0415, 0.3496, 0.1403, 0.9057, 0.9850, 0.9966, label="H 0.24m, H -0.24m"
      ),
      "views_mixed": _paper(
        0.0881, 0.0365, 0.3190, 0.1339, 0.9279, 0.9863, 0.9961, label="H 0.24m, V 0.24m"
      ),
    },
    claims=[
      ("warp_exact_fixed", "views_horizontal"),
      ("warp_exact_fixed", "views_mixed"),
      ("warp_exact", "warp_exact_fixed"),
    ],
  ),
  "sampling": dict(
    title="Claim 5: planes uniform in inverse depth beat uniform-depth and random planes "
    "(paper appendix, sampling)",
    paper_table="appendix table 'sampling'",
    seeds=STEREO_SEEDS,
    rows={
      "sampling_random": _paper(
        0.0818, 0.0410, 0.3198, 0.1204, 0.9199, 0.9893, 0.9972, label="Random sampling"
      ),
      "sampling_uniform": _paper(
        0.0662, 0.0334, 0.2559, 0.1065, 0.9625, 0.9922, 0.9962, label="Uniform depth sampling"
      ),
      "stereo_base": _paper(
        0.0553,
        0.0220,
        0.2561,
        0.0995,
        0.9625,
        0.9926,
        0.9977,
        label="Uniform reverse depth sampling",
      ),
    },
    claims=[("stereo_base", "sampling_uniform"), ("stereo_base", "sampling_random")],
  ),
  "warp": dict(
    title="Claim 6 (panojax): the exact spherical warp versus the paper's linearisation",
    paper_table=None,
    seeds=STEREO_SEEDS,
    rows={"stereo_base": None, "warp_exact": None},
    claims=[("warp_exact", "stereo_base")],
  ),
}


SUITES |= {
  "views": dict(
    title="Claim 7: three synthesised views beat one, two and four (paper appendix, number "
    "of synthesised views), here inside the full pipeline (DIBR of the coarse depth); "
    "[views_gt](#views_gt) runs it the paper's way",
    paper_table="appendix table 'number of synthesised views'",
    seeds=STAGES_SEEDS,
    rows={
      "views_1": _paper(
        0.0845, 0.0370, 0.3164, 0.1323, 0.9274, 0.9862, 0.9963, label="1 View (0.24m)"
      ),
      "views_2": _paper(
        0.0842, 0.0372, 0.3187, 0.1328, 0.9274, 0.9859, 0.9961, label="2 Views (-0.24m, 0.24m)"
      ),
      "panodepth": _paper(
        0.0839,
        0.0365,
        0.3141,
        0.1316,
        0.9288,
        0.9866,
        0.9962,
        label="3 Views (-0.24m, 0.24m, 0.4m)",
      ),
      "views_4": _paper(
        0.0840,
        0.0372,
        0.3175,
        0.1322,
        0.9281,
        0.9862,
        0.9961,
        label="4 Views (-0.4m, -0.24m, 0.24m, 0.4m)",
      ),
    },
    claims=[("panodepth", "views_1"), ("panodepth", "views_2"), ("panodepth", "views_4")],
  ),
  "swl_pipeline": dict(
    title="Claim 8: the SWL helps inside the full pipeline too (the pipeline with and without it)",
    paper_table=None,
    seeds=STAGES_SEEDS,
    rows={"panodepth": None, "panodepth_disparity": None},
    claims=[("panodepth", "panodepth_disparity")],
  ),
  "convergence": dict(
    title="Claim 9: the CoordNet trained inside the pipeline beats a stand-alone CoordNet "
    "at equal steps (paper's convergence figure); `panodepth@coarse` is the "
    "pipeline's coarse depth",
    paper_table=None,
    seeds=STAGES_SEEDS,
    rows={"coarse_only": None, "panodepth": None},
    claims=[("panodepth@coarse", "coarse_only")],
  ),
  "two_stage": dict(
    title="Why the second stage does or does not help: the matcher fed views that carry "
    "new geometry (bounds, not products: they need the scene or its depth), and a "
    "heavier stereo loss",
    paper_table=None,
    seeds=STAGES_SEEDS,
    rows={
      "coarse_only": None,
      "panodepth": None,
      "panodepth_prior": None,
      "panodepth_w1": None,
      "upper_exact_views": None,
      "upper_dibr_gt": None,
    },
    claims=[
      ("upper_exact_views", "coarse_only"),
      ("upper_dibr_gt", "coarse_only"),
      ("panodepth_w1", "panodepth"),
      ("panodepth_prior", "panodepth"),
    ],
  ),
}


SUITES["long"] = dict(
  title="Does a long end-to-end phase let the second stage help? 3000 steps from a CoordNet "
  "trained for 1000, against the CoordNet continued alone (validation curves against steps "
  "and wall time of the first seed; the end points at every seed). Seeds 1 and 2 continue a "
  "rerun of `long_pretrain` on another machine (Abs Rel 0.1055 and 0.1096, against the "
  "0.1046 and 0.1043 of the runs the joint suite continues)",
  paper_table=None,
  seeds=LONG_SEEDS,
  rows={"long_pretrain": None, "long_coarse": None, "long_panodepth": None, "long_prior": None},
  claims=[("long_panodepth", "long_coarse"), ("long_prior", "long_coarse")],
)


SUITES["joint"] = dict(
  title="Both stages pretrained, then joint: the long rows' CoordNet and a stereo net trained "
  "alone on exact renders, then end to end, against the CoordNet continued alone for as many "
  "steps and for as long (`joint_coarse_time`, timed in the same piece of work)",
  paper_table=None,
  seeds=STAGES_SEEDS,
  rows={
    "long_pretrain": None,
    "joint_stereo_pre": None,
    "joint_panodepth": None,
    "joint_coarse": None,
    "joint_coarse_time": None,
  },
  claims=[("joint_panodepth", "joint_coarse"), ("joint_panodepth", "joint_coarse_time")],
)


# The second family of claims: declared with its rows, before any of them ran, and
# Holm-adjusted on its own (the first family's 30 stay as planned).
SUITES["second_stage"] = dict(
  title="The second stage at the long budget, controlled: the refiner (a second stage with "
  "no DIBR and no stereo) and the stereo loss weight that couples the two stages (ω2 = 1 "
  "against the paper's 0.02), each continued from the long rows' CoordNet for 3000 steps",
  paper_table=None,
  family=2,
  seeds=LONG_SEEDS,
  rows={
    "long_pretrain": None,
    "long_coarse": None,
    "long_refine": None,
    "long_panodepth": None,
    "long_panodepth_w1": None,
  },
  claims=[
    ("long_refine", "long_coarse"),  # a second stage of any kind helps
    ("long_panodepth", "long_refine"),  # DIBR stereo beats a plain refiner
    ("long_panodepth_w1", "long_coarse"),  # coupled, the pipeline beats the CoordNet alone
    ("long_panodepth_w1", "long_panodepth"),  # coupling helps the final depth
    ("long_panodepth_w1@coarse", "long_coarse"),  # coupling teaches the CoordNet
  ],
)
SUITES["views_gt"] = dict(
  title="Claim 7 the paper's way: the stereo stage alone on DIBR of the ground-truth depth, "
  "1 to 4 vertical views at the paper's 0.12 m and 0.24 m baseline sets (paper appendix, "
  "number of synthesised views and baselines)",
  paper_table="appendix table 'number of synthesised views'",
  family=2,
  seeds=STEREO_SEEDS,
  rows={
    row: _paper(*numbers, label=label)
    for row, (label, numbers) in zip(
      GT_VIEWS_ROWS,
      (
        ("1 View (0.12m)", (0.0849, 0.0373, 0.3180, 0.1332, 0.9267, 0.9860, 0.9961)),
        ("1 View (0.24m)", (0.0845, 0.0370, 0.3164, 0.1323, 0.9274, 0.9862, 0.9963)),
        ("2 Views (-0.12m, 0.12m)", (0.0829, 0.0364, 0.3147, 0.1311, 0.9296, 0.9864, 0.9962)),
        ("2 Views (-0.24m, 0.24m)", (0.0842, 0.0372, 0.3187, 0.1328, 0.9274, 0.9859, 0.9961)),
        (
          "3 Views (-0.12m, 0.12m, 0.24m)",
          (0.0830, 0.0361, 0.3129, 0.1305, 0.9302, 0.9867, 0.9963),
        ),
        ("3 Views (-0.24m, 0.24m, 0.4m)", (0.0839, 0.0365, 0.3141, 0.1316, 0.9288, 0.9866, 0.9962)),
        (
          "4 Views (-0.24m, -0.12m, 0.12m, 0.24m)",
          (0.0834, 0.0365, 0.3152, 0.1316, 0.9287, 0.9864, 0.9962),
        ),
        (
          "4 Views (-0.4m, -0.24m, 0.24m, 0.4m)",
          (0.0840, 0.0372, 0.3175, 0.1322, 0.9281, 0.9862, 0.9961),
        ),
      ),
      strict=True,
    )
  },
  claims=[
    ("gtdibr_3_b24", "gtdibr_1_b24"),
    ("gtdibr_3_b24", "gtdibr_2_b24"),
    ("gtdibr_3_b24", "gtdibr_4_b24"),
    ("gtdibr_3_b12", "gtdibr_3_b24"),  # the paper's table: the 0.12 m sets do better
  ],
)
