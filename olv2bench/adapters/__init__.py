"""Adapters: files in the formats users have, to validated frames."""

from .pickle_io import load_ground_truth, load_predictions, restricted_load

__all__ = ["load_ground_truth", "load_predictions", "restricted_load"]
