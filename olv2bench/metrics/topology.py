"""Former name of :mod:`olv2bench.metrics.top` (TOP_ll, TOP_lt and the protocols' difference); kept as an alias."""

from .top import *  # noqa: F401,F403
from .top import WEAK_FILL, Block, VertexAPs, confidence_cuts, frame_blocks, score_blocks, vertex_aps  # noqa: F401
