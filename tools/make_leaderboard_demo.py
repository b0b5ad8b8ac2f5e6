"""Regenerate the synthetic data of ``leaderboard/``.

    python tools/make_leaderboard_demo.py

Ground truth shaped like the seed paper's evaluation set (two scenes of 32
frames: an intersection partly hidden from the cameras, and a multi-lane
merge) and ten prediction sets of graded quality, named after the SMERF
variants. Everything here is olv2bench.synthetic output: not results.
"""

import os
import sys

from olv2bench.frames.dataset import ground_truth_from_dict
from olv2bench.io.parquet_io import write_ground_truth, write_predictions
from olv2bench.testing import synthetic

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "leaderboard")

#: (file stem, quality, seed): graded stand-ins for the paper's variants.
VARIANTS = [
    ("smerf", 0.62, 11),
    ("f0", 0.45, 12),
    ("f0_lambda", 0.45, 13),
    ("f0_rag", 0.46, 14),
    ("f1", 0.60, 15),
    ("f1_lambda", 0.62, 16),
    ("f1_rag", 0.64, 17),
    ("nf", 0.62, 18),
    ("nf_lambda", 0.66, 19),
    ("nf_rag", 0.63, 20),
]


def main() -> int:
    scenes = [
        synthetic.SceneSpec(frames=32, segments=1, lanes=14, elements=5, kind="intersection", occlusion=0.6),
        synthetic.SceneSpec(frames=32, segments=1, lanes=12, elements=3, kind="merge"),
    ]
    gt = {}
    for seed, spec in enumerate(scenes, start=1):
        gt.update(synthetic.make_ground_truth(spec, seed=seed))
    os.makedirs(os.path.join(OUT, "submissions"), exist_ok=True)
    write_ground_truth(ground_truth_from_dict(gt), os.path.join(OUT, "gt.parquet"))
    for stem, quality, seed in VARIANTS:
        pred = synthetic.make_predictions(gt, synthetic.PredSpec(quality=quality, seed=seed),
                                          method=f"synthetic stand-in for {stem}")
        write_predictions(pred, os.path.join(OUT, "submissions", stem + ".parquet"))
    print(f"wrote {len(gt)} GT frames and {len(VARIANTS)} prediction sets to {os.path.normpath(OUT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
