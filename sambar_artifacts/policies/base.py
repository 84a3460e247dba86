"""The policy-family contract, shaped like LeRobot's ``PreTrainedPolicy``.

A family is the only place that knows a model's architecture, loss and action interface. It
declares typed input/output features (LeRobot's names: ``observation.state``,
``observation.environment_state``, ``observation.images.<camera>``, ``action``), which future
frames it trains on (:meth:`PolicyFamily.delta_indices`, LeRobot's ``action_delta_indices``),
turns a demo set into episode-aware training samples (:meth:`PolicyFamily.batches`), and acts
through an :class:`Actor` that the simulator pool resets per env slot, so chunking policies can
keep an action queue.

Images are uint8 ``(H, W, C)`` in storage and in observations from a suite; a family sees them
as float ``(C, H, W)`` in [0, 1] (:func:`image_to_tensor`), as LeRobot's policies do.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..errors import DemoError, SambarError

if TYPE_CHECKING:  # torch is imported where tensors are made, so importing the contract stays cheap
    import torch
    from torch import nn

    from ..data import DemoSet

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGES = "observation.images"
ACTION = "action"
PAD_SUFFIX = "_is_pad"


class FeatureType(str, Enum):
    """What a feature is (LeRobot's ``FeatureType`` names)."""

    STATE = "STATE"
    VISUAL = "VISUAL"
    ENV = "ENV"
    ACTION = "ACTION"


@dataclass(frozen=True)
class PolicyFeature:
    """A typed feature: images are ``(C, H, W)`` as the policy sees them, vectors ``(d,)``."""

    type: FeatureType
    shape: tuple[int, ...]

    def to_json(self) -> dict[str, Any]:
        """LeRobot's ``config.json`` form: ``{"type": "STATE", "shape": [39]}``."""
        return {"type": self.type.value, "shape": list(self.shape)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str = "feature") -> PolicyFeature:
        """Parse :meth:`to_json`'s form.

        Raises:
            SambarError: Unknown type or a shape that is not a list of positive ints.
        """
        try:
            ftype = FeatureType(str(data["type"]))
            shape = tuple(int(s) for s in data["shape"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SambarError(f"{where}: expected {{'type': STATE|VISUAL|ENV|ACTION, 'shape': [..]}}, got {data!r} ({exc})") from None
        if not shape or min(shape) < 1:
            raise SambarError(f"{where}: shape must be positive, got {list(shape)}")
        return cls(ftype, shape)


def feature_type_of(key: str) -> FeatureType:
    """The type LeRobot gives a feature key (``observation.images.*`` → VISUAL, ...)."""
    if key == ACTION:
        return FeatureType.ACTION
    if key.startswith(OBS_IMAGES + ".") or key == "observation.image":
        return FeatureType.VISUAL
    if key == OBS_ENV_STATE:
        return FeatureType.ENV
    return FeatureType.STATE


def features_to_json(features: Mapping[str, PolicyFeature]) -> dict[str, dict[str, Any]]:
    """``{key: feature.to_json()}`` for a policy config."""
    return {k: f.to_json() for k, f in features.items()}


def features_from_json(data: Any, where: str) -> dict[str, PolicyFeature]:
    """Inverse of :func:`features_to_json`.

    Raises:
        SambarError: Not a mapping, or a malformed feature.
    """
    if not isinstance(data, Mapping):
        raise SambarError(f"{where}: expected a mapping of feature keys, got {type(data).__name__}")
    return {str(k): PolicyFeature.from_json(v, f"{where}[{k!r}]") for k, v in data.items()}


def image_to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 ``(..., H, W, C)`` → float32 ``(..., C, H, W)`` in [0, 1]."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(images))
    return t.movedim(-1, -3).to(torch.float32).div_(255.0)


# --------------------------------------------------------------------------- training samples


class FrameBatches:
    """Training samples of a demo set, one per frame; a minibatch is ``batches[frame_indices]``.

    Subclasses implement :meth:`__len__` and :meth:`__getitem__`; the trainer draws the indices
    (seeded) and the family decides what a sample holds (windows, masks, embeddings).
    """

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError


class TensorFrames(FrameBatches):
    """Samples precomputed as tensors with the frame on dim 0 (small state datasets)."""

    def __init__(self, tensors: Mapping[str, torch.Tensor]):
        self.tensors = dict(tensors)
        sizes = {len(v) for v in self.tensors.values()}
        if len(sizes) != 1:
            raise SambarError(f"TensorFrames: tensors disagree on the frame count ({sorted(sizes)})")
        self._n = sizes.pop()

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[idx] for k, v in self.tensors.items()}


class WindowFrames(FrameBatches):
    """Samples gathered on demand: each key's window of frames around the sampled frame.

    ``deltas[key]`` lists frame offsets (LeRobot's ``delta_indices``); a key without deltas
    gives the current frame only, with no time dimension. Windows never cross an episode end:
    offsets past it are clamped to the episode's first/last frame and flagged in
    ``"<key>_is_pad"`` (True where padded). Images come as float ``(…, C, H, W)`` in [0, 1].
    ``task_index`` holds each sample's index into ``demos.instructions``.
    """

    def __init__(self, demos: DemoSet, keys: Sequence[str], deltas: Mapping[str, Sequence[int]] | None = None, *, device: str | torch.device = "cpu"):
        import torch

        self.demos = demos
        self.keys = list(keys)
        self.deltas = {k: list(v) for k, v in (deltas or {}).items()}
        self.device = torch.device(device)
        missing = [k for k in [*self.keys, *self.deltas] if k not in demos.features]
        if missing:
            raise DemoError(f"{demos._where()}: no feature(s) {', '.join(missing)} in this demo set (it has: {', '.join(demos.feature_keys)})")

    def __len__(self) -> int:
        return self.demos.num_frames

    def __getitem__(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        import torch

        frames = np.asarray(idx.cpu().numpy() if torch.is_tensor(idx) else idx, dtype=np.int64)
        out: dict[str, torch.Tensor] = {}
        for key in dict.fromkeys([*self.keys, *self.deltas]):
            if key in self.deltas:
                values, pad = self.demos.window(key, frames, self.deltas[key])
                out[key + PAD_SUFFIX] = torch.from_numpy(pad).to(self.device)
            else:
                values = self.demos.column(key)[frames]
            is_image = self.demos.features[key].get("dtype") in ("image", "video")
            t = image_to_tensor(values) if is_image else torch.tensor(values, dtype=torch.float32)
            out[key] = t.to(self.device)
        out["task_index"] = torch.from_numpy(self.demos.task_index[frames]).to(self.device)
        return out


# --------------------------------------------------------------------------- acting


class Actor:
    """Acts for ``num_envs`` env slots during one evaluation.

    The pool calls :meth:`reset` with a slot's index whenever that slot starts an episode, and
    :meth:`select_action` with a batch of slots (``env_indices``; ``None`` = slots ``0..N-1``).
    Observations are ``{feature key: array}`` with a leading env dimension, images uint8
    ``(N, H, W, C)``.
    """

    def __init__(self, num_envs: int):
        if num_envs < 1:
            raise SambarError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)

    def reset(self, env_index: int | None = None) -> None:
        """Forget per-slot state (an action queue) of ``env_index``, or of every slot for ``None``."""

    def select_action(
        self, observation: Mapping[str, np.ndarray], instructions: Sequence[str], env_indices: Sequence[int] | None = None
    ) -> np.ndarray:
        """Actions ``(N, act_dim)`` for N observations and their instructions."""
        raise NotImplementedError

    def _slots(self, observation: Mapping[str, np.ndarray], env_indices: Sequence[int] | None) -> list[int]:
        n = len(next(iter(observation.values())))
        slots = list(range(n)) if env_indices is None else [int(i) for i in env_indices]
        if len(slots) != n or any(not 0 <= i < self.num_envs for i in slots):
            raise SambarError(f"env_indices {slots} do not fit {n} observations of {self.num_envs} env slots")
        return slots


class ActionQueue:
    """Per-slot queues of future actions (LeRobot's ``n_action_steps`` queue), for chunking actors."""

    def __init__(self, num_envs: int, n_action_steps: int):
        if n_action_steps < 1:
            raise SambarError(f"n_action_steps must be >= 1, got {n_action_steps}")
        self.n_action_steps = int(n_action_steps)
        self._queues: list[deque[np.ndarray]] = [deque() for _ in range(num_envs)]

    def clear(self, env_index: int | None = None) -> None:
        """Empty one slot's queue, or all of them for ``None``."""
        for q in self._queues if env_index is None else [self._queues[env_index]]:
            q.clear()

    def __len__(self) -> int:
        return len(self._queues)

    def size(self, env_index: int) -> int:
        """Actions left in a slot's queue."""
        return len(self._queues[env_index])

    def empty(self, env_indices: Sequence[int]) -> list[int]:
        """Positions in ``env_indices`` whose slot has no queued action."""
        return [r for r, i in enumerate(env_indices) if not self._queues[i]]

    def push(self, env_index: int, chunk: np.ndarray) -> None:
        """Queue the first ``n_action_steps`` actions of a predicted ``(T, act_dim)`` chunk."""
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim != 2 or len(chunk) == 0:
            raise SambarError(f"an action chunk must be (T, act_dim) with T >= 1, got {chunk.shape}")
        self._queues[env_index].extend(chunk[: self.n_action_steps])

    def pop(self, env_indices: Sequence[int]) -> np.ndarray:
        """The next action of each slot, ``(len(env_indices), act_dim)``."""
        return np.stack([self._queues[i].popleft() for i in env_indices])


class ChunkingActor(Actor):
    """An actor that predicts ``(T, act_dim)`` chunks and plays ``n_action_steps`` of each.

    Subclasses implement :meth:`predict_chunk`; only slots whose queue ran dry are predicted.
    """

    def __init__(self, num_envs: int, n_action_steps: int):
        super().__init__(num_envs)
        self.queue = ActionQueue(num_envs, n_action_steps)

    def reset(self, env_index: int | None = None) -> None:
        self.queue.clear(env_index)

    def predict_chunk(self, observation: Mapping[str, np.ndarray], instructions: Sequence[str]) -> np.ndarray:
        """Chunks ``(M, T, act_dim)`` for M observations."""
        raise NotImplementedError

    def select_action(
        self, observation: Mapping[str, np.ndarray], instructions: Sequence[str], env_indices: Sequence[int] | None = None
    ) -> np.ndarray:
        slots = self._slots(observation, env_indices)
        rows = self.queue.empty(slots)
        if rows:
            sub = {k: np.asarray(v)[rows] for k, v in observation.items()}
            chunks = np.asarray(self.predict_chunk(sub, [instructions[r] for r in rows]))
            if chunks.ndim != 3 or len(chunks) != len(rows):
                raise SambarError(f"predict_chunk returned shape {chunks.shape}, expected ({len(rows)}, T, act_dim)")
            for r, chunk in zip(rows, chunks):
                self.queue.push(slots[r], chunk)
        return self.queue.pop(slots)


# --------------------------------------------------------------------------- the family


class PolicyFamily:
    """Interface of a policy family. Subclass it; methods without a default must be implemented.

    Attributes:
        name: The family name written into bundles (``policy.family``).
        loss_name: The BC loss, recorded in importance provenance (e.g. ``gaussian-nll``).
        samples_interact: The batch loss couples its samples (batch norm in training mode), so a
            per-sample Fisher must come from :meth:`per_sample_loss` rather than from
            layer-wise hooks or vmap over one batched forward.
    """

    name: ClassVar[str] = ""
    loss_name: ClassVar[str] = ""
    samples_interact: ClassVar[bool] = False

    def default_config(self, features: Mapping[str, PolicyFeature], **overrides: Any) -> dict[str, Any]:
        """A JSON-able config for a new policy on these features (inputs and ``action``)."""
        raise NotImplementedError

    def build(self, config: dict[str, Any]) -> nn.Module:
        """A module with the architecture ``config`` describes (weights are loaded separately)."""
        raise NotImplementedError

    def input_features(self, config: dict[str, Any]) -> dict[str, PolicyFeature]:
        """The observation features the policy reads."""
        raise NotImplementedError

    def output_features(self, config: dict[str, Any]) -> dict[str, PolicyFeature]:
        """What it outputs: ``{"action": PolicyFeature(ACTION, (act_dim,))}``."""
        raise NotImplementedError

    def delta_indices(self, config: dict[str, Any]) -> dict[str, list[int]]:
        """Frame offsets per key a training sample needs (``{"action": list(range(chunk))}``); {} = current frame."""
        return {}

    def fit_normalization(self, model: nn.Module, demos: DemoSet) -> None:
        """Set input/output normalization from pretraining data (a no-op by default)."""

    def batches(self, model: nn.Module, demos: DemoSet, *, device: str | torch.device = "cpu") -> FrameBatches:
        """Episode-aware training samples (default: :class:`WindowFrames` over the declared features)."""
        config = getattr(model, "sambar_config", None) or {}
        keys = [*self.input_features(config), ACTION] if config else list(demos.feature_keys)
        deltas = self.delta_indices(config) if config else {}
        return WindowFrames(demos, keys, deltas, device=device)

    def loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The mean BC loss of a batch (eq. 1)."""
        raise NotImplementedError

    def per_sample_loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """Per-sample losses ``(B,)`` (LeRobot's ``reduction="none"``), or None if the family cannot."""
        return None

    def trainable(self, model: nn.Module) -> dict[str, nn.Parameter]:
        """Parameters that train and get importance (default: those with ``requires_grad``)."""
        return {k: p for k, p in model.named_parameters() if p.requires_grad}

    def actor(self, model: nn.Module, num_envs: int) -> Actor:
        """A fresh actor for one evaluation over ``num_envs`` env slots."""
        raise NotImplementedError


# --------------------------------------------------------------------------- fit checks


def _demo_shape(info: Mapping[str, Any]) -> tuple[int, ...]:
    shape = tuple(int(s) for s in info.get("shape", ()))
    if info.get("dtype") in ("image", "video") and len(shape) == 3:
        shape = (shape[2], shape[0], shape[1])  # stored HWC, seen CHW
    return shape


def check_demos_fit(family: PolicyFamily, config: dict[str, Any], demos: DemoSet) -> None:
    """Refuse demos that lack a feature the policy reads or whose shapes differ.

    Raises:
        DemoError: Naming the demo set and the feature.
    """
    where = demos.path or "demos"
    if demos.num_frames == 0:
        raise DemoError(f"{where}: the demo set is empty")
    wanted = {**family.input_features(config), **family.output_features(config)}
    for key, feat in wanted.items():
        info = demos.features.get(key)
        if info is None:
            raise DemoError(f"{where}: the policy reads {key!r}, which the demo set does not have (it has: {', '.join(demos.feature_keys)})")
        got = _demo_shape(info)
        if got != feat.shape:
            if key == OBS_STATE and len(got) == len(feat.shape) == 1:
                raise DemoError(f"{where}: observation size {got[0]} does not match the policy's {feat.shape[0]}")
            if key == ACTION and len(got) == len(feat.shape) == 1:
                raise DemoError(f"{where}: action size {got[0]} does not match the policy's {feat.shape[0]}")
            raise DemoError(f"{where}: feature {key!r} has shape {list(got)}, the policy expects {list(feat.shape)}")


def check_suite_fit(family: PolicyFamily, config: dict[str, Any], provided: Mapping[str, PolicyFeature]) -> str | None:
    """Why the policy cannot act on a suite's observations (``provided`` includes ``action``), or None."""
    problems = []
    wanted = {**family.input_features(config), **family.output_features(config)}
    for key, feat in wanted.items():
        have = provided.get(key)
        if have is None:
            problems.append(f"no {key!r} observation" + (" (try render=True)" if feat.type is FeatureType.VISUAL else ""))
        elif have.shape != feat.shape:
            what = {OBS_STATE: "observation dim", ACTION: "action dim"}.get(key, f"{key!r} shape")
            g, w = (have.shape[0], feat.shape[0]) if len(have.shape) == len(feat.shape) == 1 else (list(have.shape), list(feat.shape))
            problems.append(f"{what} {w} != {g}")
    return "; ".join(problems) or None


__all__ = [
    "ACTION", "OBS_ENV_STATE", "OBS_IMAGES", "OBS_STATE", "PAD_SUFFIX",
    "ActionQueue", "Actor", "ChunkingActor", "FeatureType", "FrameBatches", "PolicyFamily", "PolicyFeature",
    "TensorFrames", "WindowFrames", "check_demos_fit", "check_suite_fit", "feature_type_of",
    "features_from_json", "features_to_json", "image_to_tensor",
]
