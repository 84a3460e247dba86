"""The stand-alone importance file: float32 tensors and provenance round trip, bad metadata refused."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from sambar_artifacts.constants import PROVENANCE_METADATA_KEY
from sambar_artifacts.errors import BundleError
from sambar_artifacts.importance_file import load_importance, save_importance


def test_round_trip_keeps_values_as_float32_and_the_provenance(tmp_path):
    omega = {"a.weight": torch.rand(3, 4, dtype=torch.float64), "b": torch.rand(5)}
    prov = {"granularity": "sample", "batch_size": 8, "loss": "gaussian-nll"}
    path = save_importance(tmp_path / "omega.safetensors", omega, prov)
    tensors, got = load_importance(path)
    assert got == prov
    assert tensors["a.weight"].dtype == torch.float32
    assert torch.equal(tensors["a.weight"], omega["a.weight"].float()) and torch.equal(tensors["b"], omega["b"])


def test_file_without_provenance_gives_none(tmp_path):
    save_file({"x": torch.ones(2)}, str(tmp_path / "o.safetensors"))
    _, prov = load_importance(tmp_path / "o.safetensors")
    assert prov is None


@pytest.mark.parametrize("raw, message", [("{not json", "is not JSON"), (json.dumps([1, 2]), "must be a JSON object")])
def test_bad_provenance_metadata_is_a_one_line_error(tmp_path, raw, message):
    save_file({"x": torch.ones(2)}, str(tmp_path / "o.safetensors"), metadata={PROVENANCE_METADATA_KEY: raw})
    with pytest.raises(BundleError, match=message):
        load_importance(tmp_path / "o.safetensors")
