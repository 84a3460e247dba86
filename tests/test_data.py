"""Demo sets beyond state/action: image features round trip, hashes cover them, episode-aware windows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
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
    with pytest.raises(DemoError, match=r"info\.json: feature\(s\) observation.images.wrist are stored as video; reading video features needs lerobot \(pip install lerobot\)"):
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
