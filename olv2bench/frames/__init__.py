"""Typed, validated frames: the one set of input rules that every reader uses."""

from .dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .frame import Frame, Token, as_token, gt_frame, pred_frame

__all__ = ["Frame", "GroundTruth", "Predictions", "Token", "as_token", "ground_truth_from_dict", "gt_frame",
           "pred_frame", "predictions_from_dict"]
