"""Finetuning methods: SAMBAR and the paper's baselines, each data + hooks in a registry.

A method sees the model, the anchor θ*ᵢ₋₁ (the weights at the start of the stage), the prior
importance Ω̄ᵢ₋₁ and the task importance Ωᵢ, and contributes up to three hooks to the one
training loop in :mod:`sambar_artifacts.finetune`: ``augment_gradients`` (after backward),
``after_step`` (after the optimizer step) and ``finish`` (a post-hoc transform, RETAIN).
``prepare`` may swap in a different module to train (LoRA wraps the policy with adapters), and
``finish`` then returns the module whose weights the new bundle keeps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from .errors import TrainingError
from .sambar import Sambar

Tensors = Mapping[str, torch.Tensor]


@dataclass
class Method:
    """Base class: plain SFT (no hooks). Subclasses add hyperparameters as dataclass fields."""

    name: ClassVar[str] = "sft"
    needs_importance: ClassVar[bool] = False
    needs_replay: ClassVar[bool] = False
    # Where the new task's Fisher that enters Ω̄ (eq. 11) is taken: "start" = Ωᵢ at θ*ᵢ₋₁, as in
    # Algorithm 1; "end" = recomputed at the finetuned θ*ᵢ (variant sambar-post).
    statistics_fisher: ClassVar[str] = "start"
    description: ClassVar[str] = "supervised finetuning on the new task, no protection against forgetting"

    def __post_init__(self) -> None:
        self._params: dict[str, nn.Parameter] = {}

    def hyperparameters(self) -> dict[str, Any]:
        """The method's hyperparameters, recorded in the bundle."""
        return dataclasses.asdict(self)

    def prepare(self, model: nn.Module) -> nn.Module:
        """The module to train (called before :meth:`start`); by default ``model`` itself."""
        return model

    def start(self, model: nn.Module, anchor: Tensors, prior_importance: Tensors | None, task_importance: Tensors | None) -> None:
        """Set up for a stage starting at θ = ``anchor``."""
        self._params = {k: p for k, p in model.named_parameters() if p.requires_grad}

    def augment_gradients(self) -> None:
        """Modify gradients after backward, before the optimizer step."""

    def after_step(self) -> None:
        """Called after every optimizer step."""

    def finish(self, model: nn.Module) -> nn.Module | None:
        """Transform the weights once training ends; may return the module to keep (else ``model``)."""

    def metrics(self) -> dict[str, float]:
        return {}

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Tensors to checkpoint (besides model and optimizer)."""
        return {}

    def state_scalars(self) -> dict[str, Any]:
        return {}

    def load_state(self, tensors: Tensors, scalars: Mapping[str, Any]) -> None:
        """Restore :meth:`state_tensors` / :meth:`state_scalars`."""


@dataclass
class SFT(Method):
    pass


@dataclass
class _FixedPenalty(Method):
    """λ Σ F (θ − θ*)²; gradient 2λ F (θ − θ*) added after backward."""

    lam: float = 0.02

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.lam > 0:
            raise TrainingError(f"--lam must be > 0, got {self.lam}")
        self._anchor: dict[str, torch.Tensor] = {}
        self._f: dict[str, torch.Tensor] | None = None

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        self._anchor = {k: anchor[k].detach().float().clone() for k in self._params}

    @torch.no_grad()
    def augment_gradients(self) -> None:
        for k, p in self._params.items():
            d = p.detach().float() - self._anchor[k]
            if self._f is not None:
                d.mul_(self._f[k])
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            p.grad.add_(d.to(p.grad.dtype), alpha=2 * self.lam)

    @torch.no_grad()
    def metrics(self) -> dict[str, float]:
        drift = sum(float((p.detach().float() - self._anchor[k]).square().sum()) for k, p in self._params.items())
        return {"drift": drift**0.5}


@dataclass
class L2(_FixedPenalty):
    name: ClassVar[str] = "l2"
    description: ClassVar[str] = "fixed penalty λ‖θ − θ*ᵢ₋₁‖²"


@dataclass
class EWC(_FixedPenalty):
    """EWC's penalty with F = Ω̄ᵢ₋₁ by default: the Fisher of the tasks to protect, which the
    bundle carries. ``fisher="task"`` uses the stage-start Fisher of the current data instead
    (what the paper's wording, "estimated at the start of each stage", suggests)."""

    name: ClassVar[str] = "ewc"
    needs_importance: ClassVar[bool] = True
    description: ClassVar[str] = "fixed penalty λ Σ F (θ − θ*ᵢ₋₁)², F = Ω̄ (or the stage-start Fisher)"
    fisher: str = "prior"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fisher not in ("prior", "task"):
            raise TrainingError(f"--ewc-fisher must be 'prior' or 'task', got {self.fisher!r}")

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        source = prior_importance if self.fisher == "prior" else task_importance
        if source is None:
            raise TrainingError("ewc needs importance (make one with `sambar fisher` or `sambar pretrain`)")
        self._f = {k: source[k].detach().float() for k in self._params}


@dataclass
class SambarMethod(Method):
    """SAMBAR, Algorithm 1 exactly (importance-weighted anchor, method of multipliers)."""

    name: ClassVar[str] = "sambar"
    needs_importance: ClassVar[bool] = True
    description: ClassVar[str] = "Algorithm 1: importance-weighted anchor enforced by the method of multipliers"
    rho: float = 0.02
    eps: float = 1e-8
    use_importance: ClassVar[bool] = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.rho > 0:
            raise TrainingError(f"--rho must be > 0, got {self.rho}")
        if not self.eps > 0:
            raise TrainingError(f"--eps must be > 0, got {self.eps}")
        self._sambar: Sambar | None = None

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        self._sambar = Sambar(model, anchor, prior_importance, task_importance, rho=self.rho, eps=self.eps, use_importance=self.use_importance)

    def augment_gradients(self) -> None:
        self._sambar.augment_gradients()

    def after_step(self) -> None:
        self._sambar.dual_update()

    def metrics(self) -> dict[str, float]:
        return self._sambar.metrics()

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return self._sambar.state_dict()["tensors"]

    def state_scalars(self) -> dict[str, Any]:
        s = self._sambar.state_dict()
        return {k: v for k, v in s.items() if k != "tensors"}

    def load_state(self, tensors, scalars) -> None:
        self._sambar.load_state_dict({**scalars, "tensors": tensors})


@dataclass
class SambarUniform(SambarMethod):
    """SAMBAR w/o importance (eqs. 8–9): the anchor is θ*ᵢ₋₁ itself."""

    name: ClassVar[str] = "sambar-uniform"
    needs_importance: ClassVar[bool] = False
    description: ClassVar[str] = "SAMBAR w/o importance: method of multipliers with z = θ*ᵢ₋₁"
    use_importance: ClassVar[bool] = False


def _unit_mean(t: Tensors) -> dict[str, torch.Tensor]:
    """Scale an importance so that its mean over all entries is 1 (all-zero stays zero)."""
    total = sum(float(v.double().sum()) for v in t.values())
    count = sum(v.numel() for v in t.values())
    scale = count / total if total > 0 else 1.0
    return {k: v.detach().float() * scale for k, v in t.items()}


@dataclass
class SambarNorm(SambarMethod):
    """SAMBAR with Ω̄ and Ω each rescaled to unit mean before forming the anchor (a variant).

    Why: at θ*ᵢ₋₁ the learned tasks' gradients are near zero while the new task's are large, so
    raw Ω ≫ Ω̄ almost everywhere and w = Ω̄/(Ω̄ + Ω + ε) ≈ 0: the anchor follows θ and barely
    constrains. Equalizing the two scales keeps their relative pattern but lets w be large
    where the old tasks care more than the new one. Otherwise identical to Algorithm 1.
    """

    name: ClassVar[str] = "sambar-norm"
    description: ClassVar[str] = "variant: Algorithm 1 with Ω̄ and Ω each normalized to unit mean"

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        if prior_importance is None or task_importance is None:
            raise TrainingError("sambar-norm needs prior and task importance")
        keys = [k for k, p in model.named_parameters() if p.requires_grad]
        prior = _unit_mean({k: prior_importance[k] for k in keys})
        task = _unit_mean({k: task_importance[k] for k in keys})
        super().start(model, anchor, prior, task)


@dataclass
class SambarPost(SambarMethod):
    """Variant: Algorithm 1 within the stage; Ω̄ is updated with the Fisher at the *finetuned* θ*ᵢ.

    Algorithm 1 adds Ωᵢ = IMPORTANCE(θ*ᵢ₋₁, Dᵢ) to Ω̄ (eq. 11): the Fisher of a task not yet
    learned, whose gradients are large (on Meta-World its mean was ~9000× that of Ω̄₀, which is
    taken at the pretrained optimum). Ω̄ is then dominated by the newest tasks and the
    pretraining tasks' importance is swamped in every later stage. Taking the new task's Fisher
    at θ*ᵢ, where it has been learned, puts every task's entry in Ω̄ on the same footing as Ω̄₀.
    The stage itself (w from Ωᵢ at θ*ᵢ₋₁, ρ, the dual) is unchanged; one more Fisher pass per stage.
    """

    name: ClassVar[str] = "sambar-post"
    description: ClassVar[str] = "variant: Algorithm 1, but Ω̄ updated with the new task's Fisher at the finetuned θ*ᵢ"
    statistics_fisher: ClassVar[str] = "end"


@dataclass
class SambarNormPost(SambarNorm):
    """Variant: both fixes together: unit-mean Ω̄ and Ω within the stage (``sambar-norm``) and Ω̄
    updated with the Fisher at the finetuned θ*ᵢ (``sambar-post``)."""

    name: ClassVar[str] = "sambar-norm-post"
    description: ClassVar[str] = "variant: sambar-norm within the stage, Ω̄ updated as in sambar-post"
    statistics_fisher: ClassVar[str] = "end"


@dataclass
class LoRA(Method):
    """LoRA through ``peft``: adapters on every Linear layer, only they train, merged at the end.

    The merged bundle keeps the original architecture and tensor names, so a LoRA stage can be
    followed by any other method (or another LoRA stage, with fresh adapters).
    """

    name: ClassVar[str] = "lora"
    description: ClassVar[str] = "low-rank adapters (peft) on every Linear layer, merged back after training"
    rank: int = 8
    lora_alpha: float = 16.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rank < 1:
            raise TrainingError(f"--rank must be >= 1, got {self.rank}")
        self._peft: nn.Module | None = None

    def prepare(self, model: nn.Module) -> nn.Module:
        from peft import LoraConfig, get_peft_model  # heavy import; only LoRA stages pay it

        targets = [n for n, mod in model.named_modules() if isinstance(mod, nn.Linear)]
        if not targets:
            raise TrainingError("lora: the policy has no Linear layers to adapt")
        cfg = LoraConfig(r=self.rank, lora_alpha=self.lora_alpha, target_modules=targets, lora_dropout=0.0, bias="none")
        self._peft = get_peft_model(model, cfg)
        return self._peft

    def finish(self, model: nn.Module) -> nn.Module:
        merged = (self._peft or model).merge_and_unload()
        for p in merged.parameters():
            p.requires_grad_(True)
        return merged


@dataclass
class Retain(Method):
    """RETAIN: SFT, then θ = (1 − α) θ_start + α θ_ft."""

    name: ClassVar[str] = "retain"
    description: ClassVar[str] = "SFT, then interpolate θ = (1 − α) θ* + α θ_ft"
    alpha: float = 0.9

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.alpha <= 1:
            raise TrainingError(f"--alpha must be in [0, 1], got {self.alpha}")
        self._start: dict[str, torch.Tensor] = {}

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        self._start = {k: anchor[k].detach().clone() for k in self._params}

    @torch.no_grad()
    def finish(self, model: nn.Module) -> None:
        for k, p in self._params.items():
            p.mul_(self.alpha).add_(self._start[k].to(p.dtype), alpha=1 - self.alpha)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {f"start.{k}": v for k, v in self._start.items()}

    def load_state(self, tensors, scalars) -> None:
        for k in self._start:
            self._start[k].copy_(tensors[f"start.{k}"])


@dataclass
class CoTrain(Method):
    """Co-training (replay): batches drawn equally from the new demos and earlier tasks' demos.

    An upper bound that needs the old data (``--replay DEMOS``), for benchmarks."""

    name: ClassVar[str] = "cotrain"
    needs_replay: ClassVar[bool] = True
    description: ClassVar[str] = "replay: half of every batch from earlier tasks' demos (needs old data)"


@dataclass
class SambarExpected(SambarMethod):
    """Variant: Algorithm 1 with the *expected* Fisher (sambar_artifacts.estimators) for Ωᵢ.

    The empirical Fisher of a task not yet learned is orders of magnitude above that of the
    learned tasks (docs/results.md), so w = Ω̄/(Ω̄ + Ω + ε) ≈ 0 and the anchor holds nothing. The
    Fisher of the policy's own action distribution does not depend on the labels, so old and new
    tasks are measured on one footing. The stage needs a parent Ω̄ from the same estimator
    (``sambar pretrain --estimator expected``). Everything else is Algorithm 1.
    """

    name: ClassVar[str] = "sambar-xf"
    description: ClassVar[str] = "variant: Algorithm 1 with the expected Fisher (actions sampled from the policy) as importance"
    estimator: ClassVar[str | None] = "expected"


METHODS: dict[str, type[Method]] = {m.name: m for m in (SFT, L2, EWC, SambarUniform, SambarMethod, SambarNorm, SambarPost, SambarNormPost, LoRA, Retain, CoTrain, SambarExpected)}


def get_method(name: str, **hyperparameters: Any) -> Method:
    """Instantiate a registered method with the hyperparameters it accepts (others are ignored).

    Raises:
        TrainingError: Unknown method name or an invalid hyperparameter.
    """
    try:
        cls = METHODS[name]
    except KeyError:
        raise TrainingError(f"--method: unknown method {name!r}; choose one of {', '.join(METHODS)}") from None
    accepted = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in hyperparameters.items() if k in accepted and v is not None})

