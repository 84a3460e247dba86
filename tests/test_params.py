"""Hyperparameters declared once on dataclass fields: validation, unknown keys, parsing, tables."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from sambar_artifacts.errors import ParameterError
from sambar_artifacts.params import check_declared, declared, param, params_table, parse_assignments, split_known


@dataclass
class Thing:
    name = "thing"
    rho: float = param(0.02, "penalty", gt=0)
    alpha: float = param(0.9, "interpolation", ge=0, le=1)
    rank: int = param(8, "rank", ge=1)
    fisher: str = param("prior", "which F", choices=("prior", "task"), flag="ewc-fisher")

    def __post_init__(self):
        check_declared(self)


def test_defaults_and_declarations():
    t = Thing()
    assert (t.rho, t.alpha, t.rank, t.fisher) == (0.02, 0.9, 8, "prior")
    d = declared(Thing)
    assert list(d) == ["rho", "alpha", "rank", "fisher"]
    assert d["fisher"].flag == "ewc-fisher"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"rho": 0}, "thing: rho must be > 0, got 0"),
        ({"alpha": 1.5}, "thing: alpha must be in [0, 1], got 1.5"),
        ({"rank": 0}, "thing: rank must be >= 1, got 0"),
        ({"rank": 2.5}, "thing: rank must be an integer"),
        ({"fisher": "both"}, "thing: fisher must be one of prior, task"),
        ({"rho": "big"}, "thing: rho must be a number"),
        ({"rho": float("nan")}, "finite"),
    ],
)
def test_out_of_range_values_are_one_line_errors(kwargs, message):
    with pytest.raises(ParameterError) as e:
        Thing(**kwargs)
    assert message in str(e.value)


def test_int_given_for_float_is_converted():
    assert isinstance(Thing(rho=1).rho, float)


def test_unknown_key_is_an_error_with_a_suggestion():
    with pytest.raises(ParameterError, match=r"unknown parameter 'rhoo' \(did you mean 'rho'\?\)"):
        split_known("thing", declared(Thing), {"rhoo": 1.0})
    assert split_known("thing", declared(Thing), {"rho": 1.0, "alpha": None}) == {"rho": 1.0}
    assert split_known("thing", declared(Thing), {"zzz": 1}, strict=False) == {}


def test_parse_assignments():
    assert parse_assignments(["rho=0.2", "rank=4", "fisher=task", "lora-alpha=16", "fused=true"]) == {
        "rho": 0.2, "rank": 4, "fisher": "task", "lora_alpha": 16, "fused": True,
    }
    with pytest.raises(ParameterError, match="expected KEY=VALUE"):
        parse_assignments(["rho"])


def test_params_table_rows():
    rows = params_table(declared(Thing))
    assert rows[0] == {"name": "rho", "flag": "--rho", "default": "0.02", "range": "> 0", "unit": "", "help": "penalty"}
    assert rows[3] == {"name": "fisher", "flag": "--ewc-fisher", "default": "'prior'", "range": "one of prior, task", "unit": "", "help": "which F"}
