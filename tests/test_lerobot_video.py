"""Demo sets whose images are stored as video, read through LeRobot 0.6.1 (CI's second lane only).

The datasets are written offline by LeRobot's own writer (``LeRobotDataset.create(...,
use_videos=True)``, libsvtav1 as LeRobot's default) and every frame we hand a policy is compared
with what ``LeRobotDataset.__getitem__`` returns for the same index. The refusal of video sets
where lerobot is missing is tested in the main lane (tests/test_data.py, tests/test_lerobot.py).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sambar_artifacts.bundle import Bundle
from sambar_artifacts.policies.lerobot import lerobot_available

pytestmark = pytest.mark.lerobot

HAVE_LEROBOT = lerobot_available()
if not HAVE_LEROBOT and os.environ.get("SAMBAR_LEROBOT_LANE") == "1":
    raise RuntimeError("SAMBAR_LEROBOT_LANE=1 but lerobot does not import: the LeRobot lane must not skip its tests")
if not HAVE_LEROBOT:
    pytest.skip("lerobot is not installed (LeRobot lane only: .ci/lerobot-lane.sh, Python 3.12)", allow_module_level=True)

from tests.test_lerobot import sambar, through_cli, tiny_act_folder  # noqa: E402  (needs lerobot)

CAM = "observation.images.top"
FPS = 10


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def write_video_dataset(root: Path, lengths=(10, 8, 11), size: int = 32, seed: int = 0) -> Path:
    """State, action and one camera stored as video, by LeRobot's own writer (two tasks)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        CAM: {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channel"]},
    }
    ds = LeRobotDataset.create(repo_id="local/video", fps=FPS, features=feats, root=root, use_videos=True, robot_type="sawyer")
    rng = np.random.default_rng(seed)
    for e, n in enumerate(lengths):
        for i in range(n):
            # Smooth content that moves frame to frame (noise alone would be all the codec sees).
            img = np.zeros((size, size, 3), dtype=np.int64)
            img[:, :, 0] = 20 * i
            img[:, :, 1] = 70 * e
            img[8:16, (3 * i) % (size - 6):(3 * i) % (size - 6) + 6, 2] = 255
            img = np.clip(img + rng.integers(0, 30, img.shape), 0, 255).astype(np.uint8)
            ds.add_frame({
                "observation.state": rng.normal(size=4).astype(np.float32),
                "action": rng.uniform(-1, 1, size=2).astype(np.float32),
                CAM: img,
                "task": f"do task {e % 2}",
            })
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def video_set(tmp_path_factory) -> Path:
    before = os.environ.get("HF_HUB_OFFLINE")
    os.environ["HF_HUB_OFFLINE"] = "1"
    try:
        return write_video_dataset(tmp_path_factory.mktemp("video") / "demos")
    finally:
        if before is None:
            os.environ.pop("HF_HUB_OFFLINE", None)
        else:
            os.environ["HF_HUB_OFFLINE"] = before


def _mp4s(root: Path) -> list[Path]:
    return sorted((root / "videos").rglob("*.mp4"))


# --------------------------------------------------------------------------- frames


def test_video_frames_equal_lerobot_items(video_set: Path) -> None:
    """Every frame and every delta window equals LeRobotDataset's, decoded by the backend recorded."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sambar_artifacts.data import load_demos
    from sambar_artifacts.policies.base import image_to_tensor

    info = json.loads((video_set / "meta/info.json").read_text())
    assert info["features"][CAM]["dtype"] == "video" and info["features"][CAM]["info"]["video.codec"] == "av1"
    assert _mp4s(video_set) and not list((video_set / "data").rglob("*.png"))
    demos = load_demos(video_set)
    backend = demos.reference()["video_backend"]
    assert backend in ("torchcodec", "pyav") and demos.features[CAM]["dtype"] == "video"
    assert f"video_backend={backend}" in repr(demos)
    deltas = [-2, -1, 0, 3]
    ref = LeRobotDataset("local/video", root=video_set, video_backend=backend, delta_timestamps={CAM: [d / FPS for d in deltas]})
    plain = LeRobotDataset("local/video", root=video_set, video_backend=backend)
    assert len(ref) == demos.num_frames == 29
    col = demos.column(CAM)
    assert col.shape == (29, 32, 32, 3) and col.dtype == np.uint8
    frames = np.arange(demos.num_frames)
    window, pad = demos.window(CAM, frames, deltas)
    ours_now = image_to_tensor(col[frames])
    ours_win = image_to_tensor(window)
    for i in range(len(ref)):
        item, now = ref[i], plain[i]
        assert now[CAM].dtype == ours_now.dtype == torch.float32
        assert torch.equal(ours_now[i], now[CAM]), i
        assert torch.equal(ours_win[i], item[CAM]), i
        assert torch.equal(torch.from_numpy(pad[i]), item[f"{CAM}_is_pad"]), i
    assert pad.any() and not pad.all()  # episode ends are padded, not crossed
    # the frames do differ from frame to frame (a test on a constant video would prove nothing)
    assert not np.array_equal(col[0], col[1])


def test_video_frames_decoded_on_access_not_at_load(video_set: Path) -> None:
    from sambar_artifacts.data import load_demos

    demos = load_demos(video_set)
    source = demos.column(CAM).sources[0]
    assert not source._cache  # loading decodes nothing beyond the one probe frame
    first = demos.column(CAM)[[0, 3]]
    assert list(source._cache) == [0]  # only the episode asked for
    # with no room for whole episodes, frames are decoded per request: same pixels, nothing kept
    tight = load_demos(video_set, video_backend=source.backend, video_cache_bytes=0)
    everything = np.asarray(demos.column(CAM))
    assert np.array_equal(tight.column(CAM)[np.arange(29)[::-1]], everything[::-1])
    assert np.array_equal(tight.column(CAM)[[0, 3]], first)
    assert not tight.column(CAM).sources[0]._cache
    # subsets and concatenations stay lazy and index the same frames
    sub = demos.subset(["do task 1"])
    assert np.array_equal(np.asarray(sub.column(CAM)), everything[10:18])
    assert np.array_equal(sub.episode(0).features[CAM], everything[10:18])
    from sambar_artifacts.data import concat_demos

    both = concat_demos([sub, demos])
    assert np.array_equal(both.column(CAM)[8:], everything) and both.sha256 != demos.sha256


def test_video_backend_choice_and_errors(video_set: Path, tmp_path: Path) -> None:
    from sambar_artifacts.data import load_demos
    from sambar_artifacts.data.video import lerobot_video_import_error
    from sambar_artifacts.errors import DemoError

    assert lerobot_video_import_error() is None
    assert load_demos(video_set, video_backend="pyav").reference()["video_backend"] == "pyav"
    with pytest.raises(DemoError, match=r"^video_backend must be one of torchcodec, pyav"):
        load_demos(video_set, video_backend="ffmpeg")
    # torchcodec is LeRobot's first choice; where it cannot load (no FFmpeg shared libraries, as
    # in this lane) asking for it alone is a one-line error naming the file and why
    try:
        chosen = load_demos(video_set, video_backend="torchcodec").reference()["video_backend"]
    except DemoError as exc:
        msg = str(exc)
        assert "\n" not in msg and msg.startswith(str(_mp4s(video_set)[0])) and "no video decoder works here (torchcodec: " in msg
        assert load_demos(video_set).reference()["video_backend"] == "pyav"  # the automatic choice fell back
    else:
        assert chosen == "torchcodec" == load_demos(video_set).reference()["video_backend"]
    broken = shutil.copytree(video_set, tmp_path / "missing")
    _mp4s(broken)[0].unlink()
    with pytest.raises(DemoError, match=r"file-000\.mp4: missing \(the video of feature 'observation.images.top', episode 0\)"):
        load_demos(broken)


def test_hash_covers_the_mp4_bytes(video_set: Path, tmp_path: Path) -> None:
    from sambar_artifacts.data import load_demos, write_demos

    base = load_demos(video_set).sha256
    same = shutil.copytree(video_set, tmp_path / "same")
    assert load_demos(same).sha256 == base  # the hash does not depend on where the set lies
    changed = shutil.copytree(video_set, tmp_path / "changed")
    mp4 = _mp4s(changed)[0]
    data = bytearray(mp4.read_bytes())
    data[-1] ^= 1  # one byte of the last frame's data
    mp4.write_bytes(bytes(data))
    assert load_demos(changed).sha256 != base
    # the decoded frames written again as PNG images are the same pixels, another set (and hash)
    demos = load_demos(video_set)
    as_png = load_demos(write_demos(tmp_path / "png", list(demos.episodes()), fps=FPS))
    assert as_png.features[CAM]["dtype"] == "image"
    assert np.array_equal(as_png.column(CAM), np.asarray(demos.column(CAM)))
    assert as_png.sha256 != base


# --------------------------------------------------------------------------- CLI


def test_image_policy_on_a_video_set_through_cli(video_set: Path, tmp_path: Path) -> None:
    """init from a LeRobot folder → fisher → finetune sambar → verify on a video set; the decoder is recorded."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sambar_artifacts.data import load_demos
    from sambar_artifacts.policies import get_family
    from sambar_artifacts.policies.lerobot import read_checkpoint_folder
    from sambar_artifacts.policies.registry import build_policy

    folder = tiny_act_folder(tmp_path / "act", video_set, image=True, chunk=3)
    # the training samples equal LeRobot's own items (video frames, action chunks) after its preprocessor
    family = get_family("lerobot")
    model = build_policy(family, read_checkpoint_folder(folder))
    demos = load_demos(video_set)
    ours = family.batches(model, demos)[torch.arange(demos.num_frames)]
    ref = LeRobotDataset("local/video", root=video_set, video_backend=demos.reference()["video_backend"], delta_timestamps={"action": [i / FPS for i in range(3)]})
    items = [ref[i] for i in range(len(ref))]
    theirs = model.sambar_preprocessor({
        **{k: torch.stack([it[k] for it in items]) for k in ("observation.state", CAM, "action", "action_is_pad")},
        "task": [it["task"] for it in items],
    })
    for key in ("observation.state", CAM, "action", "action_is_pad"):
        assert torch.equal(ours[key], theirs[key]), key

    child, _ = through_cli(tmp_path, folder, video_set)
    b = Bundle.load(child)
    prov = b.manifest.importance_provenance
    backend = demos.reference()["video_backend"]
    assert prov["loss"] == "lerobot-act:l1+kl"
    entry = b.tasks[-1]
    assert entry["name"] == "new" and entry["demos"]["sha256"] == demos.sha256
    assert entry["demos"]["features"] == [CAM] and entry["demos"]["video_backend"] == backend
    from sambar_artifacts.importance_file import load_importance

    _, fisher_prov = load_importance(tmp_path / "omega0.safetensors")  # `sambar fisher` on the video set
    assert fisher_prov["demos"]["sha256"] == demos.sha256 and fisher_prov["demos"]["video_backend"] == backend
    assert any(k.startswith("model.backbone.") for k in b.importance)  # the camera reached the policy
    assert "OK" in sambar("verify", child)
