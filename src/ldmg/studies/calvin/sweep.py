"""``ldmg study calvin-sweep``: the guidance-scale sweep (and an alpha diagnostic) on
the
CALVIN task, one seed, with the shipped models.

For every scale s in ``--scales`` (other than 1) it runs ``ldmg calvin eval --scale s
--seeds SEED --out OUT/scale_s`` and for every alpha in ``--alphas`` ``--alpha a --out
OUT/alpha_a`` (resumable cells, as eval); s = 1, alpha = 1 is read from ``--baseline``
(Table II's study). It writes ``OUT/table.md``: per method and setting, Move-Door /
Switch-On / Button-On % of the seed's runs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from ldmg.harness.cli import legacy_argv, parse_typed
from ldmg.harness.results import method_label

__all__ = ["SweepConfig", "format_sweep", "main", "parse", "run_sweep"]

RULES = ("positive", "additive", "perp_neg", "ldmg", "ldmg_inflow")


@dataclass(frozen=True)
class SweepConfig:
    """The scale sweep and the alpha diagnostic (see the module doc)."""

    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results/calvin_sweep")
    """the sweep's directory"""
    baseline: Path = Path("results/calvin")
    """Table II's study (s = 1, alpha = 1)"""
    scales: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    """guidance scales, comma-separated"""
    alphas: tuple[float, ...] = (0.25, 0.5)
    """alphas at s = 1, comma-separated (a diagnostic)"""
    methods: tuple[str, ...] = RULES
    """methods, comma-separated"""
    seed: int = 0
    runs: int = 50

    def __post_init__(self) -> None:
        if not self.scales or any(not 0 <= s < 1e6 for s in self.scales):
            raise ValueError(f"scales must be one or more numbers in [0, 1e6), got {self.scales}")
        if any(not 0 < a < 1e6 for a in self.alphas):
            raise ValueError(f"alphas must be numbers in (0, 1e6), got {self.alphas}")


def _cells(study: Path, seed: int) -> list[dict]:
    path = Path(study) / "results.json"
    if not path.is_file():
        return []
    return [c for c in json.loads(path.read_text())["cells"] if c["seed"] == seed]


def run_sweep(cfg: SweepConfig) -> dict[str, list[dict]]:
    """{setting name: that setting's cells of cfg.seed}."""
    from ldmg.benchmarks.calvin.evaluation.evaluate import EvalConfig, run_eval

    settings: dict[str, list[dict]] = {}

    def cells_at(sub: str, **overrides: float) -> list[dict]:
        out = Path(cfg.out) / sub
        run_eval(
            EvalConfig(
                methods=cfg.methods,
                runs=cfg.runs,
                seeds=(cfg.seed,),
                out=out,
                figure=False,
                **overrides,
            )
        )
        return _cells(out, cfg.seed)

    for s in cfg.scales:
        name = f"s={s:g}, alpha=1"
        if s == 1.0:
            settings[name] = _cells(cfg.baseline, cfg.seed)
        else:
            settings[name] = cells_at(f"scale_{s:g}", scale=s)
    for a in cfg.alphas:
        settings[f"s=1, alpha={a:g}"] = cells_at(f"alpha_{a:g}", alpha=a)
    return settings


def format_sweep(settings: dict[str, list[dict]], methods: tuple[str, ...]) -> str:
    cols = list(settings)
    lines = [
        "Move-Door / Switch-On / Button-On (% of the seed's runs) per setting.",
        "",
        "| Method | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for m in methods:
        row = []
        for c in cols:
            cell = next((x for x in settings[c] if x["method"] == m), None)
            if cell is None:
                row.append("–")
                continue
            k, n = cell["counts"], cell["runs"]
            door = k.get("move_slider_left", 0) + k.get("move_slider_right", 0)
            sw, bu = k.get("turn_on_lightbulb", 0), k.get("turn_on_led", 0)
            row.append(f"{100 * door / n:.0f} / {100 * sw / n:.0f} / {100 * bu / n:.0f}")
        lines.append(f"| {method_label(m)} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


PROG = "ldmg study calvin-sweep"


def parse(argv: list[str], prog: str = PROG) -> SweepConfig:
    argv = legacy_argv(argv, {}, ("--scales", "--alphas", "--methods"))
    return parse_typed(SweepConfig, argv, prog)


def run(cfg: SweepConfig) -> int:
    settings = run_sweep(cfg)
    methods = ("none", *cfg.methods)
    base = [c for c in _cells(cfg.baseline, cfg.seed) if c["method"] == "none"]
    for cells in settings.values():
        cells.extend(base)
    text = format_sweep(settings, methods)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    (Path(cfg.out) / "table.md").write_text(text)
    print(text)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study calvin-sweep``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
