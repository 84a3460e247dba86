"""The architecture, enforced: a format floor without torch or network, one module that talks to the Hub."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOOR = ["constants", "errors", "spec", "tensorio", "atomic", "card", "bundle", "importance_file", "registry", "params"]
NETWORK = re.compile(r"^\s*(import|from)\s+(huggingface_hub|httpx|requests|urllib\.request|http\.client|socket)\b", re.M)


@pytest.mark.parametrize("module", FLOOR)
def test_format_floor_imports_neither_torch_nor_the_network(module):
    code = (
        f"import sys, sambar_artifacts.{module}\n"
        "bad = [m for m in ('torch', 'huggingface_hub', 'httpx', 'requests') if m in sys.modules]\n"
        "print(bad)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_only_the_hub_module_talks_to_the_network():
    talkers = []
    for path in sorted((ROOT / "sambar_artifacts").rglob("*.py")) + sorted((ROOT / "cli").rglob("*.py")):
        if NETWORK.search(path.read_text()):
            talkers.append(str(path.relative_to(ROOT)))
    # atomic.py records the host name of a lock holder (socket.gethostname), nothing else.
    assert set(talkers) <= {"sambar_artifacts/hub.py", "sambar_artifacts/atomic.py"}, talkers
    assert "sambar_artifacts/hub.py" in talkers


STAGE_MODULES = ["finetune", "stage", "distributed", "training.config", "training.layout", "training.loop", "training.checkpoint",
                 "training.importance", "training.sampler", "methods", "policies.lerobot"]


def _imports(module: str) -> list[tuple[str, list[str]]]:
    """(imported module, names) for every `from X import ...` inside the package, at any depth of the file."""
    import ast

    path = ROOT / "sambar_artifacts" / (module.replace(".", "/") + ".py")
    if not path.exists():
        path = ROOT / "sambar_artifacts" / module.replace(".", "/") / "__init__.py"
    package = module.rsplit(".", 1)[0].split(".") if path.name != "__init__.py" and "." in module else module.split(".") if path.name == "__init__.py" else []
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
            if node.module is None:  # `from . import finetune as ft`: the names are modules
                out += [(".".join([*base, a.name]), []) for a in node.names]
            else:
                out.append((".".join([*base, *node.module.split(".")]), [a.name for a in node.names]))
    return out


def test_the_stage_modules_import_no_private_names_and_form_no_cycle():
    """distributed.py once imported finetune's private _prepare/_check_inputs/_fingerprint, and finetune imported it back."""
    graph: dict[str, set[str]] = {}
    for module in STAGE_MODULES:
        edges = set()
        for target, names in _imports(module):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            assert not private, f"{module} imports private {private} from {target}"
            edges.add(target)
        graph[module] = edges
    assert "finetune" not in graph["distributed"] and "stage" not in graph["distributed"]
    assert "finetune" not in graph["stage"]

    def reach(start: str, seen: set[str]) -> set[str]:
        for nxt in graph.get(start, ()):
            if nxt not in seen:
                seen.add(nxt)
                reach(nxt, seen)
        return seen

    for module in graph:
        assert module not in reach(module, set()), f"import cycle through {module}"
