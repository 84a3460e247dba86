"""SAMBAR as a LeRobot optimizer: ``--optimizer.type=sambar``.

LeRobot imports this package at start-up (its name starts with ``lerobot_policy_``), which
registers :class:`SambarOptimizerConfig`. Its ``build(params)`` returns :class:`SambarAdamW`:
AdamW whose ``step()`` runs SAMBAR's two hooks around the AdamW update —
``augment_gradients`` (g + u + ρ(θ − z)) before it and the dual ascent after it — with θ*ᵢ₋₁
and Ω̄ᵢ₋₁ from the parent bundle and Ωᵢ from the file ``sambar fisher`` wrote.

LeRobot passes parameters without names (a list, or ``policy.get_optim_params()`` groups);
names come from the same policy type built from the bundle's config on the ``meta`` device
(no memory, no weights), whose parameters come in the same order. The dual variable u is kept
in the optimizer's per-parameter state, so LeRobot's checkpoints save and resume it.

Differences from ``sambar finetune`` to know: LeRobot clips the raw gradient before
``optimizer.step()``, so the clip does not see SAMBAR's added terms; and ``lerobot-train``
recomputes the normalizer statistics from the new dataset unless told otherwise
(``sambar import-lerobot-checkpoint`` notes it when the statistics changed).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.optim.optimizers import OptimizerConfig
from sambar_artifacts.errors import SambarError

from .optimizer import SambarAdamW

__all__ = ["SambarAdamW", "SambarOptimizerConfig"]


@OptimizerConfig.register_subclass("sambar")
@dataclass
class SambarOptimizerConfig(OptimizerConfig):
    """``--optimizer.type=sambar``: AdamW + SAMBAR, anchored at a sambar bundle.

    Attributes:
        bundle: The parent bundle directory (θ*ᵢ₋₁, Ω̄ᵢ₋₁); ``lerobot-train --policy.path``
            must load its weights (``sambar export BUNDLE --out DIR``).
        importance: Ωᵢ as a safetensors file (``sambar fisher BUNDLE --data NEW --out FILE``).
        rho: SAMBAR's penalty ρ and dual step.
        sambar_eps: SAMBAR's stabilizer ε (``eps`` is AdamW's).
        bundle_content_id, importance_sha256: What the optimizer was anchored at, by content;
            ``build`` fills them in (or refuses a bundle or file that differs from the ones
            given), so ``lerobot-train`` saves them in the checkpoint's ``train_config.json`` and
            ``sambar import-lerobot-checkpoint`` matches the parent by content, not by path.
    """

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    grad_clip_norm: float = 10.0
    bundle: str = ""
    importance: str = ""
    rho: float = 0.02
    sambar_eps: float = 1e-8
    bundle_content_id: str = ""
    importance_sha256: str = ""

    def build(self, params):  # noqa: ANN001 - LeRobot's OptimizerParams
        opt = SambarAdamW(
            params, bundle=self.bundle, importance=self.importance, rho=self.rho, sambar_eps=self.sambar_eps,
            lr=self.lr, betas=self.betas, eps=self.eps, weight_decay=self.weight_decay,
        )
        for field, key in (("bundle_content_id", "content_id"), ("importance_sha256", "importance_sha256")):
            given, actual = getattr(self, field), opt.source[key]
            if given and given != actual:
                raise SambarError(f"--optimizer.{field}={given}: the files read have {actual} (a resumed run must read the same bundle and importance)")
            setattr(self, field, actual)  # saved with the checkpoint's train_config.json
        return opt
