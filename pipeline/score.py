"""Scores of a reconstruction against its reference (SPEC section 5)."""

from __future__ import annotations

import numpy as np


def l2_relative_error(predicted, reference) -> float:
    """sqrt(mean((y_hat - y)^2)) / sqrt(mean(y^2)) (paper eq. 32, SPEC section 5)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    return float(np.sqrt(np.mean((predicted - reference) ** 2)) / np.sqrt(np.mean(reference ** 2)))
