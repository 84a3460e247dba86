"""The content hash of a demo set: every feature, independent of the files it was read from."""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING

import numpy as np

from .video import VideoColumn

if TYPE_CHECKING:
    from .demoset import DemoSet

_HASH_TAG = b"sambar-demos-sha256-v1\n"


def demo_hash(demo: DemoSet) -> str:
    """SHA-256 over a set's frames.

    Covers, in order: a version tag; ``fps``, ``obs_dim``, ``act_dim`` and the frame count;
    the instructions and task names (JSON, task_index order); then the raw little-endian
    bytes of ``observations`` (float32), ``actions`` (float32), ``episode_index`` and
    ``task_index`` (int64); then, for each further feature in key order, a JSON line with its
    key, dtype and shape and its raw bytes (images uint8 HWC, vectors float32). A video feature
    is covered by its encoded form instead (:meth:`~.video.VideoColumn.digest`): its info.json
    entry (codec included), ``video_path``, each episode's file and ``from``/``to`` timestamps,
    the stored frame timestamps and the bytes of every mp4 file, so changing one byte of a video
    changes the hash (and the same frames stored as PNG images hash differently). A set of state
    and action only hashes as it did before other features existed. Not covered: parquet
    encoding (PNG compression included), row groups, the stats files, ``robot_type`` and any
    extra info, so writing the same frames again, or loading them back, gives the same hash.
    """
    h = hashlib.sha256(_HASH_TAG)
    header = {
        "fps": demo.fps,
        "obs_dim": demo.obs_dim,
        "act_dim": demo.act_dim,
        "frames": demo.num_frames,
        "instructions": demo.instructions,
        "task_names": demo.task_names,
    }
    h.update(json.dumps(header, sort_keys=True, ensure_ascii=False).encode("utf-8") + b"\n")
    for arr, dt in (
        (demo.observations, "<f4"),
        (demo.actions, "<f4"),
        (demo.episode_index, "<i8"),
        (demo.task_index, "<i8"),
    ):
        h.update(np.ascontiguousarray(arr, dtype=dt).tobytes())
    for key in sorted(demo.columns):
        values = demo.columns[key]
        if isinstance(values, VideoColumn):
            # Encoded bytes, not decoded frames: decoding a large set to hash it would cost as
            # much as a training epoch, and the mp4 bytes pin the frames as well.
            line = {"feature": key, "dtype": "video", "shape": list(values.frame_shape)}
            h.update(b"\n" + json.dumps(line, sort_keys=True).encode("utf-8") + b"\n")
            h.update(values.digest().encode("ascii"))
            continue
        dt = "|u1" if values.dtype == np.uint8 else "<f4"
        line = {"feature": key, "dtype": dt, "shape": list(values.shape[1:])}
        h.update(b"\n" + json.dumps(line, sort_keys=True).encode("utf-8") + b"\n")
        h.update(np.ascontiguousarray(values, dtype=dt).tobytes())
    return h.hexdigest()
