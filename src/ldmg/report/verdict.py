"""The verdict, computed from the results files: one row per reading (a protocol, a scorer, a
scale, a base policy, a layout), its leading rule and margin, and whether the paper's ordering
(LDMG > Perp-Neg > Additive on the target's rate) holds there."""

from __future__ import annotations

import dataclasses
import statistics
from pathlib import Path
from typing import Any

from ldmg.report.tables import NOT_RECORDED, label, load, pct, wilson, with_ci

# The files read as readings, in the order of the verdict table.
EVAL_FILES = [
    "results/results.json",
    "results/table1_200/ldmg/results.json",
    "results/table1_200/ldmg_s28k/results.json",
    "results/table1_200/ldmg_s28k_seed1/results.json",
    "results/table1_200/ldmg_s28k_seed1_m1/results.json",
    "results/table1_200/flow_s16k_seed1_m1/results.json",
    "results/table1_5000/ldmg_s28k_seed1/results.json",
    "results/table1_5000/ldmg_s28k_seed1_s0.5_cube_blockade/results.json",
    "results/table1_5000/ldmg_s28k_seed1_s0.5_diagonal/results.json",
    "results/scale_sweep_s28k_seed1/s0.25/results.json",
    "results/scale_sweep_s28k_seed1/s0.75/results.json",
    "results/table1_200/dynaguide/results.json",
    "results/table1_200/dynaguide_calibrated/results.json",
    "results/table1_200/dynaguide_s28k_seed1/results.json",
    "results/table1_200/dynaguide_s28k_seed1_calibrated/results.json",
    "results/table1_5000/dynaguide_s28k_seed1/results.json",
]
ABLATION_FILES = [
    "results/ablation_s28k_seed1/ablation/results.json",
    "results/ablation/results.json",
]
LATENT_FILE = "results/latent/results.json"
ORACLE_FILES = [
    "results/oracle_table/results.json",
    "results/oracle_table_t20/results.json",
    "results/oracle_table_t30/results.json",
    "results/oracle_table_t50/results.json",
    "results/oracle_table_ddim/results.json",
]
CALVIN_FILES = ["results/calvin/results.json", "results/calvin_image/results.json"]
LEROBOT_FILE = "results/lerobot/results.json"
PAPER_ORDER = ("ldmg", "perp_neg", "additive")


@dataclasses.dataclass(frozen=True)
class Reading:
    """One reading: the target's rate per rule (rate, lo, hi, runs) under one setting."""

    source: str
    protocol: str
    scorer: str
    scale: str
    policy: str
    layout: str
    rules: dict[str, tuple[float, float, float, int]]

    @property
    def learned(self) -> bool:
        return not self.scorer.startswith("oracle")

    def guided(self) -> list[tuple[str, tuple[float, float, float, int]]]:
        """The guided rules, best first (ties in table order)."""
        from ldmg.report.tables import method_key

        items = [(m, v) for m, v in self.rules.items() if m != "none"]
        return sorted(items, key=lambda mv: (-mv[1][0], method_key(mv[0])))

    def ordering(self) -> str:
        """Whether LDMG > Perp-Neg > Additive holds here."""
        if not all(m in self.rules for m in PAPER_ORDER):
            missing = ", ".join(label(m) for m in PAPER_ORDER if m not in self.rules)
            return f"n/a ({missing} not run)"
        a, b, c = (self.rules[m] for m in PAPER_ORDER)
        if not (a[0] > b[0] > c[0]):
            return "no"
        return "yes, separated" if a[1] > b[2] and b[1] > c[2] else "yes, within intervals"


def _short_sha(sha: str | None) -> str:
    return sha[:8] if sha else NOT_RECORDED


def policy_names(root: Path) -> dict[str, str]:
    """sha256 -> a name for it, from the paths the files record (a run name beats the
    package path, which several policies have held)."""
    names: dict[str, str] = {}
    for rel in [*EVAL_FILES, *ABLATION_FILES, LATENT_FILE]:
        ck = load(root, rel).get("config", {}).get("checkpoints", {}).get("policy") or {}
        path, sha = str(ck.get("path") or ""), ck.get("sha256")
        if not sha:
            continue
        if "/runs/" in f"/{path}":
            names[sha] = path.split("runs/", 1)[1].split("/")[0]
        else:
            names.setdefault(sha, "shipped at the time")
    return names


def _policy(names: dict[str, str], sha: str | None) -> str:
    if not sha:
        return NOT_RECORDED
    return f"{names.get(sha, '?')} ({_short_sha(sha)})"


def _scale(cell: dict[str, Any], config: dict[str, Any]) -> str:
    for src in (cell.get("settings"), (cell.get("spec") or {}).get("settings"), cell):
        if isinstance(src, dict) and isinstance(src.get("scale"), int | float):
            return f"{src['scale']:g}"
    s = (config.get("settings") or {}).get("scale", config.get("scale"))
    return f"{s:g}" if isinstance(s, int | float) else NOT_RECORDED


def _protocol(config: dict[str, Any]) -> str:
    p = config.get("protocol")
    if isinstance(p, dict) and p.get("name"):
        return str(p["name"])
    return str((config.get("cli") or {}).get("protocol") or NOT_RECORDED)


def _cell_value(c: dict[str, Any]) -> tuple[float, float, float, int]:
    t = c["target"]
    lo, hi = c["ci95"][t]
    return (c["rates"][t], lo, hi, c["runs"])


def _group(cells: list[dict[str, Any]], key: Any) -> dict[Any, dict[str, dict[str, Any]]]:
    out: dict[Any, dict[str, dict[str, Any]]] = {}
    for c in cells:
        out.setdefault(key(c), {})[c["method"]] = c
    return out


def readings(root: Path) -> list[Reading]:
    """Every reading the files hold, in the verdict table's order."""
    names = policy_names(root)
    out: list[Reading] = []
    for rel in EVAL_FILES:
        data = load(root, rel)
        cfg = data["config"]
        cks = cfg.get("checkpoints", {})
        kind = (cfg.get("scorer") or {}).get("kind", "classifier")
        scorer = f"{kind} ({_short_sha((cks.get('classifier') or {}).get('sha256'))})"
        for lay, by in _group(data["cells"], lambda c: c["layout"]).items():
            first = next(iter(by.values()))
            out.append(
                Reading(
                    rel,
                    _protocol(cfg),
                    scorer,
                    _scale(first, cfg),
                    _policy(names, (cks.get("policy") or {}).get("sha256")),
                    lay,
                    {m: _cell_value(c) for m, c in by.items()},
                )
            )
    for rel in ABLATION_FILES:
        data = load(root, rel)
        cfg = data["config"]
        cks = cfg.get("checkpoints", {})
        groups = _group(data["cells"], lambda c: (c["config"], c["layout"]))
        for (conf, lay), by in groups.items():
            first = next(iter(by.values()))
            sha = first.get("classifier_sha256")
            out.append(
                Reading(
                    f"{rel} [{conf}]",
                    _protocol(cfg),
                    f"classifier ({_short_sha(sha)})",
                    _scale(first, cfg),
                    _policy(names, (cks.get("policy") or {}).get("sha256")),
                    lay,
                    {m: _cell_value(c) for m, c in by.items()},
                )
            )
    data = load(root, LATENT_FILE)
    cfg = data["config"]
    main = [c for c in data["cells"] if c.get("part") == "main"]
    for (mode, lay), by in _group(main, lambda c: (c["mode"], c["layout"])).items():
        first = next(iter(by.values()))
        scorer = "classifier" if mode == "classifier" else f"latent {mode}, sigma {first['sigma']}"
        out.append(
            Reading(
                f"{LATENT_FILE} [{mode}]",
                _protocol(cfg),
                scorer,
                _scale(first, cfg),
                _policy(names, (cfg.get("checkpoints", {}).get("policy") or {}).get("sha256")),
                lay,
                {m: _cell_value(c) for m, c in by.items()},
            )
        )
    for rel in ORACLE_FILES:
        data = load(root, rel)
        cfg = data["config"]
        for lay, by in _group(data["cells"], lambda c: c["layout"]).items():
            first = next(iter(by.values()))
            sc = first.get("scorer") or {}
            subs = ((first.get("spec") or {}).get("settings") or {}).get("substeps")
            loop = ", plain DDIM" if subs == 1 else ""
            out.append(
                Reading(
                    rel,
                    _protocol(cfg),
                    f"oracle, T = {sc.get('temperature', '?'):g}{loop}",
                    _scale(first, cfg),
                    "shipped at the time",
                    lay,
                    {m: _cell_value(c) for m, c in by.items()},
                )
            )
    for rel in CALVIN_FILES:
        data = load(root, rel)
        cfg = data["config"]
        pooled: dict[str, list[int]] = {}
        for c in data["cells"]:
            k = c["counts"].get("move_slider_left", 0) + c["counts"].get("move_slider_right", 0)
            acc = pooled.setdefault(c["method"], [0, 0])
            acc[0] += k
            acc[1] += c["runs"]
        rules = {}
        for m, (k, n) in pooled.items():
            lo, hi = wilson(k, n)
            rules[m] = (k / n, lo, hi, n)
        out.append(
            Reading(
                rel,
                "CALVIN (this project's rebuild)",
                f"latent dynamics, {cfg.get('phi') or 'state'} phi",
                f"{cfg.get('scale', 1.0):g}",
                "CALVIN policy (sha256 not recorded)",
                "fixed start (Move-Door, seeds pooled)",
                rules,
            )
        )
    data = load(root, LEROBOT_FILE)
    for group in sorted(data):
        block = data[group]
        pol: dict[str, Any] = next(
            (c["policy"] for c in block["configs"] if isinstance(c.get("policy"), dict)), {}
        )
        sha = pol.get("sha256")
        pname = "LeRobot DiffusionPolicy" if pol.get("kind") == "lerobot" else None
        policy = f"{pname} ({_short_sha(sha)})" if pname else _policy(names, sha)
        clf = next((c.get("classifier_sha256") for c in block["configs"]), None)
        for lay, by in _group(block["cells"], lambda c: c["layout"]).items():
            first = next(iter(by.values()))
            out.append(
                Reading(
                    f"{LEROBOT_FILE} [{group}]",
                    "ldmg",
                    f"classifier ({_short_sha(clf)})",
                    _scale(first, block["configs"][0]),
                    policy,
                    lay,
                    {m: _cell_value(c) for m, c in by.items()},
                )
            )
    seen: set[Any] = set()
    unique = []
    for r in out:  # a file that copies another's cells (the same runs) is read once
        key = (r.layout, tuple(sorted(r.rules.items())))
        if key not in seen and len(r.guided()) >= 2:
            seen.add(key)
            unique.append(r)
    return unique


def table(rs: list[Reading]) -> list[str]:
    """The verdict table."""
    lines = [
        "| protocol | scorer | s | base policy | layout | runs | leader | margin over the"
        " runner-up | LDMG > Perp-Neg > Additive? | source |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rs:
        g = r.guided()
        (m1, v1), (m2, v2) = g[0], g[1]
        d = 1 if v1[3] >= 1000 else 0
        sep = "separated" if v1[1] > v2[2] else "overlapping"
        lines.append(
            f"| {r.protocol} | {r.scorer} | {r.scale} | {r.policy} | {r.layout} | {v1[3]:,} | "
            f"{label(m1)} {with_ci(v1[0], v1[1:3], d)} | "
            f"+{pct(v1[0] - v2[0], d)} over {label(m2)} {with_ci(v2[0], v2[1:3], d)} ({sep}) | "
            f"{r.ordering()} | `{r.source}` |"
        )
    return lines


def _blocked(r: Reading) -> bool:
    return r.layout == "cube_blockade"


def summary(rs: list[Reading]) -> list[str]:
    """At most five sentences, every number counted from the readings."""
    full = [r for r in rs if all(m in r.rules for m in PAPER_ORDER)]
    holds = [r for r in full if r.ordering().startswith("yes")]
    sep = [r for r in holds if r.ordering() == "yes, separated"]
    learned = [r for r in full if r.learned]
    learned_holds = [r for r in learned if r in holds]
    oracle = [r for r in full if not r.learned]
    oracle_holds = [r for r in oracle if r in holds]
    blocked = [r for r in rs if _blocked(r) and "ldmg" in r.rules and "additive" in r.rules]
    trails = [r for r in blocked if r.rules["ldmg"][0] < r.rules["additive"][0]]
    gaps = [100 * (r.rules["additive"][0] - r.rules["ldmg"][0]) for r in trails]
    leaders: dict[str, int] = {}
    for r in rs:
        leaders[r.guided()[0][0]] = leaders.get(r.guided()[0][0], 0) + 1
    lead_text = ", ".join(
        f"{label(m)} in {n}" for m, n in sorted(leaders.items(), key=lambda kv: (-kv[1], kv[0]))
    )
    t5 = {r.layout: r for r in rs if r.source == "results/table1_5000/ldmg_s28k_seed1/results.json"}
    cb, dg = t5["cube_blockade"], t5["diagonal"]

    def ra(r: Reading, m: str) -> str:
        return with_ci(r.rules[m][0], r.rules[m][1:3], 1)

    return [
        f"Of the {len(full)} readings that ran all three rules, the paper's ordering "
        f"(LDMG > Perp-Neg > Additive on the target's rate) holds in {len(holds)}, "
        f"{len(sep)} of them with every pair's intervals apart.",
        f"With learned scorers it holds in {len(learned_holds)} of {len(learned)} readings, "
        f"with the oracle's exact geometry in {len(oracle_holds)} of {len(oracle)}.",
        f"Where an obstacle blocks the way (Cube Blockade), full LDMG trails Additive in "
        f"{len(trails)} of {len(blocked)} readings, by a median of "
        f"{statistics.median(gaps):.0f} points."
        if gaps
        else "",
        f"The leading rule over all {len(rs)} readings: {lead_text}.",
        f"At 5,000 runs per cell with the paper's settings, LDMG reaches the target in "
        f"{ra(cb, 'ldmg')}% on Cube Blockade against Additive's {ra(cb, 'additive')}%, and "
        f"{ra(dg, 'ldmg')}% on Diagonal against {ra(dg, 'additive')}%.",
    ]
