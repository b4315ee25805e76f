"""Correlations used by the summaries, metrics and reports (NumPy and pandas only, no torch)."""

from __future__ import annotations

import numpy as np
import pandas as pd


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation of two (N,) arrays (NaN if either is constant or N < 3)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 3 or x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of two (N,) arrays over the pairs where both are finite (NaN if < 3)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    return pearson(pd.Series(x[ok]).rank().to_numpy(), pd.Series(y[ok]).rank().to_numpy())


def rank_rows(x: np.ndarray) -> np.ndarray:
    """Ranks within each row of ``x`` (N, K), ties sharing their average rank."""
    return pd.DataFrame(np.asarray(x, np.float64)).rank(axis=1).to_numpy()


def spearman_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman correlation of ``x`` (K,) with each row of ``y`` (N, K); NaN for a constant row."""
    rx = rank_rows(np.asarray(x, np.float64)[None])[0]
    ry = rank_rows(y)
    rx = rx - rx.mean()
    ry = ry - ry.mean(axis=1, keepdims=True)
    denominator = np.sqrt((rx**2).sum() * (ry**2).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denominator > 0, (ry * rx).sum(axis=1) / denominator, np.nan)
