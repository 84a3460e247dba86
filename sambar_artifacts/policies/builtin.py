"""The built-in policy of the embedded default: a task-conditioned Gaussian MLP on state.

The task enters as a fixed-size embedding of its language instruction (signed feature hashing
of words and word pairs), so learning a new task never changes the architecture: a new
instruction is just a new input. No tokenizer or model is downloaded.
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from ..errors import SambarError
from .base import (
    ACTION,
    OBS_STATE,
    Actor,
    FeatureType,
    PAD_SUFFIX,
    FrameBatches,
    PolicyFamily,
    PolicyFeature,
    TensorFrames,
    features_from_json,
    features_to_json,
)

if TYPE_CHECKING:
    from ..data import DemoSet

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@functools.lru_cache(maxsize=4096)
def _embed(text: str, dim: int) -> tuple[float, ...]:
    words = re.findall(r"[a-z0-9]+", text.lower())
    feats = words + [f"{a} {b}" for a, b in zip(words, words[1:])]
    vec = [0.0] * dim
    for f in feats:
        h = int.from_bytes(hashlib.blake2b(f.encode(), digest_size=8).digest(), "little")
        vec[h % dim] += 1.0 if (h >> 32) & 1 else -1.0
    norm = math.sqrt(sum(v * v for v in vec)) or 1.0
    return tuple(v / norm for v in vec)


def embed_instruction(text: str, dim: int = 64) -> np.ndarray:
    """A deterministic unit-norm embedding of an instruction (signed hashing of words and bigrams)."""
    return np.asarray(_embed(text, dim), dtype=np.float32)


class MLPGaussian(nn.Module):
    """MLP over [normalized state, instruction embedding] with a diagonal Gaussian action head."""

    def __init__(self, obs_dim: int, act_dim: int, text_dim: int = 64, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim + text_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(width, act_dim)
        self.log_std = nn.Linear(width, act_dim)
        # Normalization statistics are buffers: stored in the bundle's weights without importance,
        # i.e. frozen during finetuning (see SPEC.md).
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor, text: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([(obs - self.obs_mean) / self.obs_std, text], dim=-1)
        h = self.trunk(x)
        return self.mean(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)


def _dims(config: Mapping[str, Any]) -> tuple[int, int]:
    """(state size, action size) of a config; bundles written before the typed features carry obs_dim/act_dim."""
    if "obs_dim" in config or "act_dim" in config:
        return int(config["obs_dim"]), int(config["act_dim"])
    inputs = features_from_json(config["input_features"], "policy config input_features")
    outputs = features_from_json(config["output_features"], "policy config output_features")
    return inputs[OBS_STATE].shape[0], outputs[ACTION].shape[0]


class MLPGaussianActor(Actor):
    """The mean action of each observation (no per-slot state, so reset is a no-op)."""

    def __init__(self, family: StateMLPFamily, model: nn.Module, num_envs: int):
        super().__init__(num_envs)
        self.family, self.model = family, model

    @torch.no_grad()
    def select_action(self, observation: Mapping[str, np.ndarray], instructions: Sequence[str], env_indices: Sequence[int] | None = None) -> np.ndarray:
        obs = torch.from_numpy(np.array(observation[OBS_STATE], dtype=np.float32))  # a copy: rollout buffers may be read-only
        mean, _ = self.model(obs, self.family._text(self.model, list(instructions)))
        return mean.clamp(-1.0, 1.0).numpy()


class StateMLPFamily(PolicyFamily):
    """What the built-in state MLPs share: features, the instruction input, samples, normalization.

    A subclass gives the module (``build``), its loss and its actor; ``observation.state`` plus the
    instruction embedding go in, ``action`` comes out. With ``chunk`` > 1 in the config a sample's
    action is the next ``chunk`` frames ``(chunk, act_dim)`` with ``action_is_pad`` where the
    episode ended (LeRobot's ``action_delta_indices``).
    """

    def default_config(self, features: Mapping[str, PolicyFeature], **overrides: Any) -> dict[str, Any]:
        state, action = features.get(OBS_STATE), features.get(ACTION)
        if state is None or action is None or len(state.shape) != 1 or len(action.shape) != 1:
            raise SambarError(f"{self.name} needs a vector {OBS_STATE!r} and {ACTION!r}, got features {sorted(features)}")
        cfg = {
            "input_features": features_to_json({OBS_STATE: PolicyFeature(FeatureType.STATE, state.shape)}),
            "output_features": features_to_json({ACTION: PolicyFeature(FeatureType.ACTION, action.shape)}),
            "text_dim": 64,
            "text_scale": 4.0,
            "hidden": [256, 256],
            **self.extra_config(),
        }
        cfg.update(overrides)
        return cfg

    def extra_config(self) -> dict[str, Any]:
        """Config keys of the subclass's own, with their defaults."""
        return {}

    def input_features(self, config: dict[str, Any]) -> dict[str, PolicyFeature]:
        return {OBS_STATE: PolicyFeature(FeatureType.STATE, (_dims(config)[0],))}

    def output_features(self, config: dict[str, Any]) -> dict[str, PolicyFeature]:
        return {ACTION: PolicyFeature(FeatureType.ACTION, (_dims(config)[1],))}

    def delta_indices(self, config: dict[str, Any]) -> dict[str, list[int]]:
        chunk = int(config.get("chunk", 1))
        return {ACTION: list(range(chunk))} if chunk > 1 else {}

    def _text(self, model: nn.Module, instructions: list[str]) -> torch.Tensor:
        dim = model.text_dim
        cache: dict[str, np.ndarray] = {}
        rows = [cache.setdefault(s, embed_instruction(s, dim)) for s in instructions]
        # Unit-norm embeddings are small next to standardized state; scale to a comparable range.
        return torch.from_numpy(np.stack(rows)) * model.text_scale if rows else torch.zeros(0, dim)

    def batches(self, model: nn.Module, demos: DemoSet, *, device: str | torch.device = "cpu") -> FrameBatches:
        # Small enough to hold every frame's tensors (an action chunk is a window of frames).
        tensors = {
            OBS_STATE: torch.tensor(demos.observations, dtype=torch.float32, device=device),  # copies: demo arrays may be read-only
            "text": self._text(model, demos.frame_instructions()).to(device),
        }
        deltas = self.delta_indices(getattr(model, "sambar_config", None) or {})
        if ACTION in deltas:
            values, pad = demos.window(ACTION, np.arange(demos.num_frames), deltas[ACTION])
            tensors[ACTION] = torch.tensor(values, dtype=torch.float32, device=device)
            tensors[ACTION + PAD_SUFFIX] = torch.from_numpy(pad).to(device)
        else:
            tensors[ACTION] = torch.tensor(demos.actions, dtype=torch.float32, device=device)
        return TensorFrames(tensors)

    def fit_normalization(self, model: nn.Module, demos: DemoSet) -> None:
        obs = torch.tensor(demos.observations, dtype=torch.float32)
        with torch.no_grad():
            model.obs_mean.copy_(obs.mean(0))
            model.obs_std.copy_(obs.std(0).clamp_min(1e-3))

    def loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.per_sample_loss(model, batch).mean()


class MLPGaussianFamily(StateMLPFamily):
    """``mlp-gaussian``: the embedded default's policy (``observation.state`` in, ``action`` out)."""

    name = "mlp-gaussian"
    loss_name = "gaussian-nll"

    def build(self, config: dict[str, Any]) -> nn.Module:
        try:
            obs_dim, act_dim = _dims(config)
            model = MLPGaussian(obs_dim, act_dim, int(config.get("text_dim", 64)), tuple(int(h) for h in config.get("hidden", (256, 256))))
            model.text_dim = int(config.get("text_dim", 64))
            model.text_scale = float(config.get("text_scale", 4.0))
            return model
        except (KeyError, TypeError, ValueError, SambarError) as exc:
            raise SambarError(f"policy config for mlp-gaussian is invalid ({exc!r}); it needs input_features[{OBS_STATE!r}], output_features['action'], text_dim, hidden") from None

    def delta_indices(self, config: dict[str, Any]) -> dict[str, list[int]]:
        return {}  # one action per frame: the Gaussian head has no chunk

    def per_sample_loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        mean, log_std = model(batch[OBS_STATE], batch["text"])
        z = (batch[ACTION] - mean) * torch.exp(-log_std)
        nll = 0.5 * z.square() + log_std + 0.5 * math.log(2 * math.pi)
        return nll.sum(-1)

    def sampled_loss(self, model: nn.Module, batch: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
        """The NLL of actions sampled from the policy's own Gaussian (detached), for the expected Fisher.

        Optional for families (``sambar_artifacts.estimators``, estimator ``expected``): its
        squared gradient estimates the Fisher of the policy's action distribution, label-free.
        """
        with torch.no_grad():
            mean, log_std = model(batch[OBS_STATE], batch["text"])
            noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
            action = mean + torch.exp(log_std) * noise
        return self.loss(model, {**batch, ACTION: action})

    def actor(self, model: nn.Module, num_envs: int) -> Actor:
        return MLPGaussianActor(self, model, num_envs)
