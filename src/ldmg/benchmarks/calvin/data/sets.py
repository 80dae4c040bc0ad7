"""``ldmg calvin sets``: the guidance sets (phi of the last frames of scripted demos: 10
door-open, 10 door-close, 10 switch-on, 10 button-on; see
:func:`ldmg.benchmarks.calvin.evaluation.rollout.build_guidance_sets`) into a JSON file. With ``--encoder DIR``
the same demos' last frames are rendered and encoded by that image phi
(:func:`ldmg.benchmarks.calvin.evaluation.rollout.build_image_guidance_sets`)."""

from __future__ import annotations

from typing import ClassVar

import json
import time
from dataclasses import dataclass
from pathlib import Path

from ldmg.harness.cli import parse_typed

__all__ = ["SetsConfig", "main", "parse"]


@dataclass(frozen=True)
class SetsConfig:
    """Build the CALVIN guidance sets from scripted demonstrations (deterministic per seed)."""

    OUTPUTS: ClassVar[dict[str, str]] = {"out": "file"}  # checked before any work
    out: Path = Path("runs/calvin/guidance_sets.json")
    """the JSON file to write"""
    n: int = 10
    """demonstrations per set"""
    seed: int = 1000
    """seed of the demos' starts and action noise"""
    encoder: Path | None = None
    """an image phi checkpoint (``ldmg calvin train encoder``): the sets are its latents of
    the demos' rendered last frames (None: the scene-state phi)"""

    def __post_init__(self) -> None:
        if not 1 <= self.n <= 1000:
            raise ValueError(f"n must be in [1, 1000], got {self.n}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")


PROG = "ldmg calvin sets"


def parse(argv: list[str], prog: str = PROG) -> SetsConfig:
    return parse_typed(SetsConfig, argv, prog)


def run(cfg: SetsConfig) -> int:
    from ldmg.benchmarks.calvin.evaluation.rollout import build_guidance_sets, build_image_guidance_sets

    c0 = time.process_time()
    command = f"ldmg calvin sets --n {cfg.n} --seed {cfg.seed}"
    if cfg.encoder is not None:
        from ldmg.benchmarks.calvin.models.image_phi import load_encoder

        data = build_image_guidance_sets(load_encoder(cfg.encoder), cfg.n, cfg.seed)
        command += f" --encoder {cfg.encoder}"
    else:
        data = build_guidance_sets(cfg.n, cfg.seed)
    data["cpu_s"] = round(time.process_time() - c0, 2)
    data["command"] = command
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    Path(cfg.out).write_text(json.dumps(data, indent=1) + "\n")
    print(f"{cfg.out}: {', '.join(f'{k} {len(v)}' for k, v in data['phi'].items())}")
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg calvin sets``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
