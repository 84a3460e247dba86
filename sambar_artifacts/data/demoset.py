"""Demonstration sets in memory: every feature of a LeRobotDataset v3, episode-aware windows.

LeRobot calls the language instruction the "task". A suite's task *name* (``pick-place-v3``)
is kept beside it in ``info.json`` under ``"sambar": {"task_names": [...]}``; a dataset written by
LeRobot itself has no such key and its instructions double as names.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DemoError
from .layout import ACTION_KEY, FORMAT, IMAGE_NAMES, INDEX_FEATURES, STATE_KEY
from .video import VideoColumn
from .video import concat as concat_video


@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous; compare fields explicitly
class Episode:
    """One demonstration.

    Attributes:
        observations: ``(T, obs_dim)`` float32, the state before each action (``observation.state``).
        actions: ``(T, act_dim)`` float32.
        task: Task name, e.g. ``"pick-place-v3"``.
        instruction: Language instruction (LeRobot's "task" string).
        features: Other per-frame features by LeRobot key, e.g. ``observation.images.top``
            as uint8 ``(T, H, W, C)`` or ``observation.environment_state`` as float ``(T, d)``.
    """

    observations: np.ndarray
    actions: np.ndarray
    task: str
    instruction: str
    features: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.observations.shape[0])


def feature_info(key: str, values: np.ndarray | VideoColumn) -> dict[str, Any]:
    """The ``info.json`` entry of a per-frame array: uint8 ``(N, H, W, C)`` is an image, a
    :class:`~.video.VideoColumn` a video, else float32 vectors."""
    if isinstance(values, VideoColumn):
        return {"dtype": "video", "shape": list(values.frame_shape), "names": list(IMAGE_NAMES)}
    if values.dtype == np.uint8 and values.ndim == 4:
        return {"dtype": "image", "shape": list(values.shape[1:]), "names": list(IMAGE_NAMES)}
    return {"dtype": "float32", "shape": list(values.shape[1:]), "names": None}


def _as_column(key: str, values: np.ndarray | VideoColumn, where: str) -> np.ndarray | VideoColumn:
    if isinstance(values, VideoColumn):  # decoded on access, never held whole
        if values.frame_shape[2] not in (1, 3, 4):
            raise DemoError(f"{where}: video feature {key!r} must have 1, 3 or 4 channels, got {list(values.frame_shape)}")
        return values
    arr = np.asarray(values)
    if arr.dtype == np.uint8 and arr.ndim == 4:
        if arr.shape[3] not in (1, 3, 4):
            raise DemoError(f"{where}: image feature {key!r} must be (T, H, W, C) with C in 1, 3, 4, got {arr.shape}")
        return np.ascontiguousarray(arr)
    if arr.ndim != 2 or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise DemoError(f"{where}: feature {key!r} must be uint8 images (T, H, W, C) or numeric vectors (T, d), got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


class DemoSet:
    """A demonstration set held in memory.

    Attributes:
        path: Directory it was loaded from, or ``None`` for sets built in memory.
        observations: ``(N, obs_dim)`` float32, ``observation.state`` of all frames.
        actions: ``(N, act_dim)`` float32.
        columns: Every other feature by key (images uint8 ``(N, H, W, C)``, vectors float32;
            video features a lazy :class:`~.video.VideoColumn` that indexes like the uint8 array).
        episode_index: ``(N,)`` int64, contiguous episodes numbered 0..E-1 in order.
        task_index: ``(N,)`` int64 into ``instructions`` / ``task_names``.
        instructions: task_index -> instruction (LeRobot "task" string).
        task_names: task_index -> task name.
        fps: Frames per second of the recording.
        sources: For sets built by :func:`concat_demos` / :meth:`subset`, the references of the
            sets they came from.
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        episode_index: np.ndarray,
        task_index: np.ndarray,
        instructions: Sequence[str],
        task_names: Sequence[str] | None = None,
        fps: int = 80,
        path: str | Path | None = None,
        sources: Sequence[dict] = (),
        *,
        columns: Mapping[str, np.ndarray | VideoColumn] | None = None,
        feature_names: Mapping[str, Any] | None = None,
    ) -> None:
        where = str(path) if path is not None else "demo set"
        self.path = Path(path) if path is not None else None
        self.observations = np.ascontiguousarray(observations, dtype=np.float32)
        self.actions = np.ascontiguousarray(actions, dtype=np.float32)
        self.episode_index = np.ascontiguousarray(episode_index, dtype=np.int64)
        self.task_index = np.ascontiguousarray(task_index, dtype=np.int64)
        self.instructions = [str(s) for s in instructions]
        self.task_names = [str(s) for s in task_names] if task_names is not None else list(self.instructions)
        self.fps = int(fps)
        self.sources = [dict(s) for s in sources]
        reserved = [k for k in (columns or {}) if k in (STATE_KEY, ACTION_KEY, "timestamp", *INDEX_FEATURES)]
        if reserved:
            raise DemoError(f"{where}: columns may not redefine {', '.join(reserved)}")
        self.columns = {k: _as_column(k, v, where) for k, v in sorted((columns or {}).items())}
        self._names = dict(feature_names or {})  # info.json "names" of features, kept on a round trip
        check_arrays(where, self)
        # Episode boundaries: episode_index is validated to be 0..E-1, contiguous and sorted.
        starts = np.flatnonzero(np.r_[True, np.diff(self.episode_index) != 0])
        self._from = starts.astype(np.int64)
        self._to = np.r_[starts[1:], len(self.episode_index)].astype(np.int64)

    # -- sizes ------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.observations.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(len(self._from))

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def episode_bounds(self) -> np.ndarray:
        """``(E, 2)`` int64 array of ``[from, to)`` frame ranges, one row per episode."""
        return np.stack([self._from, self._to], axis=1)

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        extra = f", features={list(self.columns)}" if self.columns else ""
        if self.video_backends:
            extra += f", video_backend={'/'.join(self.video_backends)}"
        return (
            f"DemoSet(path={str(self.path) if self.path else None!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, tasks={self.task_names!r}{extra})"
        )

    # -- features ---------------------------------------------------------------------------
    @property
    def feature_keys(self) -> list[str]:
        """The data features (``observation.*``, ``action``), without timestamp and indices."""
        return [STATE_KEY, ACTION_KEY, *self.columns]

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        """``info.json`` features: every data feature, then timestamp and the index columns."""
        out = {
            STATE_KEY: {"dtype": "float32", "shape": [self.obs_dim], "names": self._names.get(STATE_KEY)},
            ACTION_KEY: {"dtype": "float32", "shape": [self.act_dim], "names": self._names.get(ACTION_KEY)},
        }
        for k, v in self.columns.items():
            info = feature_info(k, v)
            if k in self._names and info["dtype"] != "image":
                info["names"] = self._names[k]
            out[k] = info
        out["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        out.update({k: {"dtype": "int64", "shape": [1], "names": None} for k in INDEX_FEATURES})
        return out

    @property
    def video_backends(self) -> list[str]:
        """The decoder backends of the video features (empty when there are none)."""
        out: list[str] = []
        for v in self.columns.values():
            if isinstance(v, VideoColumn):
                out.extend(b for b in v.backends if b not in out)
        return out

    @cached_property
    def frame_index(self) -> np.ndarray:
        """``(N,)`` int64 position of each frame in its episode."""
        return np.arange(self.num_frames, dtype=np.int64) - np.repeat(self._from, self._to - self._from)

    def column(self, key: str) -> np.ndarray | VideoColumn:
        """All frames of one feature (frames on dim 0; images uint8 ``(N, H, W, C)``; video
        features a :class:`~.video.VideoColumn`, which decodes the frames it is indexed with).

        Raises:
            DemoError: The set has no such feature.
        """
        if key == STATE_KEY:
            return self.observations
        if key == ACTION_KEY:
            return self.actions
        if key in self.columns:
            return self.columns[key]
        if key == "episode_index":
            return self.episode_index
        if key == "task_index":
            return self.task_index
        if key == "frame_index":
            return self.frame_index
        if key == "index":
            return np.arange(self.num_frames, dtype=np.int64)
        if key == "timestamp":
            return (self.frame_index / self.fps).astype(np.float32)
        raise DemoError(f"{self._where()}: no feature {key!r} (it has: {', '.join(self.feature_keys)})")

    def window(self, key: str, frame_idx: np.ndarray, deltas: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``frame + d`` for each ``d`` in ``deltas``, never crossing an episode boundary.

        LeRobot's semantics: an offset before the episode's first frame or after its last is
        clamped to that frame and marked padded.

        Returns:
            ``(values, is_pad)``: values ``(len(frame_idx), len(deltas), *feature_shape)``,
            is_pad bool ``(len(frame_idx), len(deltas))``.

        Raises:
            DemoError: Unknown feature, no deltas, or frame indices out of range.
        """
        frames = np.asarray(frame_idx, dtype=np.int64).reshape(-1)
        d = np.asarray(list(deltas), dtype=np.int64)
        if d.size == 0:
            raise DemoError(f"{self._where()}: window({key!r}) needs at least one delta")
        if frames.size and (frames.min() < 0 or frames.max() >= self.num_frames):
            raise DemoError(f"{self._where()}: frame indices must lie in 0..{self.num_frames - 1}")
        values = self.column(key)
        ep = self.episode_index[frames]
        lo, hi = self._from[ep][:, None], self._to[ep][:, None] - 1
        query = frames[:, None] + d[None, :]
        is_pad = (query < lo) | (query > hi)
        return values[np.clip(query, lo, hi)], is_pad

    # -- content ----------------------------------------------------------------------------
    def episode(self, i: int) -> Episode:
        """Return episode ``i`` as an :class:`Episode` (arrays are copies)."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range 0..{self.num_episodes - 1}")
        a, b = int(self._from[i]), int(self._to[i])
        t = int(self.task_index[a])
        return Episode(
            observations=self.observations[a:b].copy(),
            actions=self.actions[a:b].copy(),
            task=self.task_names[t],
            instruction=self.instructions[t],
            features={k: v[a:b].copy() for k, v in self.columns.items()},
        )

    def episodes(self) -> Iterator[Episode]:
        """Iterate over all episodes in order."""
        for i in range(self.num_episodes):
            yield self.episode(i)

    def frame_instructions(self) -> list[str]:
        """The instruction of every frame (length ``num_frames``), for language-conditioned training."""
        return [self.instructions[t] for t in self.task_index.tolist()]

    @cached_property
    def sha256(self) -> str:
        """Content hash of every feature (see :func:`sambar_artifacts.data.hashing.demo_hash`)."""
        from .hashing import demo_hash

        return demo_hash(self)

    def reference(self) -> dict:
        """A JSON-able description for the task ledger.

        ``ref`` is the directory the set was loaded from, or ``None`` for a set built in memory
        (then ``sources`` lists the sets it was built from). ``features`` lists the features
        beyond state and action, when there are any; ``video_backend`` which decoder read
        the video features, when there are any.
        """
        ref: dict[str, Any] = {
            "ref": str(self.path) if self.path is not None else None,
            "sha256": self.sha256,
            "episodes": self.num_episodes,
            "frames": self.num_frames,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "format": FORMAT,
        }
        if self.columns:
            ref["features"] = list(self.columns)
        if self.video_backends:
            ref["video_backend"] = "/".join(self.video_backends)
        if self.sources:
            ref["sources"] = self.sources
        return ref

    def subset(self, task_names: Sequence[str]) -> DemoSet:
        """Keep the episodes of the given task names (renumbering episodes and tasks).

        Raises:
            DemoError: A name is not in the set, or nothing is left.
        """
        if isinstance(task_names, str):
            task_names = [task_names]
        wanted = list(dict.fromkeys(task_names))
        unknown = [n for n in wanted if n not in self.task_names]
        if unknown:
            raise DemoError(
                f"{self._where()}: no task(s) {', '.join(unknown)} in this demo set "
                f"(it has: {', '.join(dict.fromkeys(self.task_names))})"
            )
        keep_tasks = [i for i, n in enumerate(self.task_names) if n in wanted]
        remap = np.full(len(self.task_names), -1, dtype=np.int64)
        remap[keep_tasks] = np.arange(len(keep_tasks))
        mask = remap[self.task_index] >= 0
        if not mask.any():  # only possible for tasks without frames
            raise DemoError(f"{self._where()}: subset {wanted} has no frames")
        old_ep = self.episode_index[mask]
        new_ep = np.cumsum(np.r_[True, np.diff(old_ep) != 0]) - 1
        used = np.unique(remap[self.task_index[mask]])
        # Drop instruction entries with no frames so total_tasks matches what is present.
        final = np.full(len(keep_tasks), -1, dtype=np.int64)
        final[used] = np.arange(len(used))
        return DemoSet(
            self.observations[mask],
            self.actions[mask],
            new_ep,
            final[remap[self.task_index[mask]]],
            [self.instructions[keep_tasks[i]] for i in used],
            [self.task_names[keep_tasks[i]] for i in used],
            fps=self.fps,
            sources=[{**self.reference(), "subset": wanted}],
            columns={k: v.take(mask) if isinstance(v, VideoColumn) else v[mask] for k, v in self.columns.items()},
            feature_names=self._names,
        )

    def _where(self) -> str:
        return str(self.path) if self.path is not None else "demo set"


# ---------------------------------------------------------------------------------------------
# validation shared by the constructor and the reader


def _check_finite(where: str, name: str, arr: np.ndarray, ep: np.ndarray) -> None:
    bad = ~np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DemoError(f"{where}: {name} contain NaN/inf ({int(bad.sum())} frames, first frame {row}, episode {int(ep[row])})")


def check_arrays(where: str, demo: DemoSet) -> None:
    """Shapes, finiteness, task table and episode numbering of a set's arrays.

    Raises:
        DemoError: The first problem found.
    """
    obs, act, ep, ti = demo.observations, demo.actions, demo.episode_index, demo.task_index
    instructions, task_names, fps = demo.instructions, demo.task_names, demo.fps
    if obs.ndim != 2 or act.ndim != 2:
        raise DemoError(f"{where}: observations and actions must be 2-D, got {obs.shape} and {act.shape}")
    n = obs.shape[0]
    if n == 0:
        raise DemoError(f"{where}: empty demo set (0 frames)")
    if obs.shape[1] == 0 or act.shape[1] == 0:
        raise DemoError(f"{where}: zero-width observations or actions ({obs.shape}, {act.shape})")
    if act.shape[0] != n or ep.shape != (n,) or ti.shape != (n,):
        raise DemoError(
            f"{where}: frame counts disagree (observations {n}, actions {act.shape[0]}, "
            f"episode_index {ep.shape}, task_index {ti.shape})"
        )
    for key, values in demo.columns.items():
        if values.shape[0] != n:
            raise DemoError(f"{where}: feature {key!r} has {values.shape[0]} frames, observations have {n}")
    _check_finite(where, "observations", obs, ep)
    _check_finite(where, "actions", act, ep)
    for key, values in demo.columns.items():
        if values.dtype != np.uint8:
            _check_finite(where, key, values, ep)
    if fps <= 0:
        raise DemoError(f"{where}: fps must be positive, got {fps}")
    if len(instructions) == 0 or len(task_names) != len(instructions):
        raise DemoError(f"{where}: {len(instructions)} instructions but {len(task_names)} task names")
    if len(set(instructions)) != len(instructions):
        raise DemoError(f"{where}: duplicate instruction strings in the task table")
    if ti.min() < 0 or ti.max() >= len(instructions):
        raise DemoError(
            f"{where}: task_index out of range 0..{len(instructions) - 1} "
            f"(found {int(ti.min())}..{int(ti.max())})"
        )
    if ep[0] != 0 or np.any(np.diff(ep) < 0) or np.any(np.diff(ep) > 1):
        raise DemoError(f"{where}: episode_index must run 0,0,..,1,1,.. contiguously from 0")
    starts = np.flatnonzero(np.r_[True, np.diff(ep) != 0])
    ends = np.r_[starts[1:], n]
    for a, b in zip(starts.tolist(), ends.tolist()):
        if np.any(ti[a:b] != ti[a]):
            raise DemoError(f"{where}: episode {int(ep[a])} mixes several task_index values")


# ---------------------------------------------------------------------------------------------
# combining sets


def _concat_column(parts: list[np.ndarray | VideoColumn]) -> np.ndarray | VideoColumn:
    if all(isinstance(p, VideoColumn) for p in parts):
        return concat_video(parts)
    return np.concatenate(parts)  # concat_demos refuses a video feature beside an image one


def concat_demos(sets: Sequence[DemoSet]) -> DemoSet:
    """Concatenate demo sets (multi-task pretraining, co-training).

    Episodes keep their order (set by set) and are renumbered; tasks are merged by instruction
    string, in order of first appearance.

    Raises:
        DemoError: No sets, or sets whose features (dims, images) or fps disagree, or an
            instruction that two sets map to different task names.
    """
    sets = list(sets)
    if not sets:
        raise DemoError("concat_demos: no demo sets given")
    first = sets[0]
    instr_to_name: dict[str, str] = {}
    for s in sets:
        if (s.obs_dim, s.act_dim, s.fps) != (first.obs_dim, first.act_dim, first.fps):
            raise DemoError(
                f"{s._where()}: obs/act dims and fps {s.obs_dim}/{s.act_dim}/{s.fps} differ from "
                f"{first._where()} ({first.obs_dim}/{first.act_dim}/{first.fps})"
            )
        mine = {k: s.features[k] for k in s.columns}
        theirs = {k: first.features[k] for k in first.columns}
        if {k: (v["dtype"], v["shape"]) for k, v in mine.items()} != {k: (v["dtype"], v["shape"]) for k, v in theirs.items()}:
            raise DemoError(f"{s._where()}: features {sorted(mine)} differ from {first._where()}'s {sorted(theirs)}")
        for ins, name in zip(s.instructions, s.task_names):
            prev = instr_to_name.setdefault(ins, name)
            if prev != name:
                raise DemoError(f"{s._where()}: instruction {ins!r} is task {name!r} here but {prev!r} in an earlier set")
    instructions = list(instr_to_name)
    pos = {s: i for i, s in enumerate(instructions)}
    ep_offset = 0
    eps, tis = [], []
    for s in sets:
        remap = np.array([pos[i] for i in s.instructions], dtype=np.int64)
        eps.append(s.episode_index + ep_offset)
        tis.append(remap[s.task_index])
        ep_offset += s.num_episodes
    return DemoSet(
        np.concatenate([s.observations for s in sets]),
        np.concatenate([s.actions for s in sets]),
        np.concatenate(eps),
        np.concatenate(tis),
        instructions,
        [instr_to_name[i] for i in instructions],
        fps=first.fps,
        sources=[s.reference() for s in sets],
        columns={k: _concat_column([s.columns[k] for s in sets]) for k in first.columns},
        feature_names=first._names,
    )
