"""The merge-method contract: per-chunk elementwise arithmetic in float32 over a :class:`TensorJob`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from ...params import Param
from ...tensorio import TensorInfo, TensorSet
from ..stream import _chunks, _read

if TYPE_CHECKING:
    from ..config import MergeConfig

ParamValue = float | tuple[float, ...]


@dataclass
class TensorJob:
    """What a method sees of one tensor: its name, parameters and row-chunk readers."""

    name: str
    info: TensorInfo
    config: "MergeConfig"
    inputs: Sequence[TensorSet]
    base: TensorSet | None
    importances: Sequence[TensorSet] | None  # every input's Ω̄ covers this tensor, or None

    def param(self, name: str) -> ParamValue:
        return self.config.value(name, self.name)

    def chunks(self) -> list[slice | None]:
        return _chunks(self.info.shape)

    def read_inputs(self, rows: slice | None) -> list[torch.Tensor]:
        return [_read(t, self.name, rows) for t in self.inputs]

    def read_base(self, rows: slice | None) -> torch.Tensor:
        assert self.base is not None
        return _read(self.base, self.name, rows)

    def read_importances(self, rows: slice | None) -> list[torch.Tensor]:
        assert self.importances is not None
        return [_read(t, self.name, rows) for t in self.importances]



class MergeMethod:
    """A weight-merge method: per-chunk elementwise arithmetic in float32.

    Subclasses set the class attributes, implement :meth:`combine`, and may implement
    :meth:`prepare` (a pass over the tensor before combining, e.g. TIES thresholds).
    """

    name: ClassVar[str]
    needs_base: ClassVar[bool] = False
    min_inputs: ClassVar[int] = 2
    max_inputs: ClassVar[int | None] = None
    uses_importance: ClassVar[bool] = False
    params: ClassVar[dict[str, Param]] = {}
    formula: ClassVar[str] = ""

    @classmethod
    def validate(cls, config: "MergeConfig") -> None:
        """Cross-parameter checks (ranges are checked by each :class:`~sambar_artifacts.params.Param`)."""

    def prepare(self, job: TensorJob) -> Any:
        return None

    def combine(self, job: TensorJob, rows: slice | None, xs: list[torch.Tensor], base: torch.Tensor | None, state: Any) -> torch.Tensor:
        raise NotImplementedError


METHODS: dict[str, type[MergeMethod]] = {}



def _per_input(value: ParamValue, n: int) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (float(value),) * n
