"""The one plug-in registry: built-ins, lazy built-ins, entry points, trust opt-in, suggestions."""

from __future__ import annotations

import pytest

from sambar_artifacts.errors import RegistryError
from sambar_artifacts.registry import Registry


def test_register_and_get_builtin():
    reg: Registry[type] = Registry("widget", "sambar_artifacts.tests.none")

    @reg.register()
    class Alpha:
        name = "alpha"

    assert reg.get("alpha") is Alpha
    assert "alpha" in reg and "beta" not in reg
    assert reg.names() == ["alpha"]


def test_lazy_builtin_is_imported_on_first_get():
    reg: Registry[object] = Registry("widget", "sambar_artifacts.tests.none")
    reg.add_lazy("join", "os.path:join")
    import os.path

    assert reg.get("join") is os.path.join


def test_duplicate_name_refused():
    reg: Registry[object] = Registry("widget", "g")
    reg.add_lazy("a", "os:getcwd")
    with pytest.raises(RegistryError, match="registered twice"):
        reg.add_lazy("a", "os:getpid")


def test_module_attr_needs_trust_and_names_the_string():
    reg: Registry[object] = Registry("policy family", "g")
    with pytest.raises(RegistryError) as e:
        reg.get("os:abort")
    msg = str(e.value)
    assert "'os:abort'" in msg and "trust_remote_code" in msg and "\n" not in msg
    import os

    assert reg.get("os:getpid", trust_remote_code=True) is os.getpid


def test_unknown_name_suggests_the_closest():
    reg: Registry[object] = Registry("method", "g")
    for n in ("sambar", "sambar-norm", "sft"):
        reg.add_lazy(n, "os:getcwd")
    with pytest.raises(RegistryError, match="did you mean 'sambar-norm'"):
        reg.get("sambar-nrom")
    with pytest.raises(RegistryError, match="known: sambar, sambar-norm, sft"):
        reg.get("zzz")


def test_trusted_target_that_does_not_exist_is_a_one_line_error():
    reg: Registry[object] = Registry("suite", "g")
    with pytest.raises(RegistryError, match="cannot import 'no_such_module_xyz'"):
        reg.get("no_such_module_xyz:thing", trust_remote_code=True)
    with pytest.raises(RegistryError, match="has no attribute 'nope'"):
        reg.get("os:nope", trust_remote_code=True)
