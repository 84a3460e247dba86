"""Demo sets beyond state/action: image features round trip, hashes cover them, episode-aware windows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from sambar_artifacts.data import DATA_PATH, INFO_PATH, STATS_PATH, DemoSet, Episode, concat_demos, load_demos, write_demos
from sambar_artifacts.errors import DemoError
from sambar_artifacts.policies import WindowFrames

CAM = "observation.images.top"


def _episodes(lengths=(7, 12, 5, 9), seed=0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for i, T in enumerate(lengths):
        feats = {CAM: rng.integers(0, 256, size=(T, 6, 8, 3), dtype=np.uint8)}
        feats["observation.environment_state"] = rng.normal(size=(T, 2)).astype(np.float32)
        out.append(Episode(rng.normal(size=(T, 3)).astype(np.float32), rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                           f"t{i % 2}", f"do t{i % 2}", feats))
    return out


def test_image_demo_set_round_trip(tmp_path: Path):
    eps = _episodes()
    d = load_demos(write_demos(tmp_path / "img", eps))
    assert d.feature_keys == ["observation.state", "action", "observation.environment_state", CAM]
    assert d.features[CAM] == {"dtype": "image", "shape": [6, 8, 3], "names": ["height", "width", "channels"]}
    np.testing.assert_array_equal(d.column(CAM), np.concatenate([e.features[CAM] for e in eps]))  # PNG is lossless
    np.testing.assert_array_equal(d.episode(2).features[CAM], eps[2].features[CAM])
    schema = pq.read_schema(tmp_path / "img" / DATA_PATH)
    assert str(schema.field(CAM).type) == "struct<bytes: binary, path: string>"
    stats = json.loads((tmp_path / "img" / STATS_PATH).read_text())
    assert np.array(stats[CAM]["mean"]).shape == (3, 1, 1) and stats[CAM]["max"][0][0][0] <= 1.0
    assert d.reference()["features"] == ["observation.environment_state", CAM]
    again = load_demos(write_demos(tmp_path / "again", list(d.episodes())))
    assert again.sha256 == d.sha256
    both = concat_demos([d, again])
    assert both.column(CAM).shape == (2 * d.num_frames, 6, 8, 3) and d.subset(["t1"]).column(CAM).shape[0] == 21


def test_hash_covers_every_feature(tmp_path: Path):
    with_img = load_demos(write_demos(tmp_path / "a", _episodes()))
    stripped = [Episode(e.observations, e.actions, e.task, e.instruction, {k: v for k, v in e.features.items() if k != CAM}) for e in _episodes()]
    without = load_demos(write_demos(tmp_path / "b", stripped))
    assert (with_img.observations == without.observations).all()
    assert with_img.sha256 != without.sha256
    eps = _episodes()
    eps[1].features[CAM][0, 0, 0, 0] ^= 1  # one pixel
    assert load_demos(write_demos(tmp_path / "c", eps)).sha256 != with_img.sha256
    plain = DemoSet(with_img.observations, with_img.actions, with_img.episode_index, with_img.task_index, with_img.instructions, with_img.task_names)
    # a set of state and action only hashes as before other features existed (stored references stay valid)
    assert plain.sha256 == load_demos(write_demos(tmp_path / "d", list(plain.episodes()))).sha256 != without.sha256


def test_video_features_refused_with_an_install_hint(tmp_path: Path):
    root = write_demos(tmp_path / "v", _episodes())
    info = json.loads((root / INFO_PATH).read_text())
    info["features"]["observation.images.wrist"] = {"dtype": "video", "shape": [6, 8, 3], "names": ["height", "width", "channels"]}
    (root / INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(DemoError, match=r"info\.json: feature\(s\) observation.images.wrist are stored as video; reading video features needs lerobot \(in a sambar-artifacts checkout: pip install -e '.\[lerobot\]'"):
        load_demos(root)


def test_bad_images_refused(tmp_path: Path):
    eps = _episodes()
    bad = Episode(eps[0].observations, eps[0].actions, eps[0].task, eps[0].instruction, {**eps[0].features, CAM: eps[0].features[CAM][:, :, :4]})
    with pytest.raises(DemoError, match=f"episode 1 feature '{CAM}' has shape"):
        write_demos(tmp_path / "x", [eps[1], bad])
    root = write_demos(tmp_path / "y", eps)
    info = json.loads((root / INFO_PATH).read_text())
    info["features"][CAM]["shape"] = [6, 9, 3]
    (root / INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(DemoError, match=r"row 0: image is \[6, 8, 3\] but info\.json says shape \[6, 9, 3\]"):
        load_demos(root)


def test_windows_never_cross_an_episode_end():
    d = DemoSet(np.arange(33, dtype=np.float32)[:, None], np.arange(33, dtype=np.float32)[:, None] * 10,
                np.repeat([0, 1, 2, 3], [7, 12, 5, 9]), np.zeros(33, dtype=np.int64), ["do"])
    chunk = list(range(10))
    frames = np.arange(d.num_frames)
    values, pad = d.window("action", frames, chunk)
    assert values.shape == (33, 10, 1) and pad.shape == (33, 10)
    bounds = d.episode_bounds
    for f in frames:
        a, b = bounds[d.episode_index[f]]
        src = values[f, :, 0] / 10
        assert (src >= a).all() and (src < b).all()  # never another episode's frame
        expected = np.minimum(f + np.arange(10), b - 1)  # LeRobot: clamp to the last frame ...
        np.testing.assert_array_equal(src, expected)
        np.testing.assert_array_equal(pad[f], f + np.arange(10) >= b)  # ... and mark it padded
    past, pad_past = d.window("observation.state", np.array([7, 8]), [-2, -1, 0])
    assert past[:, :, 0].tolist() == [[7, 7, 7], [7, 7, 8]] and pad_past.tolist() == [[True, True, False], [True, False, False]]
    with pytest.raises(DemoError, match="no feature 'observation.images.x'"):
        d.window("observation.images.x", frames, chunk)


def test_window_frames_batch_images_and_pad_masks(tmp_path: Path):
    d = load_demos(write_demos(tmp_path / "img", _episodes()))
    data = WindowFrames(d, ["observation.state", CAM], {"action": list(range(10))})
    batch = data[torch.tensor([0, 6, 7])]
    assert batch[CAM].shape == (3, 3, 6, 8) and batch[CAM].dtype == torch.float32 and batch[CAM].max() <= 1.0
    assert batch["action"].shape == (3, 10, 2) and batch["action_is_pad"].shape == (3, 10)
    assert batch["action_is_pad"][1].tolist() == [False] + [True] * 9  # frame 6 is episode 0's last
    assert batch["action_is_pad"][2].sum() == 0 and batch["task_index"].tolist() == [0, 0, 1]


# --------------------------------------------------------------------------- LeRobot's stats estimator (data/stats.py)


def test_histogram_quantiles_by_hand():
    """0..9 as int64 (promoted to float64): 5000 bins over [-1e-10, 9 + 1e-10], quantiles at bin edges, not np.quantile's."""
    from sambar_artifacts.data.stats import vector_episode_stats

    s = vector_episode_stats(np.arange(10, dtype=np.int64))
    lo, hi = -1e-10, 9 + 1e-10
    w = (hi - lo) / 5000

    def upper_edge_of_bin_holding(v: float) -> float:  # cumsum reaches the target exactly at v's bin: fraction 1
        return lo + (np.floor((v - lo) / w) + 1) * w

    assert s["q01"].tolist() == s["q10"].tolist() == [lo]  # target 0.1 and 1.0 are met in bin 0: its left edge
    np.testing.assert_allclose(s["q50"], [upper_edge_of_bin_holding(4)], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s["q90"], [upper_edge_of_bin_holding(8)], rtol=0, atol=1e-12)
    # target 9.9 lands in the last bin (9 only): 9 of 10 before it, so 0.9 of the way through it.
    np.testing.assert_allclose(s["q99"], [hi - 0.1 * w], rtol=0, atol=1e-12)
    assert abs(s["q50"][0] - np.quantile(np.arange(10), 0.5)) > 0.4  # 2223 * 9 / 5000 = 4.0014, not 4.5
    assert s["count"].tolist() == [10] and s["min"].tolist() == [0.0] and s["max"].tolist() == [9.0]
    np.testing.assert_allclose(s["std"], [np.arange(10).std()], rtol=1e-12)  # population std
    one = vector_episode_stats(np.array([[2.5, -1.0]], dtype=np.float32))  # one frame: quantiles are the mean
    assert one["q01"].tolist() == one["q99"].tolist() == [2.5, -1.0] and one["std"].tolist() == [0.0, 0.0]


def test_float32_vectors_are_computed_in_float32():
    """LeRobot keeps float32 frames in float32: std is sqrt(E[x²] - E[x]²) in float32, not numpy's float64 std."""
    from sambar_artifacts.data.stats import vector_episode_stats

    x = (np.float32(1000.0) + np.arange(50, dtype=np.float32) * np.float32(1e-3))[:, None]
    s = vector_episode_stats(x)
    naive = np.sqrt(np.maximum(0, np.mean(x**2, axis=0) - np.mean(x, axis=0) ** 2))
    assert s["std"].dtype == np.float32 and s["std"].tolist() == naive.tolist()
    assert abs(float(s["std"][0]) - float(x.astype(np.float64).std())) > 1e-4  # the cancellation LeRobot has


def test_image_stats_sample_frames_per_channel(tmp_path: Path):
    """Images: (3, 1, 1) per-channel stats in [0, 1] over the sampled frames; gray becomes RGB; count = frames sampled."""
    from sambar_artifacts.data.stats import image_episode_stats, sample_indices

    assert sample_indices(7) == list(range(7)) and len(sample_indices(150)) == 100 and len(sample_indices(1000)) == 177
    idx = sample_indices(150)
    assert idx[0] == 0 and idx[-1] == 149 and len(set(idx)) == 100
    frames = np.zeros((150, 4, 4, 3), dtype=np.uint8)
    frames[..., 1] = 255
    frames[idx, :, :, 2] = 51  # channel 2 is 51 exactly on the sampled frames, 0 elsewhere
    s = image_episode_stats(frames)
    assert np.asarray(s["mean"]).shape == (3, 1, 1) and s["count"].tolist() == [100]
    np.testing.assert_allclose(np.asarray(s["mean"]).reshape(3), [0.0, 1.0, 0.2], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s["min"]).reshape(3), [0.0, 1.0, 0.2], rtol=1e-6)
    gray = image_episode_stats(np.arange(2 * 2 * 2, dtype=np.uint8).reshape(2, 2, 2, 1) * 30)
    assert np.asarray(gray["mean"]).shape == (3, 1, 1) and len({float(v) for v in np.asarray(gray["mean"]).reshape(3)}) == 1
    np.testing.assert_allclose(np.asarray(gray["mean"]).reshape(3)[0], 105 / 255, rtol=1e-6)


def test_stats_json_is_the_count_weighted_fold_of_the_episodes(tmp_path: Path):
    """meta/stats.json = count-weighted means of the episodes' stats (quantiles too), parallel-variance std, min/max."""
    eps = _episodes(lengths=(3, 5, 8, 1))
    ds = write_demos(tmp_path / "agg", eps, fps=10)
    stats = json.loads((ds / STATS_PATH).read_text())
    table = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet")
    n = np.array([3, 5, 8, 1], dtype=np.float64)
    for feat in ("action", "observation.state", "observation.environment_state", CAM):
        col = {s: np.array(table.column(f"stats/{feat}/{s}").to_pylist(), dtype=np.float64) for s in ("mean", "std", "q01", "q50", "q99", "min", "max", "count")}
        w = col["count"].reshape(-1, *[1] * (col["mean"].ndim - 1))
        assert stats[feat]["count"] == [int(col["count"].sum())]
        for q in ("mean", "q01", "q50", "q99"):
            np.testing.assert_allclose(stats[feat][q], (col[q] * w).sum(0) / w.sum(), rtol=1e-6, atol=1e-9)
        mean = (col["mean"] * w).sum(0) / w.sum()
        np.testing.assert_allclose(stats[feat]["std"], np.sqrt(((col["std"] ** 2 + (col["mean"] - mean) ** 2) * w).sum(0) / w.sum()), rtol=1e-6, atol=1e-9)
        assert np.array_equal(stats[feat]["min"], col["min"].min(0)) and np.array_equal(stats[feat]["max"], col["max"].max(0))
    assert table.schema.field(f"stats/{CAM}/mean").type == pa.list_(pa.list_(pa.list_(pa.float64())))  # (3, 1, 1) as LeRobot
    acts = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(stats["action"]["mean"], acts.mean(0), rtol=1e-5, atol=1e-6)  # same frames, same mean
    np.testing.assert_allclose(stats["action"]["std"], acts.std(0), rtol=1e-4, atol=1e-6)
    # The set's q50 is the mean of the episodes' medians (LeRobot's), not the median of all frames.
    ep_q50 = np.array(table.column("stats/action/q50").to_pylist())
    np.testing.assert_allclose(stats["action"]["q50"], (ep_q50 * n[:, None]).sum(0) / n.sum(), rtol=1e-12)
    assert stats["timestamp"]["max"] == [0.7]  # frame_index / fps in float64, as LeRobot's buffer holds it
    assert stats["task_index"]["q99"] != stats["task_index"]["max"]


def test_demo_set_hash_does_not_depend_on_the_stats(tmp_path: Path):
    """The hash covers frames only: rewriting meta/stats.json leaves it alone; demo_stats is what was written."""
    from sambar_artifacts.data import demo_stats

    d = load_demos(write_demos(tmp_path / "h", _episodes()))
    written = json.loads((tmp_path / "h" / STATS_PATH).read_text())
    assert demo_stats(d) == {k: written[k] for k in d.feature_keys}
    (tmp_path / "h" / STATS_PATH).write_text(json.dumps({k: {**v, "q50": v["mean"]} for k, v in written.items()}))
    assert load_demos(tmp_path / "h").sha256 == d.sha256
