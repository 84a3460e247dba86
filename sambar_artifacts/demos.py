"""Demonstration sets in the LeRobotDataset v3 layout (state + action, no video).

The on-disk layout is the one LeRobot 0.6.x writes and reads (see ``shared/notes/lerobot-v3.md``)::

    meta/info.json                           codebase_version "v3.0", features, totals, fps
    meta/stats.json                          per-feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                       indexed by the task string (pandas metadata)
    meta/episodes/chunk-000/file-000.parquet one row per episode, with per-episode stats
    data/chunk-000/file-000.parquet          one row per frame, one row group per episode

LeRobot calls the language instruction the "task". Meta-World's task *name* (``pick-place-v3``)
is kept beside it in ``info.json`` under ``"sambar": {"task_names": [...]}``; a dataset written by
LeRobot itself has no such key and its instructions double as names.

Only JSON and parquet are read; nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import numbers
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .atomic import atomic_dir
from .errors import DemoError

CODEBASE_VERSION = "v3.0"
FORMAT = "lerobot-v3"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-000/file-000.parquet"
DATA_PATH_TEMPLATE = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EXTRA_KEY = "sambar"  # our own section of info.json; LeRobot ignores unknown keys
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# LeRobot's default tolerance when it checks timestamps against 1/fps.
TIMESTAMP_TOLERANCE_S = 1e-4
_INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")
_HASH_TAG = b"sambar-demos-sha256-v1\n"


@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous; compare fields explicitly
class Episode:
    """One demonstration.

    Attributes:
        observations: ``(T, obs_dim)`` float32, the observation before each action.
        actions: ``(T, act_dim)`` float32.
        task: Task name, e.g. ``"pick-place-v3"``.
        instruction: Language instruction (LeRobot's "task" string).
    """

    observations: np.ndarray
    actions: np.ndarray
    task: str
    instruction: str

    def __len__(self) -> int:
        return int(self.observations.shape[0])


class DemoSet:
    """A demonstration set held in memory (small state datasets).

    Attributes:
        path: Directory it was loaded from, or ``None`` for sets built in memory.
        observations: ``(N, obs_dim)`` float32, all frames.
        actions: ``(N, act_dim)`` float32.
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
    ) -> None:
        where = str(path) if path is not None else "demo set"
        self.path = Path(path) if path is not None else None
        self.observations = np.ascontiguousarray(observations, dtype=np.float32)
        self.actions = np.ascontiguousarray(actions, dtype=np.float32)
        self.episode_index = np.ascontiguousarray(episode_index, dtype=np.int64)
        self.task_index = np.ascontiguousarray(task_index, dtype=np.int64)
        self.instructions = [str(s) for s in instructions]
        self.task_names = (
            [str(s) for s in task_names] if task_names is not None else list(self.instructions)
        )
        self.fps = int(fps)
        self.sources = [dict(s) for s in sources]
        _check_arrays(
            where, self.observations, self.actions, self.episode_index, self.task_index,
            self.instructions, self.task_names, self.fps,
        )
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
        return (
            f"DemoSet(path={str(self.path) if self.path else None!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, tasks={self.task_names!r})"
        )

    # -- content --------------------------------------------------------------------------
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
        """Content hash of the frames, independent of the files they were read from.

        Covers, in order: a version tag; ``fps``, ``obs_dim``, ``act_dim`` and the frame count;
        the instructions and task names (JSON, task_index order); then the raw little-endian
        bytes of ``observations`` (float32), ``actions`` (float32), ``episode_index`` and
        ``task_index`` (int64). Not covered: parquet encoding, compression, row groups, the
        stats files, ``robot_type`` and any extra info. Writing the same frames again, or
        loading them back, therefore gives the same hash.
        """
        h = hashlib.sha256(_HASH_TAG)
        header = {
            "fps": self.fps,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "frames": self.num_frames,
            "instructions": self.instructions,
            "task_names": self.task_names,
        }
        h.update(json.dumps(header, sort_keys=True, ensure_ascii=False).encode("utf-8") + b"\n")
        for arr, dt in (
            (self.observations, "<f4"),
            (self.actions, "<f4"),
            (self.episode_index, "<i8"),
            (self.task_index, "<i8"),
        ):
            h.update(np.ascontiguousarray(arr, dtype=dt).tobytes())
        return h.hexdigest()

    def reference(self) -> dict:
        """A JSON-able description for the task ledger.

        ``ref`` is the directory the set was loaded from, or ``None`` for a set built in memory
        (then ``sources`` lists the sets it was built from).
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
        )

    def _where(self) -> str:
        return str(self.path) if self.path is not None else "demo set"


# ---------------------------------------------------------------------------------------------
# validation shared by the constructor and the reader


def _check_arrays(
    where: str,
    obs: np.ndarray,
    act: np.ndarray,
    ep: np.ndarray,
    ti: np.ndarray,
    instructions: list[str],
    task_names: list[str],
    fps: int,
) -> None:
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
    for name, arr in (("observations", obs), ("actions", act)):
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DemoError(
                f"{where}: {name} contain NaN/inf ({int(bad.sum())} frames, first frame {row}, "
                f"episode {int(ep[row])})"
            )
    if fps <= 0:
        raise DemoError(f"{where}: fps must be positive, got {fps}")
    if len(instructions) == 0 or len(task_names) != len(instructions):
        raise DemoError(
            f"{where}: {len(instructions)} instructions but {len(task_names)} task names"
        )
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
# writing


def _stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature stats over frames (axis 0); std is the population std."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    qs = np.quantile(x, QUANTILES, axis=0)
    out: dict[str, list] = {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(x.shape[0])],
    }
    for q, row in zip(QUANTILES, qs):
        out[f"q{round(q * 100):02d}"] = row.tolist()
    return out


def _fixed_list(values: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(
        pa.array(values.reshape(-1), type=pa.float32()), values.shape[1]
    )


def _pandas_tasks_table(instructions: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=Index(tasks, name="task"))``.

    pandas is not a dependency, so its metadata is written by hand: ``index_columns: ["task"]``
    makes ``pd.read_parquet`` restore the strings as the index, which is what LeRobot's
    ``meta.tasks.iloc[task_index].name`` returns. Without it the "task string" is the integer
    index (the silent pitfall in the notes).
    """
    table = pa.table(
        {
            "task_index": pa.array(range(len(instructions)), type=pa.int64()),
            "task": pa.array(instructions, type=pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode("utf-8")})


def _looks_like_dataset(path: Path) -> bool:
    return (path / INFO_PATH).is_file() or (path.is_dir() and not any(path.iterdir()))


def _task_table(episodes: Sequence[Episode], where: str) -> tuple[list[str], list[str]]:
    """Unique instructions in order of first appearance, with their task names."""
    instr_to_name: dict[str, str] = {}
    for i, e in enumerate(episodes):
        if not isinstance(e.instruction, str) or not e.instruction:
            raise DemoError(f"{where}: episode {i} has an empty instruction")
        if not isinstance(e.task, str) or not e.task:
            raise DemoError(f"{where}: episode {i} has an empty task name")
        prev = instr_to_name.setdefault(e.instruction, e.task)
        if prev != e.task:
            raise DemoError(
                f"{where}: instruction {e.instruction!r} is used by two task names "
                f"({prev!r} and {e.task!r}); LeRobot keys tasks by instruction"
            )
    return list(instr_to_name), list(instr_to_name.values())


def write_demos(
    path: str | Path,
    episodes: Sequence[Episode],
    fps: int = 80,
    robot_type: str = "sawyer",
    overwrite: bool = False,
    extra_info: dict | None = None,
) -> Path:
    """Write episodes as a LeRobotDataset v3 directory, atomically.

    Everything is written into a temporary sibling directory, fsynced and renamed into place;
    with ``overwrite`` an existing dataset is swapped out in one ``renameat2(RENAME_EXCHANGE)``
    on Linux (two renames elsewhere), so readers see the old set or the new one, never a mix.

    Args:
        path: Target directory.
        episodes: The episodes, in order; each becomes one row group of the data file.
        fps: Recording rate; timestamps are ``frame_index / fps``.
        robot_type: ``info.json`` robot_type.
        overwrite: Replace an existing dataset at ``path``.
        extra_info: JSON-able extras stored in ``info.json`` under ``"sambar"`` (beside
            ``task_names``), e.g. how the demos were generated.

    Returns:
        The dataset directory.

    Raises:
        DemoError: No episodes, inconsistent shapes, NaN, a target that exists (without
            ``overwrite``) or is not a dataset directory.
    """
    path = Path(path)
    where = str(path)
    episodes = list(episodes)
    if not episodes:
        raise DemoError(f"{where}: refusing to write an empty demo set (0 episodes)")
    if not isinstance(fps, numbers.Integral) or isinstance(fps, bool) or fps <= 0:
        raise DemoError(f"{where}: fps must be a positive integer, got {fps!r}")
    fps = int(fps)
    extra = dict(extra_info or {})
    if "task_names" in extra:
        raise DemoError(f"{where}: extra_info may not set 'task_names' (it is derived from the episodes)")
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise DemoError(f"{where}: already exists (pass overwrite=True to replace it)")
        if not path.is_dir() or not _looks_like_dataset(path):
            raise DemoError(f"{where}: exists and is not a demo dataset directory; not replacing it")

    obs_list, act_list = [], []
    for i, e in enumerate(episodes):
        o = np.asarray(e.observations, dtype=np.float32)
        a = np.asarray(e.actions, dtype=np.float32)
        if o.ndim != 2 or a.ndim != 2 or o.shape[0] != a.shape[0] or o.shape[0] == 0:
            raise DemoError(
                f"{where}: episode {i} has observations {o.shape} and actions {a.shape}; "
                "need (T, obs_dim) and (T, act_dim) with T >= 1"
            )
        if obs_list and (o.shape[1] != obs_list[0].shape[1] or a.shape[1] != act_list[0].shape[1]):
            raise DemoError(
                f"{where}: episode {i} has obs/act dims {o.shape[1]}/{a.shape[1]}, "
                f"episode 0 has {obs_list[0].shape[1]}/{act_list[0].shape[1]}"
            )
        obs_list.append(o)
        act_list.append(a)
    instructions, task_names = _task_table(episodes, where)
    task_of = {s: i for i, s in enumerate(instructions)}
    lengths = np.array([len(o) for o in obs_list], dtype=np.int64)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    n = int(ends[-1])
    demo = DemoSet(
        np.concatenate(obs_list),
        np.concatenate(act_list),
        np.repeat(np.arange(len(episodes), dtype=np.int64), lengths),
        np.repeat(np.array([task_of[e.instruction] for e in episodes], dtype=np.int64), lengths),
        instructions,
        task_names,
        fps=fps,
    )  # validates (NaN, shapes) before anything touches the disk
    obs_dim, act_dim = demo.obs_dim, demo.act_dim
    frame_index = np.concatenate([np.arange(L, dtype=np.int64) for L in lengths])
    columns = {
        STATE_KEY: demo.observations,
        ACTION_KEY: demo.actions,
        "timestamp": (frame_index / fps).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": demo.episode_index,
        "index": np.arange(n, dtype=np.int64),
        "task_index": demo.task_index,
    }
    features = {
        STATE_KEY: {"dtype": "float32", "shape": [obs_dim], "names": None},
        ACTION_KEY: {"dtype": "float32", "shape": [act_dim], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": "int64", "shape": [1], "names": None} for k in _INDEX_FEATURES},
    }
    data_schema = pa.schema(
        [
            pa.field(STATE_KEY, pa.list_(pa.float32(), obs_dim)),
            pa.field(ACTION_KEY, pa.list_(pa.float32(), act_dim)),
            pa.field("timestamp", pa.float32()),
            *[pa.field(k, pa.int64()) for k in _INDEX_FEATURES],
        ]
    )

    def frames_table(a: int, b: int) -> pa.Table:
        arrays = []
        for f in data_schema:
            col = columns[f.name][a:b]
            arrays.append(_fixed_list(col) if col.ndim == 2 else pa.array(col, type=f.type))
        return pa.Table.from_arrays(arrays, schema=data_schema)

    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": n,
        "total_tasks": len(instructions),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH_TEMPLATE,
        "video_path": None,
        "features": features,
        EXTRA_KEY: {"task_names": task_names, **extra},
    }
    try:
        info_text = json.dumps(info, indent=4, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DemoError(f"{where}: extra_info is not JSON-serialisable ({exc})") from None
    stats = {k: _stats(v) for k, v in columns.items()}

    ep_cols: dict[str, list] = {
        "episode_index": list(range(len(episodes))),
        "tasks": [[e.instruction] for e in episodes],
        "length": lengths.tolist(),
        "data/chunk_index": [0] * len(episodes),
        "data/file_index": [0] * len(episodes),
        "dataset_from_index": starts.tolist(),
        "dataset_to_index": ends.tolist(),
    }
    per_ep_stats = [{k: _stats(v[a:b]) for k, v in columns.items()} for a, b in zip(starts, ends)]
    for k in columns:
        for stat in per_ep_stats[0][k]:
            ep_cols[f"stats/{k}/{stat}"] = [s[k][stat] for s in per_ep_stats]
    ep_cols["meta/episodes/chunk_index"] = [0] * len(episodes)
    ep_cols["meta/episodes/file_index"] = [0] * len(episodes)
    ep_types = {
        "tasks": pa.list_(pa.string()),
        **{c: pa.list_(pa.int64()) for c in ep_cols if c.endswith("/count")},
    }
    ep_table = pa.table(
        {
            c: pa.array(
                v,
                type=ep_types.get(
                    c, pa.list_(pa.float64()) if c.startswith("stats/") else pa.int64()
                ),
            )
            for c, v in ep_cols.items()
        }
    )

    # The existence/overwrite checks above already ran; atomic_dir swaps the old set out whole.
    with atomic_dir(path, overwrite=True, what="dataset") as tmp:
        (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
        (tmp / "data/chunk-000").mkdir(parents=True)
        (tmp / INFO_PATH).write_text(info_text + "\n", encoding="utf-8")
        (tmp / STATS_PATH).write_text(json.dumps(stats, indent=4) + "\n", encoding="utf-8")
        pq.write_table(_pandas_tasks_table(instructions), tmp / TASKS_PATH)
        pq.write_table(ep_table, tmp / EPISODES_PATH)
        # One row group per episode, as LeRobot writes it (readers can fetch one episode).
        with pq.ParquetWriter(tmp / DATA_PATH, data_schema, compression="snappy") as w:
            for a, b in zip(starts.tolist(), ends.tolist()):
                w.write_table(frames_table(a, b), row_group_size=max(1, b - a))
    return path


# ---------------------------------------------------------------------------------------------
# reading


def _read_json(file: Path) -> Any:
    if not file.is_file():
        raise DemoError(f"{file}: missing")
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DemoError(f"{file}: not valid JSON ({exc})") from None


def _read_parquet(file: Path) -> pa.Table:
    if not file.is_file():
        raise DemoError(f"{file}: missing")
    try:
        return pq.read_table(file)
    except (OSError, pa.ArrowException) as exc:
        raise DemoError(f"{file}: not a readable parquet file ({exc})") from None


def _parquet_files(root: Path, sub: str) -> list[Path]:
    """``<sub>/chunk-XXX/file-YYY.parquet`` in (chunk, file) order."""
    pat = re.compile(r"chunk-(\d+)/file-(\d+)\.parquet$")
    found = []
    for p in (root / sub).glob("chunk-*/file-*.parquet"):
        m = pat.search(p.as_posix())
        if m:
            found.append((int(m.group(1)), int(m.group(2)), p))
    return [p for *_, p in sorted(found)]


def _concat(files: list[Path], what: Path) -> pa.Table:
    if not files:
        raise DemoError(f"{what}: missing (no chunk-*/file-*.parquet files)")
    tables = [_read_parquet(f) for f in files]
    try:
        return pa.concat_tables(tables, promote_options="default")
    except pa.ArrowException as exc:
        raise DemoError(f"{what}: parquet files have incompatible schemas ({exc})") from None


def _vector_column(table: pa.Table, name: str, dim: int, file: Path) -> np.ndarray:
    """A fixed_size_list / list / large_list float column as an ``(N, dim)`` float32 array."""
    if name not in table.column_names:
        raise DemoError(f"{file}: no column {name!r}")
    col = table.column(name).combine_chunks()
    t = col.type
    if not (pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t)):
        raise DemoError(f"{file}: column {name!r} has type {t}, expected a list of floats")
    if not pa.types.is_floating(t.value_type):
        raise DemoError(f"{file}: column {name!r} holds {t.value_type}, expected floats")
    if col.null_count:
        raise DemoError(f"{file}: column {name!r} has {col.null_count} null rows")
    if pa.types.is_fixed_size_list(t):
        if t.list_size != dim:
            raise DemoError(
                f"{file}: column {name!r} has width {t.list_size} but info.json says shape [{dim}]"
            )
    else:
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths.min() != dim or lengths.max() != dim):
            bad = int(np.flatnonzero(lengths != dim)[0])
            raise DemoError(
                f"{file}: column {name!r} row {bad} has {int(lengths[bad])} values but "
                f"info.json says shape [{dim}]"
            )
    values = pc.list_flatten(col)
    if values.null_count:
        raise DemoError(f"{file}: column {name!r} has null values")
    flat = values.to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    return flat.reshape(len(col), dim)


def _int_column(table: pa.Table, name: str, file: Path) -> np.ndarray:
    if name not in table.column_names:
        raise DemoError(f"{file}: no column {name!r}")
    col = table.column(name)
    if not pa.types.is_integer(col.type) or col.null_count:
        raise DemoError(f"{file}: column {name!r} must be non-null integers, got {col.type}")
    return col.to_numpy().astype(np.int64, copy=False)


def _feature_dim(info: dict, key: str, file: Path) -> int:
    feat = info.get("features", {}).get(key)
    if not isinstance(feat, dict):
        raise DemoError(f"{file}: features has no {key!r}")
    shape = feat.get("shape")
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) and shape[0] > 0):
        raise DemoError(f"{file}: features[{key!r}].shape must be [d], got {shape!r}")
    if feat.get("dtype") not in ("float32", "float64"):
        raise DemoError(f"{file}: features[{key!r}].dtype is {feat.get('dtype')!r}, expected float32")
    return int(shape[0])


def read_task_table(file: str | Path) -> list[str]:
    """Read ``meta/tasks.parquet`` into task_index -> task string.

    The LeRobot layout indexes the table by the task string (pandas ``index_columns:
    ["task"]``) and row i holds task_index i; the string is what LeRobot's
    ``tasks.iloc[i].name`` returns. A file written as two plain columns (``task``,
    ``task_index``; LeRobot would silently return the integer row label as the "string") is
    accepted here and mapped through its ``task_index`` column.

    Raises:
        DemoError: Missing columns, duplicate or out-of-range indices, or (for the indexed
            form) rows out of task_index order, which LeRobot would misread.
    """
    file = Path(file)
    table = _read_parquet(file)
    meta = table.schema.metadata or {}
    index_cols: list = []
    if b"pandas" in meta:
        try:
            index_cols = json.loads(meta[b"pandas"]).get("index_columns", [])
        except (json.JSONDecodeError, AttributeError):
            raise DemoError(f"{file}: unreadable pandas metadata") from None
    # A RangeIndex appears as a dict, not a column name: then the file has two plain columns.
    named = [c for c in index_cols if isinstance(c, str)]
    if "task_index" not in table.column_names:
        raise DemoError(f"{file}: no task_index column")
    idx = _int_column(table, "task_index", file)
    string_cols = [
        c
        for c in table.column_names
        if c != "task_index"
        and (pa.types.is_string(table.column(c).type) or pa.types.is_large_string(table.column(c).type))
    ]
    indexed = [c for c in named if c in string_cols]
    if indexed:
        col = indexed[0]
    elif "task" in string_cols:
        col = "task"
    else:
        raise DemoError(f"{file}: no task string column (columns: {table.column_names})")
    tasks = table.column(col).to_pylist()
    if any(t is None for t in tasks):
        raise DemoError(f"{file}: null task string")
    k = len(tasks)
    if k == 0:
        raise DemoError(f"{file}: no tasks")
    if sorted(idx.tolist()) != list(range(k)):
        raise DemoError(f"{file}: task_index values must be 0..{k - 1} once each, got {idx.tolist()}")
    if indexed and idx.tolist() != list(range(k)):
        raise DemoError(
            f"{file}: row i must hold task_index i (LeRobot looks tasks up by row position), "
            f"got {idx.tolist()}"
        )
    out = [""] * k
    for i, t in zip(idx.tolist(), tasks):
        out[i] = t
    return out


def load_demos(path: str | Path) -> DemoSet:
    """Load and validate a LeRobotDataset v3 state/action demo set.

    Checks: all metadata files present; ``codebase_version`` v3.x; ``observation.state`` and
    ``action`` widths agree with info.json; the episodes table tiles the frames exactly
    (``dataset_from_index``/``dataset_to_index``/``length``, ``frame_index`` restarting at 0,
    timestamps on the 1/fps grid, global ``index``); totals agree; no NaN/inf; non-empty.
    Plain ``list<float>`` columns are accepted as well as ``fixed_size_list``.

    Raises:
        DemoError: One line naming the file and the problem.
    """
    root = Path(path)
    if not root.is_dir():
        raise DemoError(f"{root}: no such demo dataset directory")
    info_file = root / INFO_PATH
    info = _read_json(info_file)
    if not isinstance(info, dict):
        raise DemoError(f"{info_file}: must hold a JSON object")
    version = info.get("codebase_version")
    if not (isinstance(version, str) and version.startswith("v3.")):
        raise DemoError(f"{info_file}: codebase_version is {version!r}, only v3.x is supported")
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or fps <= 0 or int(fps) != fps:
        raise DemoError(f"{info_file}: fps must be a positive integer, got {fps!r}")
    fps = int(fps)
    obs_dim = _feature_dim(info, STATE_KEY, info_file)
    act_dim = _feature_dim(info, ACTION_KEY, info_file)
    for required in (STATS_PATH,):
        if not (root / required).is_file():
            raise DemoError(f"{root / required}: missing")

    instructions = read_task_table(root / TASKS_PATH)
    extra = info.get(EXTRA_KEY)
    task_names = None
    if isinstance(extra, dict) and "task_names" in extra:
        task_names = extra["task_names"]
        if not (isinstance(task_names, list) and len(task_names) == len(instructions)
                and all(isinstance(s, str) for s in task_names)):
            raise DemoError(
                f"{info_file}: {EXTRA_KEY}.task_names must list {len(instructions)} strings "
                f"(one per task in {TASKS_PATH})"
            )

    data_dir = root / "data"
    data_files = _parquet_files(root, "data")
    data = _concat(data_files, data_dir)
    dfile = data_files[0] if len(data_files) == 1 else data_dir
    if data.num_rows == 0:
        raise DemoError(f"{dfile}: empty demo set (0 frames)")
    obs = _vector_column(data, STATE_KEY, obs_dim, dfile)
    act = _vector_column(data, ACTION_KEY, act_dim, dfile)
    ep = _int_column(data, "episode_index", dfile)
    ti = _int_column(data, "task_index", dfile)
    fi = _int_column(data, "frame_index", dfile)
    gi = _int_column(data, "index", dfile)
    if "timestamp" not in data.column_names:
        raise DemoError(f"{dfile}: no column 'timestamp'")
    ts = data.column("timestamp").to_numpy().astype(np.float64)
    n = data.num_rows

    ep_files = _parquet_files(root, "meta/episodes")
    eps = _concat(ep_files, root / "meta/episodes")
    efile = ep_files[0] if len(ep_files) == 1 else root / "meta/episodes"
    if eps.num_rows == 0:
        raise DemoError(f"{efile}: empty demo set (0 episodes)")
    e_idx = _int_column(eps, "episode_index", efile)
    e_from = _int_column(eps, "dataset_from_index", efile)
    e_to = _int_column(eps, "dataset_to_index", efile)
    e_len = _int_column(eps, "length", efile) if "length" in eps.column_names else e_to - e_from
    order = np.argsort(e_idx, kind="stable")
    e_idx, e_from, e_to, e_len = e_idx[order], e_from[order], e_to[order], e_len[order]
    num_eps = len(e_idx)
    if e_idx.tolist() != list(range(num_eps)):
        raise DemoError(f"{efile}: episode_index must be 0..{num_eps - 1} once each")
    if e_from[0] != 0 or e_to[-1] != n or np.any(e_from[1:] != e_to[:-1]) or np.any(e_to <= e_from):
        raise DemoError(
            f"{efile}: episodes do not tile the {n} frames (dataset_from_index/dataset_to_index "
            "must run 0..N with no gaps, overlaps or empty episodes)"
        )
    if np.any(e_len != e_to - e_from):
        bad = int(np.flatnonzero(e_len != e_to - e_from)[0])
        raise DemoError(
            f"{efile}: episode {bad} length {int(e_len[bad])} != dataset_to_index - dataset_from_index "
            f"({int(e_to[bad] - e_from[bad])})"
        )

    if np.any(gi != np.arange(n)):
        # Files may be stored in any order; LeRobot addresses frames by the global index.
        perm = np.argsort(gi, kind="stable")
        if np.any(gi[perm] != np.arange(n)):
            raise DemoError(f"{dfile}: column 'index' must hold 0..{n - 1} once each")
        obs, act, ep, ti, fi, ts = obs[perm], act[perm], ep[perm], ti[perm], fi[perm], ts[perm]
    expected_ep = np.repeat(np.arange(num_eps, dtype=np.int64), e_to - e_from)
    if np.any(ep != expected_ep):
        bad = int(np.flatnonzero(ep != expected_ep)[0])
        raise DemoError(
            f"{dfile}: frame {bad} has episode_index {int(ep[bad])} but {efile.name} puts it in "
            f"episode {int(expected_ep[bad])}"
        )
    expected_fi = np.arange(n, dtype=np.int64) - np.repeat(e_from, e_to - e_from)
    if np.any(fi != expected_fi):
        bad = int(np.flatnonzero(fi != expected_fi)[0])
        raise DemoError(f"{dfile}: frame {bad} has frame_index {int(fi[bad])}, expected {int(expected_fi[bad])}")
    if np.any(np.abs(ts - expected_fi / fps) > TIMESTAMP_TOLERANCE_S):
        bad = int(np.flatnonzero(np.abs(ts - expected_fi / fps) > TIMESTAMP_TOLERANCE_S)[0])
        raise DemoError(
            f"{dfile}: frame {bad} timestamp {ts[bad]:.6f} is off the 1/{fps} s grid "
            f"(expected {expected_fi[bad] / fps:.6f})"
        )
    for key, actual in (("total_frames", n), ("total_episodes", num_eps), ("total_tasks", len(instructions))):
        if key in info and info[key] != actual:
            raise DemoError(f"{info_file}: {key} is {info[key]!r} but the files hold {actual}")
    if ti.min() < 0 or ti.max() >= len(instructions):
        raise DemoError(
            f"{dfile}: task_index {int(ti.max() if ti.max() >= len(instructions) else ti.min())} "
            f"has no entry in {TASKS_PATH} ({len(instructions)} tasks)"
        )
    where = str(dfile)
    for name, arr in (("observation.state", obs), ("action", act)):
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DemoError(f"{where}: {name} has NaN/inf in {int(bad.sum())} frames (first: frame {row}, episode {int(ep[row])})")
    return DemoSet(obs, act, ep, ti, instructions, task_names, fps=fps, path=root)


def concat_demos(sets: Sequence[DemoSet]) -> DemoSet:
    """Concatenate demo sets (multi-task pretraining, co-training).

    Episodes keep their order (set by set) and are renumbered; tasks are merged by instruction
    string, in order of first appearance.

    Raises:
        DemoError: No sets, or sets whose obs/act dims or fps disagree, or an instruction that
            two sets map to different task names.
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
        for ins, name in zip(s.instructions, s.task_names):
            prev = instr_to_name.setdefault(ins, name)
            if prev != name:
                raise DemoError(
                    f"{s._where()}: instruction {ins!r} is task {name!r} here but {prev!r} in an earlier set"
                )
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
    )


def demo_stats(demo: DemoSet) -> dict[str, dict[str, list]]:
    """Per-feature stats (as in meta/stats.json) of observations and actions, e.g. for normalisers."""
    return {STATE_KEY: _stats(demo.observations), ACTION_KEY: _stats(demo.actions)}

