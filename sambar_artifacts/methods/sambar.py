"""SAMBAR (Algorithm 1) and its variants, all on the one :class:`~sambar_artifacts.sambar.Sambar` state."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from ..errors import ParameterError, TrainingError
from ..params import param
from .base import Method, Tensors

if TYPE_CHECKING:
    import torch

    from ..sambar import Sambar
    from ..training.config import TrainConfig


@dataclass
class SambarMethod(Method):
    """SAMBAR, Algorithm 1 exactly (importance-weighted anchor, method of multipliers)."""

    name: ClassVar[str] = "sambar"
    needs_importance: ClassVar[bool] = True
    description: ClassVar[str] = "Algorithm 1: importance-weighted anchor enforced by the method of multipliers"
    use_importance: ClassVar[bool] = True
    rho: float = param(0.02, "penalty ρ and dual step size (picked on validation seeds, docs/results.md)", gt=0)
    eps: float = param(1e-8, "stabilizer ε of w = Ω̄/(Ω̄+Ω+ε)", gt=0)
    state_dtype: str = param("float32", "dtype of θ* and q; bfloat16 saves 4 B per parameter (docs/benchmarks-sambar.md)",
                             choices=("float32", "bfloat16"), advanced=True)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._sambar: "Sambar | None" = None

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        from ..sambar import Sambar

        super().start(model, anchor, prior_importance, task_importance)
        import torch

        self._sambar = Sambar(model, anchor, prior_importance, task_importance, rho=self.rho, eps=self.eps,
                              use_importance=self.use_importance, state_dtype=getattr(torch, self.state_dtype))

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


def _unit_mean(t: Tensors) -> dict[str, "torch.Tensor"]:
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


class _RefitStatistics:
    """Mixin: Ω̄ updated by eq. (11) with the new task's Fisher recomputed at the finetuned θ*ᵢ.

    Algorithm 1 adds Ωᵢ = IMPORTANCE(θ*ᵢ₋₁, Dᵢ) to Ω̄: the Fisher of a task not yet learned, whose
    gradients are large (on Meta-World its mean was ~9000× that of Ω̄₀, which is taken at the
    pretrained optimum), so Ω̄ is dominated by the newest tasks. Taking the new task's Fisher at
    θ*ᵢ, where it has been learned, puts every task's entry on the same footing as Ω̄₀. Still a
    count-weighted mean, so bundles made this way merge like any other.
    """

    def update_statistics(self, prior, count, task_importance, refit):
        from ..importance import accumulate_importance

        return accumulate_importance(prior, count, refit())


@dataclass
class SambarPost(_RefitStatistics, SambarMethod):
    """Variant: Algorithm 1 within the stage; Ω̄ is updated with the Fisher at the *finetuned* θ*ᵢ."""

    name: ClassVar[str] = "sambar-post"
    description: ClassVar[str] = "variant: Algorithm 1, but Ω̄ updated with the new task's Fisher at the finetuned θ*ᵢ"


@dataclass
class SambarNormPost(_RefitStatistics, SambarNorm):
    """Variant: both fixes together: unit-mean Ω̄ and Ω within the stage (``sambar-norm``) and Ω̄
    updated with the Fisher at the finetuned θ*ᵢ (``sambar-post``)."""

    name: ClassVar[str] = "sambar-norm-post"
    description: ClassVar[str] = "variant: sambar-norm within the stage, Ω̄ updated as in sambar-post"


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


@dataclass
class SambarRamp(SambarMethod):
    """Variant: Algorithm 1 with an increasing ρ, the method of multipliers' textbook remedy when
    the violation does not fall (docs/protocol.md amendment 5 (iii)).

    Round 4 measured ‖θ − z‖ and ‖u‖ rising through every stage at ρ 0.02: the constraint is never
    enforced within the stage. Every ``steps / checks`` steps the violation is compared with its
    value at the previous check (0 at the stage start); where it has not fallen, ρ ←
    min(ρ_max, growth · ρ). The new ρ is both the penalty and the dual step from the next step on;
    each stage starts again at ``rho`` (a fresh state, as Algorithm 1's u).
    """

    name: ClassVar[str] = "sambar-ramp"
    description: ClassVar[str] = "variant: Algorithm 1 with ρ ← min(ρ_max, growth·ρ) at each of `checks` even points of the stage where ‖θ − z‖ has not fallen"
    # The decision reads the violation over all parameters, which an FSDP rank does not hold.
    whole_parameters: ClassVar[bool] = True
    rho_max: float = param(1.0, "the largest ρ the ramp reaches (≥ rho)", gt=0)
    growth: float = param(1.5, "factor ρ grows by at a check where ‖θ − z‖ has not fallen", gt=1, advanced=True)
    checks: int = param(10, "checks per stage, evenly spaced", ge=1, advanced=True)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rho_max < self.rho:
            raise ParameterError(f"sambar-ramp: rho_max ({self.rho_max}) must be >= rho ({self.rho})")
        self._every: int | None = None
        self._last = 0.0

    def configure(self, config: "TrainConfig") -> "TrainConfig":
        self._every = max(1, config.steps // self.checks)
        return config

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        if self._every is None:
            raise TrainingError("sambar-ramp: configure(config) must be called before start (the checks are tenths of the stage)")
        super().start(model, anchor, prior_importance, task_importance)
        self._last = 0.0

    def after_step(self) -> None:
        super().after_step()
        s = self._sambar
        if s.steps % self._every == 0:
            v = s.metrics()["violation"]
            if v >= self._last:
                s.rho = min(self.rho_max, self.growth * s.rho)
            self._last = v

    def metrics(self) -> dict[str, float]:
        return {**super().metrics(), "rho": self._sambar.rho}

    def state_scalars(self) -> dict[str, Any]:
        return {**super().state_scalars(), "ramp_last": self._last}

    def load_state(self, tensors, scalars) -> None:
        scalars = dict(scalars)
        self._last = float(scalars.pop("ramp_last"))
        super().load_state(tensors, scalars)
