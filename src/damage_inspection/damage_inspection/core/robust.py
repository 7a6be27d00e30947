"""Robust scale: the one constant that turns a median absolute deviation into a standard
deviation, for every stage that estimates noise without letting damage or outliers in."""

from __future__ import annotations

import math

import numpy as np

#: ``sigma = MAD_TO_SIGMA * median(|x - median(x)|)`` for Gaussian ``x`` (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.4826


def mad_sigma(values: np.ndarray) -> float:
    """``MAD_TO_SIGMA * median(|x - median(x)|)`` of ``values`` (NaN when empty)."""
    if values.size == 0:
        return math.nan
    return MAD_TO_SIGMA * float(np.median(np.abs(values - np.median(values))))
