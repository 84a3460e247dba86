"""The built-in state MLP with the action heads our users' policies have: MSE and flow matching.

``mlp-mse`` regresses the action (chunk) with 0.5‖a − μ‖², the L2 analogue of ACT's L1 loss.
``mlp-flow`` is a flow-matching action head as in pi0 / pi0.5's action expert and SmolVLA: on the
linear path x_t = (1 − t)·ε + t·a from noise ε ~ N(0, I) to the action (chunk), the head predicts
the velocity a − ε from (trunk features, x_t, t) with an MSE, and acts by integrating the
predicted velocity from t = 0 to 1 in ``flow_steps`` Euler steps. Both share ``mlp-gaussian``'s
trunk over [normalized state, instruction embedding], and its initial trunk and mean weights
under one seed (the modules are built in the same order).

Training draws t and ε from torch's global generator, which the trainer seeds and checkpoints,
so a run is deterministic and resumes bit-exactly. Acting draws ε from a generator seeded by a
hash of the observation and instruction, so an evaluation is deterministic whatever the env
pool's batching.

The expected Fisher (estimator ``expected``) is defined for ``mlp-mse``: actions sampled from the
unit-variance Gaussian whose NLL the MSE is (its Fisher is the Gauss-Newton matrix JᵀJ). It is
not defined for ``mlp-flow``, whose action distribution has no tractable likelihood; only the
empirical Fisher of its own loss (Algorithm 1) is.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import SambarError
from .base import ACTION, OBS_STATE, PAD_SUFFIX, Actor, ChunkingActor
from .builtin import StateMLPFamily, _dims

TIME_DIM = 16


def _trunk(obs_dim: int, text_dim: int, hidden: tuple[int, ...]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    width = obs_dim + text_dim
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    return nn.Sequential(*layers), width


class _StateMLP(nn.Module):
    """The trunk over [normalized state, instruction] and the normalization buffers."""

    def __init__(self, obs_dim: int, text_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.trunk, self.width = _trunk(obs_dim, text_dim, hidden)

    def _normalization(self, obs_dim: int) -> None:
        # Buffers: stored in the bundle's weights without importance, frozen while finetuning.
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def features(self, obs: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.cat([(obs - self.obs_mean) / self.obs_std, text], dim=-1))


class MLPRegressor(_StateMLP):
    """Trunk + a linear head to ``chunk × act_dim`` actions."""

    def __init__(self, obs_dim: int, act_dim: int, text_dim: int, hidden: tuple[int, ...], chunk: int):
        super().__init__(obs_dim, text_dim, hidden)
        self.chunk, self.act_dim = chunk, act_dim
        self.mean = nn.Linear(self.width, chunk * act_dim)
        self._normalization(obs_dim)

    def forward(self, obs: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.mean(self.features(obs, text)).view(-1, self.chunk, self.act_dim)


def time_features(t: torch.Tensor) -> torch.Tensor:
    """Sinusoidal features of the flow time t ∈ [0, 1], ``(B,)`` → ``(B, TIME_DIM)``."""
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), TIME_DIM // 2, dtype=t.dtype, device=t.device))
    angles = t[:, None] * freqs[None, :] * math.pi
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class MLPFlow(_StateMLP):
    """Trunk + a velocity MLP over [trunk features, x_t, time features]."""

    def __init__(self, obs_dim: int, act_dim: int, text_dim: int, hidden: tuple[int, ...], chunk: int):
        super().__init__(obs_dim, text_dim, hidden)
        self.chunk, self.act_dim = chunk, act_dim
        flat = chunk * act_dim
        self.velocity = nn.Sequential(
            nn.Linear(self.width + flat + TIME_DIM, self.width), nn.ReLU(),
            nn.Linear(self.width, self.width), nn.ReLU(),
            nn.Linear(self.width, flat),
        )
        self._normalization(obs_dim)

    def forward(self, h: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Velocity ``(B, chunk, act_dim)`` at ``x_t`` ``(B, chunk, act_dim)``, time ``t`` ``(B,)``."""
        v = self.velocity(torch.cat([h, x_t.flatten(1), time_features(t)], dim=-1))
        return v.view(-1, self.chunk, self.act_dim)

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, text: torch.Tensor, noise: torch.Tensor, steps: int) -> torch.Tensor:
        """Integrate the velocity from ``noise`` (t = 0) to an action chunk (t = 1), Euler steps."""
        h = self.features(obs, text)
        x, dt = noise, 1.0 / steps
        for i in range(steps):
            t = torch.full((len(x),), i * dt, dtype=x.dtype)
            x = x + dt * self(h, x, t)
        return x


def _chunked(batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The action target ``(B, T, A)`` and its validity mask ``(B, T)`` (None: all valid)."""
    action = batch[ACTION]
    if action.dim() == 2:
        return action[:, None, :], None
    pad = batch.get(ACTION + PAD_SUFFIX)
    return action, None if pad is None else (~pad).to(action.dtype)


def _masked_mean_over_chunk(sq: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``(B, T, A)`` squared errors → ``(B,)``: summed over action dims, averaged over valid steps."""
    per_step = sq.sum(-1)
    if mask is None:
        return per_step.mean(-1)
    return (per_step * mask).sum(-1) / mask.sum(-1).clamp_min(1.0)


class _HeadFamily(StateMLPFamily):
    module: type[_StateMLP]

    def extra_config(self) -> dict[str, Any]:
        return {"chunk": 1, "n_action_steps": 1}

    def build(self, config: dict[str, Any]) -> nn.Module:
        try:
            obs_dim, act_dim = _dims(config)
            chunk, n_steps = int(config.get("chunk", 1)), int(config.get("n_action_steps", 1))
            if chunk < 1 or not 1 <= n_steps <= chunk:
                raise ValueError(f"need chunk >= 1 and 1 <= n_action_steps <= chunk, got chunk {chunk}, n_action_steps {n_steps}")
            model = self.module(obs_dim, act_dim, int(config.get("text_dim", 64)), tuple(int(h) for h in config.get("hidden", (256, 256))), chunk)
            model.text_dim = int(config.get("text_dim", 64))
            model.text_scale = float(config.get("text_scale", 4.0))
            model.n_action_steps = n_steps
            self._configure(model, config)
            return model
        except (KeyError, TypeError, ValueError, SambarError) as exc:
            raise SambarError(f"policy config for {self.name} is invalid ({exc}); it needs input_features[{OBS_STATE!r}], output_features['action'], text_dim, hidden, chunk, n_action_steps") from None

    def _configure(self, model: nn.Module, config: dict[str, Any]) -> None:
        """Read the subclass's own config keys onto the model."""


class _ChunkActor(ChunkingActor):
    def __init__(self, family: _HeadFamily, model: nn.Module, num_envs: int):
        super().__init__(num_envs, model.n_action_steps)
        self.family, self.model = family, model

    def predict_chunk(self, observation: Mapping[str, np.ndarray], instructions: Sequence[str]) -> np.ndarray:
        obs = torch.from_numpy(np.array(observation[OBS_STATE], dtype=np.float32))  # a copy: rollout buffers may be read-only
        text = self.family._text(self.model, list(instructions))
        return self.family.act(self.model, obs, text, list(instructions)).clamp(-1.0, 1.0).numpy()


class MLPMSEFamily(_HeadFamily):
    """``mlp-mse``: deterministic MSE regression of the action (chunk)."""

    name = "mlp-mse"
    loss_name = "mse"
    module = MLPRegressor

    def per_sample_loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        target, mask = _chunked(batch)
        pred = model(batch[OBS_STATE], batch["text"])
        return _masked_mean_over_chunk(0.5 * (target - pred).square(), mask)

    def sampled_loss(self, model: nn.Module, batch: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
        """The MSE of actions sampled from N(μ(s), I) (detached), for the expected Fisher."""
        with torch.no_grad():
            pred = model(batch[OBS_STATE], batch["text"])
            action = pred + torch.randn(pred.shape, generator=generator, dtype=pred.dtype)
        sampled = action if batch[ACTION].dim() == 3 else action[:, 0, :]
        return self.loss(model, {**batch, ACTION: sampled})

    @torch.no_grad()
    def act(self, model: nn.Module, obs: torch.Tensor, text: torch.Tensor, instructions: list[str]) -> torch.Tensor:
        return model(obs, text)

    def actor(self, model: nn.Module, num_envs: int) -> Actor:
        return _ChunkActor(self, model, num_envs)


def observation_noise(obs: torch.Tensor, instructions: Sequence[str], shape: tuple[int, ...]) -> torch.Tensor:
    """One N(0, I) draw of ``shape`` per row, seeded by a hash of the row's state and instruction."""
    rows = []
    for row, text in zip(obs.numpy(), instructions):
        digest = hashlib.blake2b(row.tobytes() + text.encode(), digest_size=8).digest()
        g = torch.Generator().manual_seed(int.from_bytes(digest, "little") >> 1)
        rows.append(torch.randn(shape, generator=g))
    return torch.stack(rows) if rows else torch.zeros((0, *shape))


class MLPFlowFamily(_HeadFamily):
    """``mlp-flow``: a flow-matching action head (linear path, velocity MSE, Euler steps)."""

    name = "mlp-flow"
    loss_name = "flow-matching-mse"
    module = MLPFlow

    def extra_config(self) -> dict[str, Any]:
        return {**super().extra_config(), "flow_steps": 10}

    def _configure(self, model: nn.Module, config: dict[str, Any]) -> None:
        steps = int(config.get("flow_steps", 10))
        if steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {steps}")
        model.flow_steps = steps

    def per_sample_loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        target, mask = _chunked(batch)
        noise = torch.randn(target.shape, dtype=target.dtype, device=target.device)
        t = torch.rand(len(target), dtype=target.dtype, device=target.device)
        x_t = (1.0 - t)[:, None, None] * noise + t[:, None, None] * target
        h = model.features(batch[OBS_STATE], batch["text"])
        return _masked_mean_over_chunk(0.5 * (model(h, x_t, t) - (target - noise)).square(), mask)

    @torch.no_grad()
    def act(self, model: nn.Module, obs: torch.Tensor, text: torch.Tensor, instructions: list[str]) -> torch.Tensor:
        noise = observation_noise(obs, instructions, (model.chunk, model.act_dim))
        return model.sample(obs, text, noise, model.flow_steps)

    def actor(self, model: nn.Module, num_envs: int) -> Actor:
        return _ChunkActor(self, model, num_envs)
