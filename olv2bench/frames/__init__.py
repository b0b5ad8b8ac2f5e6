"""Typed, validated frames: the one set of input rules that every reader uses."""

from .dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .fields import TrafficElements
from .frame import Frame, Token, as_token, gt_frame, pred_frame
from .polylines import Polylines
from .rules import RangeCounts, count_out_of_range, warn_out_of_range

__all__ = ["Frame", "GroundTruth", "Polylines", "Predictions", "RangeCounts", "Token", "TrafficElements", "as_token",
           "count_out_of_range", "ground_truth_from_dict", "gt_frame", "pred_frame", "predictions_from_dict",
           "warn_out_of_range"]
