"""``ldmg cubes eval``: arrival rates of guidance methods on layouts, with Wilson 95% CIs.

Writes DIR/results.json (every setting, the checkpoints' hashes, per-cell counts, rates
and intervals) and DIR/table.md (the paper's Table I layout).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import torch
import tyro

from ldmg.benchmarks.cubetouch.data.protocol import get_protocol
from ldmg.benchmarks.cubetouch.evaluation.cell import CubeCell
from ldmg.benchmarks.cubetouch.evaluation.models import load_models
from ldmg.benchmarks.cubetouch.evaluation.rollout import (
    METHODS,
    STRATEGY_METHODS,
    EvalSettings,
    check_sampler,
    run_cell,
)
from ldmg.benchmarks.cubetouch.scorers.fitted import load_fitted_factory
from ldmg.benchmarks.cubetouch.scorers.latent.options import ScorerOptions, build_scorer_factory
from ldmg.benchmarks.cubetouch.scorers.oracle import OracleConfig, OracleScorerFactory
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.harness.cells import Cell, content_sha256, load_arrays, run_cells
from ldmg.harness.cli import (
    CliError,
    from_dict,
    option_value,
    parse_typed,
    read_config_arg,
    to_jsonable,
)
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import (
    environment_info,
    format_table,
    table_caption,
    write_results,
)
from ldmg.integrations.lerobot.eval_policy import is_lerobot_spec, resolved_spec

# ``--config`` files written before the executor flags moved into ExecutorOptions hold them
# at the top level.
EXECUTION_KEYS = ("executor", "workers", "address")


@dataclass(frozen=True)
class OracleOptions:
    """The oracle scorer (with --scorer oracle; --variant applies too)."""

    temperature: float = OracleConfig.temperature
    """px per unit of distance"""
    oracle_chunk: Literal["direct", "x0_hat"] = OracleConfig.chunk
    """score the chunk as if clean (direct) or the denoiser's estimate x0_hat"""
    oracle_clip: Literal["hard", "smooth", "straight_through"] = OracleConfig.clip

    def config(self, variant: str | None, n_action_steps: int | None) -> OracleConfig:
        return OracleConfig(
            variant=variant or OracleConfig.variant,
            temperature=self.temperature,
            chunk=self.oracle_chunk,
            clip=self.oracle_clip,
            n_action_steps=n_action_steps,
        )

    def __post_init__(self) -> None:
        self.config(None, None)  # validates temperature, chunk and clip


@dataclass(frozen=True)
class EvalCommand:
    """Evaluate guidance rules on layouts: arrival rates with Wilson 95% CIs. Writes
    OUT/results.json and OUT/table.md. --config FILE.json supplies any option (the shape
    of results.json's config["cli"]); flags given as well override it."""

    layout: Annotated[tuple[str, ...], tyro.conf.UseAppendAction]
    """a built-in layout or a layout JSON file; repeat for several"""
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path
    """output directory"""
    methods: str = "none,additive,perp_neg,ldmg"
    """comma-separated guidance rules: none, additive, perp_neg, ldmg, ..."""
    runs: int = 50
    """episodes per cell"""
    seed: int = 0
    policy: Path | None = None
    """policy checkpoint directory (default: the bundled one), or lerobot:DIR for a LeRobot
    DiffusionPolicy checkpoint (needs the lerobot extra)"""
    classifier: Path | None = None
    """classifier checkpoint directory (default: the bundled one)"""
    protocol: Literal["dynaguide", "ldmg"] = "ldmg"
    """the protocol whose evaluation choices apply (scale, negatives, contact timing, layout
    draws; see docs/cubes.md); the defaults shown with --protocol P --help are P's; the
    single flags override them"""
    settings: EvalSettings = field(default_factory=EvalSettings)
    scorer: ScorerOptions = field(default_factory=ScorerOptions)
    oracle: OracleOptions = field(default_factory=OracleOptions)
    diagnostics: bool = False
    """also save per-denoiser-call diagnostics to OUT/diagnostics.npz"""
    threads: int = 0
    """torch threads (0, the default: one; torch's own default, a thread per core, waits for
    its threads at every op and runs many times slower beside busy processes, issue 32; the
    counts do not depend on it)"""
    progress: bool = True
    """show progress bars"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""
    execution: ExecutorOptions = field(default_factory=ExecutorOptions)
    """where the cells run (--executor ray: the classifier scorer, without --diagnostics)"""

    def __post_init__(self) -> None:
        if isinstance(self.methods, str):
            methods = self.method_list
            bad = [m for m in methods if m not in METHODS]
            if bad or not methods:
                raise ValueError(f"methods: unknown {bad}; choose from {', '.join(METHODS)}")
            twice = sorted({m for m in methods if methods.count(m) > 1})
            if twice:
                raise ValueError(f"methods: {', '.join(twice)} given twice; list each once")
        if isinstance(self.runs, int) and self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if isinstance(self.threads, int) and self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")

    @property
    def method_list(self) -> list[str]:
        return [m.strip() for m in self.methods.split(",") if m.strip()]


PROG = "ldmg cubes eval"


def parse(argv: list[str], prog: str = PROG) -> EvalCommand:
    """``ldmg cubes eval``'s options from ``argv`` (and ``--config``). The protocol (a flag or the
    file's) picks the defaults of the settings it decides (scale, negatives, contact, layout
    draws); a file's or a flag's value overrides them."""
    data, path = read_config_arg(argv)
    data = dict(data)
    moved = {k: data.pop(k) for k in EXECUTION_KEYS if k in data}  # files written before
    if moved:  # the executor flags moved into ExecutorOptions
        data["execution"] = {**moved, **data.get("execution", {})}
    protocol = option_value(argv, "--protocol") or data.get("protocol", "ldmg")
    try:
        get_protocol(protocol)
    except (KeyError, ValueError):
        protocol = "ldmg"  # tyro names the bad choice
    base = EvalCommand(
        layout=tyro.MISSING,
        out=tyro.MISSING,
        settings=EvalSettings.for_protocol(protocol),
    )
    default = from_dict(base, data, f"--config {path}")
    return parse_typed(EvalCommand, argv, prog, default=default)


def run_eval(
    layouts: list[str | Layout],
    methods: list[str],
    runs: int,
    seed: int,
    settings: EvalSettings,
    policy: Any,
    classifier: Any,
    progress: bool = True,
    diagnostics: bool = False,
    scorer_factory: Any = None,
) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Run every (layout, method) cell in this process, keeping nothing on disk. Returns
    the cell dicts and flattened diagnostics keyed "layout/method/column"."""
    cells, diag = [], {}
    for lay in layouts:
        for m in methods:
            res = run_cell(
                policy,
                classifier,
                lay,
                m,
                runs,
                seed,
                settings,
                progress=progress,
                collect_diagnostics=diagnostics,
                scorer_factory=scorer_factory,
            )
            d = res.to_dict()
            cells.append(d)
            _show(d)
            if res.diagnostics:
                for k, v in res.diagnostics.items():
                    diag[f"{res.layout}/{m}/{k}"] = v
    return cells, diag


def _show(d: dict) -> None:
    rates = ", ".join(f"{k} {100 * v:.0f}%" for k, v in d["rates"].items())
    print(f"{d['layout']:>16s} {d['method']:>12s}: {rates}  ({d['wall_s']:.1f} s)", flush=True)


def _policy_spec(policy: Path | None) -> str | None:
    """A cell spec's "policy": the checkpoint directory made absolute (``lerobot:DIR``'s DIR
    for a LeRobot checkpoint), None for the shipped one. Loaded by a worker; never written
    to a results file (the cell's identity holds its sha256)."""
    if policy is None:
        return None
    if is_lerobot_spec(policy):
        return resolved_spec(policy)
    return str(policy.resolve())


def _sha(checkpoint: Any) -> str:
    if isinstance(checkpoint, dict) and isinstance(checkpoint.get("sha256"), str):
        return checkpoint["sha256"]
    return content_sha256(checkpoint)


def _check_lerobot(cmd: EvalCommand, methods: list[str]) -> None:
    """``--policy lerobot:DIR`` runs the guidance rules with the classifier scorer."""
    strategies = [m for m in methods if m in STRATEGY_METHODS]
    if strategies:
        raise CliError(
            f"--policy lerobot:DIR: runs the guidance rules only, not {', '.join(strategies)}"
        )
    if cmd.scorer.scorer != "classifier" and not cmd.scorer.fitted:
        raise CliError(
            "--policy lerobot:DIR: runs with --scorer classifier or a scorer fit by `ldmg fit`"
        )
    if cmd.diagnostics:
        raise CliError("--policy lerobot:DIR: --diagnostics are not recorded")


def eval_cells(
    cmd: EvalCommand, layouts: list[Layout], ckpts: dict, scorer_info: dict | None
) -> list[Cell]:
    """The (layout, method) cells of an evaluation, as typed specs (:class:`CubeCell`)."""
    shas = (("policy", _sha(ckpts.get("policy"))), ("classifier", _sha(ckpts.get("classifier"))))
    scorer = tuple(sorted((scorer_info or {}).items()))
    return [
        Cell(
            f"{lay.name}__{m}",
            CubeCell(
                layout=lay,
                method=m,
                runs=cmd.runs,
                seed=cmd.seed,
                settings=cmd.settings,
                policy=_policy_spec(cmd.policy),
                classifier=None if cmd.classifier is None else str(cmd.classifier.resolve()),
                checkpoints=shas,
                diagnostics=cmd.diagnostics,
                scorer=scorer,
                progress=cmd.progress and cmd.execution.executor == "local",
            ),
        )
        for lay in layouts
        for m in cmd.method_list
    ]


def _check_layout_names(names: list[str]) -> None:
    import re

    for name in names:
        if not re.fullmatch(r"[A-Za-z0-9_.=+-]+", name) or name.strip(".") == "":
            raise CliError(
                f"--layout: layout name {name!r} must be letters, digits and _.=+- only (it "
                "names the cell files)"
            )
    if len(set(names)) != len(names):
        raise CliError(f"--layout: two layouts share a name {names}; give each file its own name")


def run(cmd: EvalCommand) -> int:
    methods = cmd.method_list
    torch.set_num_threads(cmd.threads or 1)
    if not cmd.layout:
        raise CliError("--layout: give at least one layout (a built-in name or a JSON file)")
    layouts = [get_layout(lay) for lay in cmd.layout]
    names = [lay.name for lay in layouts]
    _check_layout_names(names)
    settings = cmd.settings
    ray = cmd.execution.executor == "ray"
    if ray and (cmd.scorer.scorer != "classifier" or cmd.diagnostics):
        raise CliError("--executor ray: runs the classifier scorer without --diagnostics only")
    if is_lerobot_spec(cmd.policy):
        _check_lerobot(cmd, methods)
    elif cmd.scorer.fitted:
        raise CliError(f"--scorer {cmd.scorer.scorer}: a fitted scorer needs --policy lerobot:DIR")
    policy, classifier, ckpts = load_models(cmd.policy, cmd.classifier)
    check_sampler(policy, settings)
    factory: Any = None
    if cmd.scorer.fitted:  # ``ldmg fit``: scores LeRobot's normalised chunk and conditioning
        factory = load_fitted_factory(cmd.scorer.scorer)
        try:
            factory.scorer.check_policy(policy.policy)
        except ValueError as err:
            raise CliError(f"--scorer {cmd.scorer.scorer}: {err}") from None
    elif is_lerobot_spec(cmd.policy):
        policy.check_classifier(classifier)
    if factory is None:
        factory = build_scorer_factory(cmd.scorer)  # None for --scorer classifier and oracle
    if cmd.scorer.scorer == "oracle":
        oracle = cmd.oracle.config(cmd.scorer.variant, settings.n_action_steps)
        factory = OracleScorerFactory(policy, oracle)
    scorer_info = factory.info if factory is not None else {"kind": "classifier"}
    config = {
        "command": "ldmg cubes eval",
        "layouts": [lay.to_dict() for lay in layouts],
        "methods": methods,
        "runs": cmd.runs,
        "seed": cmd.seed,
        "protocol": get_protocol(cmd.protocol).to_dict(),
        "settings": settings.to_dict(),
        "schedule": policy.config.schedule.to_dict(),
        "n_action_steps": settings.n_action_steps or policy.config.n_action_steps,
        "checkpoints": ckpts,
        "environment": environment_info(),
        "cli": to_jsonable(cmd, skip=("config",)),  # ldmg cubes eval --config reads this back
    }
    # Every finished cell is kept in OUT/cells/ (as Ray's path does), so an interrupted run
    # resumes; a cell file with another identity (layout content, checkpoints, settings) is
    # rerun.
    cells = eval_cells(cmd, layouts, ckpts, scorer_info)

    def local(spec: CubeCell) -> dict:
        return spec.run(models=(policy, classifier), scorer_factory=factory)

    with cmd.execution.open(max(1, cmd.threads)) as ex:
        done, _ = run_cells(
            cells, None if ray else local, cmd.out, executor=ex, on_done=lambda c, d: _show(d)
        )
    diag: dict[str, np.ndarray] = {}
    if cmd.diagnostics:
        for c in cells:
            for k, v in load_arrays(cmd.out, c.key).items():
                if k.startswith("diag/"):
                    diag[f"{c.spec.layout.name}/{c.spec.method}/{k[5:]}"] = v
    config["scorer"] = scorer_info
    cmd.out.mkdir(parents=True, exist_ok=True)
    write_results(cmd.out / "results.json", config, done)
    cells_d = done
    text = (
        f"{table_caption(names, cells_d)}\n\n{format_table(cells_d, names, methods)}\n\n"
        f"With Wilson 95% intervals:\n\n{format_table(cells_d, names, methods, True)}\n\n"
        f"{table_caption(names, cells_d, touching=True)} (DynaGuide's analysis)\n\n"
        f"{format_table(cells_d, names, methods, True, touching=True)}\n"
    )
    (cmd.out / "table.md").write_text(text)
    if diag:
        np.savez_compressed(cmd.out / "diagnostics.npz", **diag)
    print(text)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes eval``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
