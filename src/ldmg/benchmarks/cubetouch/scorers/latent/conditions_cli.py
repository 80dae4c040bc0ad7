"""``ldmg cubes conditions``: outcome frames ("guidance images") of a layout, for the latent scorer.

Runs the scripted expert on jittered instances of ``--layout`` toward each ``--outcome``
and keeps the frames in which a demo touched that cube (see
:mod:`ldmg.benchmarks.cubetouch.scorers.latent.conditions`).
Writes them (as states) to ``--out``; with ``--phi``/``--encoder`` also prints the mean
squared latent distances between the outcomes' frames, the scale ``--sigma`` acts on.

    ldmg cubes conditions --layout cube_blockade --n 20 --phi image --png blockade.png
    ldmg cubes eval --scorer latent --conditions runs/conditions/cube_blockade.json ...
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES
from ldmg.harness.cli import CliError, parse_with_config


@dataclass(frozen=True)
class ConditionsCommand:
    """Outcome frames ("guidance images") of a layout for the latent scorer, written as
    states to --out; with --phi/--encoder also the mean squared latent distances between the
    outcomes' frames. --config FILE.json supplies any option; flags given as well override it."""

    layout: Annotated[str, tyro.conf.arg(metavar="NAME_OR_FILE")]
    """a built-in layout or a layout JSON file"""
    outcome: Annotated[
        tuple[Literal["blue", "red", "green", "yellow"], ...], tyro.conf.UseAppendAction
    ] = ()
    """a cube whose touch frames to collect (repeat; default all four)"""
    n: int = 20
    """frames per outcome"""
    seed: int = 0
    tries: int = 10
    """expert draws per instance"""
    out: Path | None = None
    """JSON file (default runs/conditions/LAYOUT.json)"""
    png: Path | None = None
    """also draw the frames"""
    phi: Literal["image", "state"] | None = None
    """embed with a shipped encoder"""
    encoder: Path | None = None
    """embed with this encoder"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.n, int) and self.n < 1:
            raise ValueError(f"n must be >= 1, got {self.n}")
        if isinstance(self.tries, int) and self.tries < 1:
            raise ValueError(f"tries must be >= 1, got {self.tries}")


PROG = "ldmg cubes conditions"


def parse(argv: list[str], prog: str = PROG) -> ConditionsCommand:
    """``ldmg cubes conditions``' options from ``argv`` (and ``--config``)."""
    return parse_with_config(ConditionsCommand, argv, prog, base=ConditionsCommand(tyro.MISSING))


def draw_frames(conditions, path: Path, size: int = 96, columns: int = 10) -> None:
    """One row of frames per outcome (at most ``columns`` each)."""
    from PIL import Image

    from ldmg.benchmarks.cubetouch.sim.render import render_state

    rows = conditions.outcomes
    sheet = Image.new("RGB", (columns * (size + 2), len(rows) * (size + 2)), (128, 128, 128))
    for r, c in enumerate(rows):
        st = conditions.states[c]
        for j in range(min(columns, len(st["agent_pos"]))):
            img = render_state(st["agent_pos"][j], st["cube_pos"][j], st["cube_angle"][j], size)
            sheet.paste(Image.fromarray(img), (j * (size + 2) + 1, r * (size + 2) + 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)


def run(args: ConditionsCommand) -> int:
    from ldmg.benchmarks.cubetouch.scorers.latent.conditions import build_conditions, distance_table
    from ldmg.benchmarks.cubetouch.sim.layouts import get_layout

    layout = get_layout(args.layout)
    try:
        cs = build_conditions(
            layout, list(args.outcome) or CUBE_NAMES, n=args.n, seed=args.seed, tries=args.tries
        )
    except RuntimeError as err:  # the expert found too few frames
        raise CliError(str(err)) from None
    out = args.out or Path("runs/conditions") / f"{layout.name}.json"
    cs.save(out)
    for c in cs.outcomes:
        st = cs.stats[c]
        steps = np.asarray(cs.steps[c])
        print(
            f"{c:>6s}: {st['kept']} frames from {st['tried']} demos "
            f"(contact at step {steps.min()}..{steps.max()})"
        )
    print(f"wrote {out}")
    if args.png:
        draw_frames(cs, args.png)
        print(f"wrote {args.png}")
    if args.phi or args.encoder:
        from ldmg.benchmarks.cubetouch.scorers.latent.io import default_encoder_path, load_encoder

        enc = load_encoder(args.encoder or default_encoder_path(args.phi or "image"))
        table = distance_table(cs.embed(enc))
        names = list(table)
        print(f"mean squared latent distance ({enc.config.phi} phi; diagonal: within outcome)")
        print("        " + "".join(f"{n:>9s}" for n in names))
        for a in names:
            print(f"{a:>7s} " + "".join(f"{table[a][b]:9.4f}" for b in names))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes conditions``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
