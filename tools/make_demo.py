"""Regenerate ``fixtures/demo``: a small synthetic split in the dataset's JSON
layout (201 points a lane) and predictions for it in olv2bench's Parquet format.

    python tools/make_demo.py

The scenes are synthetic (olv2bench.synthetic); their scores are not results.
"""

import os
import shutil
import sys

from olv2bench.frames.dataset import ground_truth_from_dict
from olv2bench.io.json_tree import write_json_tree
from olv2bench.io.parquet_io import write_predictions
from olv2bench.testing import synthetic

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "fixtures", "demo")


def main() -> int:
    gt = synthetic.make_ground_truth(synthetic.SceneSpec(frames=8, segments=2, lanes=10, elements=4), seed=7)
    pred = synthetic.make_predictions(gt, synthetic.PredSpec(quality=0.7, seed=7), method="synthetic-demo")
    shutil.rmtree(os.path.join(OUT, "gt"), ignore_errors=True)
    os.makedirs(OUT, exist_ok=True)
    write_json_tree(ground_truth_from_dict(gt), os.path.join(OUT, "gt"))
    write_predictions(pred, os.path.join(OUT, "preds.parquet"))
    print(f"wrote {len(gt)} frames to {os.path.normpath(OUT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
