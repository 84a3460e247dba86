"""The architecture, enforced: a format floor without torch or network, one module that talks to the Hub."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOOR = ["constants", "errors", "_fastschema", "spec", "tensor_read", "file_check", "tensor_write", "hashed_write", "bounded", "atomic", "card", "bundle", "importance_file", "registry", "params"]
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


# The floors of the house, lowest first: a module imports its own floor or lower ones, never
# higher (a name is a module or a package; the longest match places a module). The package's
# __init__ is the public facade over every floor (and holds __version__), so it is outside them.
FLOORS = [
    ["constants", "errors", "bounded", "params", "registry", "machine", "hardware", "_fastschema"],
    ["spec", "tensor_read", "file_check", "hashed_write", "tensor_write", "atomic", "card", "bundle", "importance_file", "training.config"],
    ["_persample", "importance", "estimators", "sambar", "methods", "data", "policies", "training"],
    ["distributed", "stage", "finetune", "evaluate", "merge", "hub", "sim"],
    ["experiments"],
]
MAX_LINES = 600
LONG_REASON = "# Over 600 lines:"


def _module_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (at any depth of the file, lazy imports included)."""
    import ast

    pkg_root = ROOT / "sambar_artifacts"
    modules = {}
    for path in sorted(pkg_root.rglob("*.py")):
        parts = list(path.relative_to(pkg_root).with_suffix("").parts)
        is_init = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_init else parts)
        modules[name] = (path, parts[:-1] if is_init else parts[:-1])

    def resolve(dotted: str) -> str:
        # `from ..x import name`: name may be a module (x.name) or an attribute of x
        while dotted and dotted not in modules:
            dotted = dotted.rpartition(".")[0]
        return dotted

    graph: dict[str, set[str]] = {}
    for name, (path, package) in modules.items():
        out = set()
        tree = ast.parse(path.read_text())
        # Imports for type annotations only are no arrows: nothing is imported at run time.
        typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and ast.unparse(block.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
                       for n in ast.walk(block)}
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            targets = []
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[: len(package) - (node.level - 1)]
                prefix = ".".join([*base, *(node.module.split(".") if node.module else [])])
                targets = [f"{prefix}.{a.name}" if prefix else a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("sambar_artifacts"):
                prefix = node.module.removeprefix("sambar_artifacts").lstrip(".")
                targets = [f"{prefix}.{a.name}" if prefix else a.name for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name.removeprefix("sambar_artifacts").lstrip(".") for a in node.names if a.name.split(".")[0] == "sambar_artifacts"]
            out |= {resolve(t) for t in targets}
        graph[name] = out - {name}
    return graph


def _floor(module: str) -> int:
    best = max((p for f in FLOORS for p in f if module == p or module.startswith(p + ".")), key=len, default=None)
    assert best is not None, f"{module}: on no floor; add it to FLOORS in tests/test_layout.py"
    return next(i for i, f in enumerate(FLOORS) if best in f)


def test_the_import_graph_has_no_cycle_and_no_upward_arrow():
    graph = _module_graph()
    assert {"bundle", "tensor_read", "tensor_write", "merge.methods.task_arithmetic", "training.config"} <= set(graph)
    # The facade is imported (for __version__) but imports nothing at import time that imports it back.
    facade = {m for m, deps in graph.items() if "" in deps}
    graph = {m: deps - {""} for m, deps in graph.items() if m}
    up = sorted(f"{m} -> {d}" for m, deps in graph.items() for d in deps if _floor(d) > _floor(m))
    assert not up, f"upward imports: {up}"
    assert "demos" not in graph and "retention" not in graph and "tensorio" not in graph  # the shims are gone
    assert facade  # the resolution above sees `from .. import __version__`

    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path[path.index(d):], d]))
            if d not in state:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_library_never_imports_the_cli():
    for path in (ROOT / "sambar_artifacts").rglob("*.py"):
        assert not re.search(r"^\s*(from|import)\s+sambar_cli\b", path.read_text(), re.M), path


def test_no_file_is_over_600_lines_without_a_reason_at_its_top():
    long = []
    for path in sorted([*(ROOT / "sambar_artifacts").rglob("*.py"), *(ROOT / "cli").rglob("*.py")]):
        lines = path.read_text().splitlines()
        if len(lines) > MAX_LINES and not any(line.startswith(LONG_REASON) and len(line) > len(LONG_REASON) + 20 for line in lines[:40]):
            long.append(f"{path.relative_to(ROOT)} ({len(lines)} lines)")
    assert not long, f"split these or say why at the top ({LONG_REASON} ...): {long}"
