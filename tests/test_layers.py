"""The package's shape, checked from the source at module level: no import cycle between any
two modules (lazy imports inside functions included), no private name imported from another
package, imports that run one way between the rooms (library <- models, training, harness <-
integrations, benchmarks <- studies, bench <- cli), no ``python -m`` entry point outside the
command tree, and ``import ldmg`` without side effects."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import ldmg

ROOT = Path(ldmg.__file__).resolve().parent
LIBRARY = {"ldmg", "guidance", "scorers", "sampler", "schedule", "perturb", "flow"}
# room -> the rooms it may import (besides itself and the library)
ALLOWED = {
    "library": set(),
    "models": set(),
    "training": {"models"},
    "harness": {"models"},
    "integrations": {"models"},
    "benchmarks": {"models", "training", "harness", "integrations"},
    "studies": {"models", "training", "harness", "integrations", "benchmarks"},
    "bench": {"models", "training", "harness", "integrations", "benchmarks", "studies"},
    "cli": {"models", "training", "harness", "integrations", "benchmarks", "studies", "bench"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _target(module: str, name: str) -> str:
    """The module an ``from module import name`` loads: the submodule when there is one."""
    return f"{module}.{name}" if f"{module}.{name}" in MODULES else module


def _imports() -> list[tuple[str, str, str]]:
    """(importing module, imported module, imported name or '') for every ldmg import."""
    rows = []
    for me, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module.split(".")[0] == "ldmg":
                    rows += [(me, _target(node.module, a.name), a.name) for a in node.names]
            elif isinstance(node, ast.Import):
                rows += [(me, a.name, "") for a in node.names if a.name.split(".")[0] == "ldmg"]
    return rows


def _room(module: str) -> str:
    bits = module.split(".")
    if len(bits) == 1 or bits[1] in LIBRARY:
        return "library"
    return bits[1] if bits[1] in ALLOWED else "cli"


def _package(module: str) -> str:
    return module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]


def _find_cycle(edges: dict[str, set[str]]) -> list[str]:
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> list[str]:
        state[n] = 1
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if state.get(m) is None and (found := visit(m, [*stack, m])):
                return found
        state[n] = 2
        return []

    for n in sorted(edges):
        if state.get(n) is None and (found := visit(n, [n])):
            return found
    return []


def test_the_checker_sees_a_cycle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": {"c"}}) == []


def test_no_import_cycle_between_modules():
    edges: dict[str, set[str]] = {}
    for me, mod, _ in _imports():
        if mod != me and mod in MODULES:
            edges.setdefault(me, set()).add(mod)
    cycle = _find_cycle(edges)
    assert not cycle, f"import cycle: {' -> '.join(cycle)}"


def test_no_private_name_crosses_a_package():
    bad = []
    for me, mod, name in _imports():
        if mod not in MODULES or (_package(mod) == _package(me) and name.startswith("_")):
            continue
        private_module = any(b.startswith("_") for b in mod.split(".")[1:])
        if private_module or (name.startswith("_") and name != "__version__"):
            bad.append(f"{me}: from {mod} import {name}")
    assert not bad, bad


def test_imports_run_one_way_between_rooms():
    bad = []
    for me, mod, _ in _imports():
        mine, theirs = _room(me), _room(mod)
        if theirs in ("library", mine) or theirs in ALLOWED[mine]:
            continue
        bad.append(f"{me} ({mine}) imports {mod} ({theirs})")
    assert not bad, bad


def test_no_benchmark_imports_another():
    bad = [
        (me, mod)
        for me, mod, _ in _imports()
        if _room(me) == _room(mod) == "benchmarks" and me.split(".")[2] != mod.split(".")[2]
    ]
    assert not bad, bad


def test_no_module_entry_point_outside_the_command_tree():
    found = [
        name
        for name, path in MODULES.items()
        if name != "ldmg.cli" and '__name__ == "__main__"' in path.read_text()
    ]
    assert not found, f"python -m entry points outside `ldmg`: {found}"


def test_import_ldmg_registers_nothing_with_gymnasium():
    code = (
        "import gymnasium as gym; before = set(gym.registry); import ldmg; "
        "import ldmg.guidance, ldmg.sampler, ldmg.scorers; "
        "print(sorted(set(gym.registry) - before))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    code = (
        "import gymnasium as gym; import ldmg.benchmarks.cubetouch; "
        "print('ldmg/CubeTouch-v0' in gym.registry)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "True", out.stderr


def test_py_typed_ships():
    assert (ROOT / "py.typed").is_file()
