"""LeRobot's per-feature statistics (``meta/stats.json`` and the per-episode stats columns)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .layout import QUANTILES

if TYPE_CHECKING:
    from .demoset import DemoSet


def _vector_stats(x: np.ndarray) -> dict[str, list]:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    qs = np.quantile(x, QUANTILES, axis=0)
    out: dict[str, list] = {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),  # population std, as LeRobot
        "count": [int(x.shape[0])],
    }
    for q, row in zip(QUANTILES, qs):
        out[f"q{round(q * 100):02d}"] = row.tolist()
    return out


def feature_stats(x: np.ndarray, *, nested: bool = True) -> dict[str, list]:
    """Stats of one feature over frames (axis 0).

    Vectors get one value per dimension. Images (uint8 ``(N, H, W, C)``) get one value per
    channel of the pixels scaled to [0, 1], shaped ``(C, 1, 1)`` as LeRobot writes them
    (``nested=False`` flattens them to ``C`` values, for the episodes table).
    """
    x = np.asarray(x)
    if x.dtype == np.uint8 and x.ndim == 4:
        pixels = x.reshape(-1, x.shape[-1]).astype(np.float64) / 255.0
        out = _vector_stats(pixels)
        out["count"] = [int(x.shape[0])]
        if nested:
            out = {k: v if k == "count" else [[[c]] for c in v] for k, v in out.items()}
        return out
    return _vector_stats(x)


def demo_stats(demo: DemoSet) -> dict[str, dict[str, list]]:
    """Per-feature stats (as in meta/stats.json) of every data feature, e.g. for normalisers."""
    return {k: feature_stats(demo.column(k)) for k in demo.feature_keys}
