"""Reading results files and writing their tables (standard library only).

A results file is ``{"config": {...}, "cells": [...]}`` as the harness writes it; a cell has
``layout``, ``method``, ``runs``, ``target``, ``avoid``, ``counts``, ``rates`` and ``ci95``
(Wilson 95%), and, when recorded, ``environment`` (machine, threads, date) and ``spec``.
Nothing here imports a benchmark: the report reads files only.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

NOT_RECORDED = "not recorded"

METHOD_LABELS = {
    "none": "No guidance",
    "positive": "Positive only",
    "additive": "Additive",
    "perp_neg": "Perp-Neg",
    "ldmg": "LDMG",
    "ldmg_inflow": "LDMG (inflow only)",
    "dng": "DNG",
    "itps": "ITPS",
    "best_of_n": "Best-of-N",
}
METHOD_ORDER = list(METHOD_LABELS)

# The commands as results files recorded them (before the command tree) -> today's command.
COMMANDS = {
    "ldmg eval": "ldmg cubes eval",
    "ldmg reproduce": "ldmg cubes reproduce",
    "ldmg reproduce --ablation": "ldmg cubes reproduce --ablation",
    "python -m ldmg.cubes.sensitivity.sweep": "ldmg study sensitivity",
    "python -m ldmg.cubes.sensitivity.oracle_table": "ldmg study oracle-table",
    "python -m ldmg.cubes.sensitivity.angles": "ldmg study angles",
    "python -m ldmg.cubes.sensitivity.scale": "ldmg study scale",
    "python -m ldmg.latent.study": "ldmg study latent",
}


def load(root: Path, rel: str) -> dict[str, Any]:
    """The results file ``root/rel``."""
    return json.loads((root / rel).read_text())


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson's 95% interval of ``k`` successes in ``n`` (for pooled cells)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def pct(x: float, decimals: int) -> str:
    """``x`` (a fraction) as a percentage with ``decimals`` decimals, halves rounded up as
    the harness's tables do (``ldmg.harness.stats.pct``: 50.5 -> "51")."""
    scale = 10**decimals
    return f"{math.floor(100.0 * x * scale + 0.5 + 1e-9) / scale:.{decimals}f}"


def decimals_for(runs: int) -> int:
    """One decimal from 1,000 runs per cell on, none below (the intervals' width)."""
    return 1 if runs >= 1000 else 0


def with_ci(rate: float, ci: Sequence[float], d: int) -> str:
    """``rate [lo, hi]`` in percent."""
    return f"{pct(rate, d)} [{pct(ci[0], d)}, {pct(ci[1], d)}]"


def label(method: str) -> str:
    """A method's name in tables."""
    return METHOD_LABELS.get(method, method)


def method_key(method: str) -> tuple[int, str]:
    """Table order of the methods."""
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def layouts_of(cells: Iterable[dict[str, Any]]) -> list[str]:
    """The layouts of ``cells`` in order of appearance."""
    out: list[str] = []
    for c in cells:
        if c["layout"] not in out:
            out.append(c["layout"])
    return out


def outcomes_of(cell: dict[str, Any]) -> list[str]:
    """The target, then the avoided outcomes, then the rest of the counts, then none."""
    names = [cell["target"], *cell.get("avoid", [])]
    names += [k for k in cell["counts"] if k not in names and k != "none"]
    return [*names, "none"] if "none" in cell["counts"] else names


def title(name: str) -> str:
    """``cube_blockade`` -> ``Cube Blockade``."""
    return name.replace("_", " ").title()


def outcome_table(
    cells: list[dict[str, Any]],
    row: Callable[[dict[str, Any]], str] = lambda c: label(c["method"]),
    *,
    ci_all: bool = False,
) -> list[str]:
    """A Table-I-style table: one row per ``row(cell)``, a column per outcome, each entry
    the layouts' rates joined by `` / `` (the target's, or every one with ``ci_all``, with its
    Wilson 95% interval)."""
    if not cells:
        return ["(no cells)"]
    lays = layouts_of(cells)
    outs = outcomes_of(cells[0])
    d = decimals_for(min(c["runs"] for c in cells))
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    for c in cells:
        rows.setdefault(row(c), {})[c["layout"]] = c
    head = [f"{title(o)}%" + (" ↑" if i == 0 else "") for i, o in enumerate(outs)]
    lines = [
        f"Rates in % per layout ({' / '.join(title(x) for x in lays)}), "
        f"{_runs_text(cells)} per cell; Wilson 95% intervals in brackets.",
        "",
        "| | " + " | ".join(head) + " |",
        "|---" * (len(outs) + 1) + "|",
    ]
    for name, by_layout in rows.items():
        entries = []
        for i, o in enumerate(outs):
            vals = []
            for lay in lays:
                cell = by_layout.get(lay)
                if cell is None:
                    vals.append("–")
                elif i == 0 or ci_all:
                    vals.append(with_ci(cell["rates"].get(o, 0.0), cell["ci95"].get(o, (0, 0)), d))
                else:
                    vals.append(pct(cell["rates"].get(o, 0.0), d))
            entries.append(" / ".join(vals))
        lines.append(f"| {name} | " + " | ".join(entries) + " |")
    return lines


def _runs_text(cells: list[dict[str, Any]]) -> str:
    runs = sorted({c["runs"] for c in cells})
    if len(runs) == 1:
        return f"{runs[0]:,} runs"
    return f"{runs[0]:,} to {runs[-1]:,} runs"


def sorted_cells(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``cells`` in table order (method order, then as recorded)."""
    return sorted(cells, key=lambda c: method_key(c["method"]))


# --- provenance -------------------------------------------------------------------------------

_MACHINE_PATH = re.compile(r"(/work|/root|/tmp|/home)/[^\s\"',]*?/(?=(src|results|runs|data)/)")


def portable(text: str) -> str:
    """``text`` without a checkout's machine path (``/work/x/src/...`` -> ``src/...``)."""
    text = _MACHINE_PATH.sub("", text)
    return re.sub(r"(/work|/root|/tmp|/home)/[^\s\"',]*/", "", text)


def command_of(config: dict[str, Any]) -> str:
    """Today's command for the file's recorded one, as Markdown."""
    rec = config.get("command")
    if not rec:
        return NOT_RECORDED
    now = COMMANDS.get(rec)
    return f"`{now}` (recorded as “{rec}”)" if now else f"“{rec}” (recorded)"


def checkpoints_of(data: dict[str, Any]) -> list[tuple[str, str]]:
    """(name, sha256) of every checkpoint the file records, sorted by name."""
    config = data.get("config", {})
    out: dict[str, str] = {}
    for name, ck in (config.get("checkpoints") or {}).items():
        if isinstance(ck, dict) and ck.get("sha256"):
            out[name] = ck["sha256"]
    for cfg in data.get("configs", []) if isinstance(data.get("configs"), list) else []:
        pol = cfg.get("policy")
        if isinstance(pol, dict) and pol.get("sha256"):
            out.setdefault("policy", pol["sha256"])
        if cfg.get("classifier_sha256"):
            out.setdefault("classifier", cfg["classifier_sha256"])
    for c in data.get("cells", []):
        if c.get("classifier_sha256") and "classifier" not in out:
            out["classifier"] = c["classifier_sha256"]
    return sorted(out.items())


def environments_of(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The cells' environment records, else the file's (one), else none."""
    envs = [c["environment"] for c in data.get("cells", []) if c.get("environment")]
    if envs:
        return envs
    env = data.get("config", {}).get("environment")
    if env:
        return [env]
    return [c["environment"] for c in data.get("configs", []) if c.get("environment")]


def machine_of(envs: list[dict[str, Any]]) -> str:
    """The machines the records name (cpu, its capability, torch threads)."""
    seen = []
    for e in envs:
        cpu = e.get("cpu") or f"{e.get('machine', '?')} (cpu model {NOT_RECORDED})"
        cap = f", {e['cpu_capability']}" if e.get("cpu_capability") else ""
        s = f"{cpu}{cap}; torch {e.get('torch', '?')}, {e.get('torch_threads', '?')} thread(s)"
        if s not in seen:
            seen.append(s)
    return "; ".join(seen) if seen else NOT_RECORDED


def dates_of(data: dict[str, Any]) -> str:
    """The date range of the cell records, or the file's own date, or not recorded."""
    cells = [c["environment"]["date_utc"] for c in data.get("cells", []) if c.get("environment")]
    if cells:
        lo, hi = min(cells), max(cells)
        return f"{_date(lo)} to {_date(hi)} (cell records)" if lo != hi else _date(lo)
    env = data.get("config", {}).get("environment") or {}
    if env.get("date_utc"):
        return f"{_date(env['date_utc'])} (the file's; the cells carry no date)"
    dates = [c["environment"]["date_utc"] for c in data.get("configs", []) if c.get("environment")]
    return ", ".join(_date(x) for x in sorted(dates)) if dates else NOT_RECORDED


def _date(iso: str) -> str:
    return iso.replace("T", " ").replace("Z", " UTC")


def wall_of(data: dict[str, Any]) -> str:
    """The summed cell wall time, where the cells record one."""
    walls = [c["wall_s"] for c in data.get("cells", []) if isinstance(c.get("wall_s"), int | float)]
    return f"{sum(walls):,.0f} s over {len(walls)} cells" if walls else NOT_RECORDED


def provenance(rel: str, data: dict[str, Any]) -> list[str]:
    """The lines that say where a table comes from."""
    cks = checkpoints_of(data)
    ck = ", ".join(f"{n} `{s}`" for n, s in cks) if cks else NOT_RECORDED
    lines = [
        f"- **File**: `{rel}`",
        f"- **Command**: {command_of(data.get('config', {}))}",
        f"- **Checkpoints (sha256)**: {ck}",
        f"- **Machine**: {machine_of(environments_of(data))}",
        f"- **Date**: {dates_of(data)}",
        f"- **Cell time**: {wall_of(data)}",
    ]
    cli = data.get("config", {}).get("cli")
    if cli:
        text = portable(json.dumps(cli, indent=1, sort_keys=True))
        lines += ["", '??? note "Recorded options"', "", "    ```json"]
        lines += [f"    {x}" for x in text.splitlines()]
        lines += ["    ```"]
    return lines
