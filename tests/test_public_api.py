"""The package's public face: every advertised name resolves, and importing it stays cheap."""

from __future__ import annotations

import subprocess
import sys

import pytest

import sambar_artifacts


@pytest.mark.parametrize("name", sambar_artifacts.__all__)
def test_every_public_name_resolves(name):
    assert getattr(sambar_artifacts, name) is not None


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        sambar_artifacts.nope  # noqa: B018


def test_import_does_not_import_torch():
    code = "import sys, sambar_artifacts, sambar_artifacts.methods, sambar_artifacts.params; print('torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
