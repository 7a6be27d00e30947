"""Robust scale: the one constant that turns a median absolute deviation into a standard
deviation, for every stage that estimates noise without letting damage or outliers in."""

from __future__ import annotations

#: ``sigma = MAD_TO_SIGMA * median(|x - median(x)|)`` for Gaussian ``x`` (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.4826
