"""The package's shape, checked from the source: no import cycle between ldmg's parts (its
top-level modules and subpackages), no private name imported across parts, the method side
(guidance, scorers, sampler, schedule) importing nothing else of ldmg, and the harness
importing no benchmark."""

from __future__ import annotations

import ast
from pathlib import Path

import ldmg

ROOT = Path(ldmg.__file__).resolve().parent
METHOD_SIDE = {"guidance", "scorers", "sampler", "schedule", "perturb"}
BENCHMARKS = {"cubes", "calvin"}


def _part(module: str) -> str | None:
    bits = module.split(".")
    return bits[1] if len(bits) > 1 and bits[0] == "ldmg" else None


def _imports() -> list[tuple[str, str, str]]:
    """(importing part, imported module, imported name or '') for every ldmg import."""
    rows = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        mod = ".".join(rel.parts)
        if mod.endswith(".__init__"):
            mod = mod[: -len(".__init__")]
        me = _part(mod)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    rows.append((me, node.module, a.name))
            elif isinstance(node, ast.Import):
                for a in node.names:
                    rows.append((me, a.name, ""))
    return [(me, m, n) for me, m, n in rows if me is not None and m.split(".")[0] == "ldmg"]


def _edges() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for me, mod, name in _imports():
        other = _part(mod) or (
            name if (ROOT / name).exists() or (ROOT / f"{name}.py").exists() else None
        )
        if other and other != me:
            edges.setdefault(me, set()).add(other)
    return edges


def test_no_import_cycle_between_parts():
    edges = _edges()
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(n: str, stack: list[str]) -> bool:
        state[n] = 1
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                cycle.extend([*stack[stack.index(m) :], m] if m in stack else [n, m])
                return True
            if state.get(m) is None and visit(m, [*stack, m]):
                return True
        state[n] = 2
        return False

    for n in sorted(edges):
        if state.get(n) is None and visit(n, [n]):
            break
    assert not cycle, f"import cycle: {' -> '.join(cycle)}"


def test_no_private_name_crosses_parts():
    bad = []
    for me, mod, name in _imports():
        other = _part(mod)
        if other is None or other == me:
            continue
        if any(b.startswith("_") and b != "__init__" for b in mod.split(".")) or (
            name.startswith("_") and name != "__version__"
        ):
            bad.append(f"{me}: from {mod} import {name}")
    assert not bad, bad


def test_method_side_imports_nothing_else_and_harness_no_benchmark():
    edges = _edges()
    for part in METHOD_SIDE:
        assert edges.get(part, set()) <= METHOD_SIDE, (part, edges.get(part))
    assert not edges.get("harness", set()) & BENCHMARKS, edges.get("harness")
    for b in BENCHMARKS:
        assert not edges.get(b, set()) & (BENCHMARKS - {b}), (b, edges.get(b))


def test_the_lerobot_integration_imports_only_the_method_side():
    edges = _edges()
    assert "lerobot" in {p.name for p in ROOT.iterdir()}, "src/ldmg/lerobot moved"
    assert edges.get("lerobot", set()) <= METHOD_SIDE, edges.get("lerobot")
    for part in (*METHOD_SIDE, "harness", "models", "training"):
        assert "lerobot" not in edges.get(part, set()), part
