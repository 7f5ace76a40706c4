"""Robust statistics of the pipeline: the median and the MAD standard deviation.

``median`` is numpy's median of a 1-D array (the same value: the middle element, or the mean
of the two middle ones) by one partition: np.median's general-axis machinery costs ~6 us a
call, and a view calls it a dozen times on a few hundred points.
"""

from __future__ import annotations

import numpy as np


def median(values: np.ndarray) -> float:
    """The median of a 1-D array (NaN when empty), as ``float(np.median(values))``."""
    a = np.asarray(values, dtype=float).ravel()
    n = a.size
    if n == 0:
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    part = np.partition(a, (k - 1, k))
    return 0.5 * (float(part[k - 1]) + float(part[k]))


def robust_sigma(res: np.ndarray) -> float:
    """The MAD standard deviation (1.4826 median |res - median res|) of a 1-D array."""
    a = np.asarray(res, dtype=float).ravel()
    return 1.4826 * median(np.abs(a - median(a)))
