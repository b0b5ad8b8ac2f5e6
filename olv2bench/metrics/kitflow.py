"""Placeholder: the kit solver's choice among equal-cost optima."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np


def kit_assignment(cost: np.ndarray) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    return None
