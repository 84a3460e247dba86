"""LeRobot's per-feature statistics (``meta/stats.json`` and the per-episode stats columns).

A port of LeRobot 0.6.1's estimator (``lerobot/datasets/compute_stats.py``), numpy only, so a
set written here carries the statistics LeRobot's own writer gives the same frames:

* per episode, each feature's min/max/mean/std over its frames in the frames' dtype (float32
  vectors stay float32; integers are promoted to float64); std is ``sqrt(E[x²] - E[x]²)``;
  quantiles come from a 5000-bin histogram over ``[min - 1e-10, max + 1e-10]``, interpolated
  linearly inside the bin where the cumulative count reaches ``q * count``;
* an image feature is sampled (every frame up to 100 frames, then ``len**0.75`` evenly spaced,
  at most 10 000), converted to RGB as Pillow does, channel first, subsampled when a side is
  ≥ 300 px, its stats taken per channel over all sampled pixels and divided by 255, shaped
  ``(C, 1, 1)``; its ``count`` is the number of sampled frames;
* ``timestamp`` stats are of ``frame_index / fps`` in float64, as LeRobot's buffer holds them;
* ``meta/stats.json`` folds the episodes in order, two at a time as ``save_episode`` does:
  count-weighted means (mean, and each quantile), the parallel-variance std, min of mins, max of
  maxes. The quantiles there are thus means of per-episode quantiles, not quantiles of the set.

Exactness rests on doing the same float operations in the same dtypes and order, so the code
below follows LeRobot's statement by statement; it was checked against LeRobot itself
(``tests/test_lerobot.py::test_stats_match_lerobot_writer``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .layout import IMAGE_DTYPES, QUANTILES

if TYPE_CHECKING:
    from .demoset import DemoSet

NUM_QUANTILE_BINS = 5000
QUANTILE_KEYS = [f"q{int(q * 100):02d}" for q in QUANTILES]


# --------------------------------------------------------------------------- one batch of vectors


def _quantile_from_histogram(cumsum: np.ndarray, edges: np.ndarray, idx: int, target_count: float) -> float:
    """LeRobot's ``_compute_single_quantile``: interpolate inside the bin that reaches ``target_count``.

    ``cumsum`` is the histogram's running count and ``idx`` ``searchsorted(cumsum, target_count)``
    (computed once for all quantiles; the scalar arithmetic, and so its dtype, is LeRobot's).
    """
    if idx == 0:
        return edges[0]
    if idx >= len(cumsum):
        return edges[-1]
    count_before = cumsum[idx - 1]
    count_in_bin = cumsum[idx] - count_before
    if count_in_bin == 0:
        return edges[idx]
    fraction = (target_count - count_before) / count_in_bin
    return edges[idx] + fraction * (edges[idx + 1] - edges[idx])


def _histogram_stats(batch: np.ndarray) -> dict[str, np.ndarray]:
    """``RunningQuantileStats().update(batch); .get_statistics()`` for one ``(M, D)`` batch, M ≥ 2."""
    batch = batch.reshape(-1, batch.shape[-1])
    batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
    count = batch.shape[0]
    mean = np.mean(batch, axis=0)
    mean_of_squares = np.mean(batch**2, axis=0)
    lo, hi = np.min(batch, axis=0), np.max(batch, axis=0)
    # LeRobot then adds (batch_mean - mean) * 1.0 to these, which is + 0: left out.
    edges = [np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, NUM_QUANTILE_BINS + 1) for i in range(batch.shape[1])]
    targets = [q * count for q in QUANTILES]
    per_dim = []  # (cumsum, searchsorted index of each target) per dimension
    for i in range(batch.shape[1]):
        hist = np.zeros(NUM_QUANTILE_BINS)
        hist += np.histogram(batch[:, i], bins=edges[i])[0]
        cumsum = np.cumsum(hist)
        per_dim.append((cumsum, np.searchsorted(cumsum, targets).tolist()))
    variance = mean_of_squares - mean**2
    stats = {"min": lo.copy(), "max": hi.copy(), "mean": mean.copy(), "std": np.sqrt(np.maximum(0, variance)), "count": np.array([count])}
    for j, key in enumerate(QUANTILE_KEYS):
        stats[key] = np.array([_quantile_from_histogram(cs, e, idx[j], targets[j]) for (cs, idx), e in zip(per_dim, edges)])
    return stats


def _basic_stats(array: np.ndarray, sample_count: int) -> dict[str, np.ndarray]:
    """LeRobot's ``_compute_basic_stats`` (fewer than two rows): quantiles are the mean."""
    stats = {
        "min": np.min(array, axis=0),
        "max": np.max(array, axis=0),
        "mean": np.mean(array, axis=0),
        "std": np.std(array, axis=0),
        "count": np.array([sample_count]),
    }
    for key in QUANTILE_KEYS:
        stats[key] = stats["mean"].copy()
    return stats


def _batch_stats(rows: np.ndarray, sample_count: int) -> dict[str, np.ndarray]:
    stats = _basic_stats(rows, sample_count) if rows.shape[0] < 2 else _histogram_stats(rows)
    stats["count"] = np.array([sample_count])
    return stats


# --------------------------------------------------------------------------- one episode's feature


def sample_indices(length: int) -> list[int]:
    """The frames of an episode LeRobot reads for image stats (``sample_indices``)."""
    num = max(min(100, length), min(int(length**0.75), 10_000))
    return np.round(np.linspace(0, length - 1, num)).astype(int).tolist()


def _as_rgb_channel_first(images: np.ndarray) -> np.ndarray:
    """uint8 ``(N, H, W, C)`` → ``(N, 3, H, W)`` as ``PIL.Image.convert("RGB")`` reads the PNGs back."""
    c = images.shape[-1]
    if c == 1:  # "L" → RGB repeats the gray level
        images = np.repeat(images, 3, axis=-1)
    elif c == 4:  # RGBA → RGB drops alpha (no compositing)
        images = images[..., :3]
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2))


def _downsample(images: np.ndarray, target_size: int = 150, max_size_threshold: int = 300) -> np.ndarray:
    """LeRobot's ``auto_downsample_height_width`` on channel-first frames."""
    height, width = images.shape[-2:]
    if max(width, height) < max_size_threshold:
        return images
    factor = int(width / target_size) if width > height else int(height / target_size)
    return images[..., ::factor, ::factor]


def image_episode_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one episode's uint8 ``(T, H, W, C)`` frames as LeRobot computes them: ``(3, 1, 1)`` in [0, 1]."""
    # Contiguous, as LeRobot's np.empty buffer: for one frame the reshape below is then a view in
    # the same (F-like) layout as LeRobot's, and numpy's float32 sums depend on that layout.
    sampled = np.ascontiguousarray(_downsample(_as_rgb_channel_first(np.asarray(images)[sample_indices(len(images))])))
    n, c = sampled.shape[:2]
    rows = sampled.transpose(0, 2, 3, 1).reshape(-1, c)
    stats = _batch_stats(rows, n)
    return {k: v if k == "count" else v.reshape(1, -1, 1, 1)[0] / 255.0 for k, v in stats.items()}


def vector_episode_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one episode's ``(T,)`` or ``(T, D)`` numeric frames as LeRobot computes them (axis 0)."""
    values = np.asarray(values)
    rows = values.reshape(-1, 1) if values.ndim == 1 else values
    stats = _batch_stats(rows, values.shape[0])
    if values.ndim == 1:
        stats = {k: v if k == "count" else v.reshape(1) for k, v in stats.items()}
    return stats


# --------------------------------------------------------------------------- episodes → set


def aggregate_stats(stats_list: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's ``aggregate_feature_stats``: count-weighted means, parallel variance, min/max."""
    means = np.stack([s["mean"] for s in stats_list])
    variances = np.stack([s["std"] ** 2 for s in stats_list])
    counts = np.stack([s["count"] for s in stats_list])
    total_count = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    total_mean = (means * counts).sum(axis=0) / total_count
    delta_means = means - total_mean
    total_variance = ((variances + delta_means**2) * counts).sum(axis=0) / total_count
    out = {
        "min": np.min(np.stack([s["min"] for s in stats_list]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats_list]), axis=0),
        "mean": total_mean,
        "std": np.sqrt(total_variance),
        "count": total_count,
    }
    for key in QUANTILE_KEYS:
        out[key] = (np.stack([s[key] for s in stats_list]) * counts).sum(axis=0) / total_count
    return out


def fold_episodes(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The set's stats as LeRobot's ``save_episode`` leaves them: fold each episode in, in order."""
    total = per_episode[0]
    for ep in per_episode[1:]:
        total = aggregate_stats([total, ep])
    return total


def _episode_columns(demo: DemoSet) -> dict[str, tuple[np.ndarray, bool]]:
    """Each stats feature's frames in the dtype LeRobot's episode buffer holds, and whether it is an image."""
    out: dict[str, tuple[np.ndarray, bool]] = {}
    for key in demo.feature_keys:
        is_image = demo.features[key]["dtype"] in IMAGE_DTYPES
        values = demo.column(key)
        out[key] = (values, True) if is_image else (np.asarray(values, dtype=np.float32), False)
    out["timestamp"] = (demo.frame_index / demo.fps, False)  # float64, as frame_index / fps in Python
    for key in ("frame_index", "episode_index", "index", "task_index"):
        out[key] = (np.asarray(demo.column(key), dtype=np.int64), False)
    return out


def _to_lists(stats: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


def dataset_stats(demo: DemoSet) -> tuple[list[dict[str, dict[str, list]]], dict[str, dict[str, list]]]:
    """Per-episode stats (the episodes table's ``stats/<feature>/<stat>``) and the set's (``meta/stats.json``).

    Every data feature, ``timestamp`` and the index columns, as LeRobot 0.6.1's writer gives
    the same frames; images as nested ``(C, 1, 1)`` lists, vectors as flat lists, ``count``
    as ``[n]``.
    """
    columns = _episode_columns(demo)
    per_ep: list[dict[str, dict[str, np.ndarray]]] = []
    for a, b in demo.episode_bounds.tolist():
        per_ep.append({k: image_episode_stats(v[a:b]) if img else vector_episode_stats(v[a:b]) for k, (v, img) in columns.items()})
    total = {k: _to_lists(fold_episodes([ep[k] for ep in per_ep])) for k in columns}
    return [{k: _to_lists(s) for k, s in ep.items()} for ep in per_ep], total


def feature_stats(x: np.ndarray, *, nested: bool = True) -> dict[str, list]:
    """LeRobot's stats of one feature's frames (axis 0) taken as a single episode.

    Vectors get one value per dimension (float32 input is computed in float32, as LeRobot
    does). Images (uint8 ``(N, H, W, C)``) get one value per RGB channel of the pixels scaled
    to [0, 1], shaped ``(3, 1, 1)`` as LeRobot writes them (``nested=False`` flattens them).
    """
    x = np.asarray(x)
    if x.dtype == np.uint8 and x.ndim == 4:
        out = _to_lists(image_episode_stats(x))
        if not nested:
            out = {k: v if k == "count" else [c[0][0] for c in v] for k, v in out.items()}
        return out
    return _to_lists(vector_episode_stats(x))


def demo_stats(demo: DemoSet) -> dict[str, dict[str, list]]:
    """Per-feature stats (as in meta/stats.json) of every data feature, e.g. for normalisers."""
    _, total = dataset_stats(demo)
    return {k: total[k] for k in demo.feature_keys}
