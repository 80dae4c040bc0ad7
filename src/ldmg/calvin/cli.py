"""``ldmg calvin SUBCOMMAND``: the CALVIN benchmark's commands (``collect``, ``train``,
``frames``, ``sets``, ``eval``, ``reproduce``)."""

from __future__ import annotations

import sys
from typing import Any

from ldmg.harness.cli import USER_ERRORS, CliError, error_line

__all__ = ["FAILED", "SUBCOMMANDS", "main", "parse"]

FAILED = "<failed>"  # what parse returns after printing a user error (main returns 2)

# name -> (module, help); each module has ``parse(argv, prog)`` and ``main(config)``
SUBCOMMANDS = {
    "collect": ("ldmg.calvin.collect", "scripted play data into a zarr store"),
    "train": ("ldmg.calvin.train", "train the base policy or the dynamics model h_theta"),
    "frames": ("ldmg.calvin.image", "render static-camera frames of play data (image phi)"),
    "sets": ("ldmg.calvin.sets", "the guidance sets (last frames of scripted demos)"),
    "eval": ("ldmg.calvin.cli_eval", "evaluate guidance rules from the fixed start (Table II)"),
    "reproduce": ("ldmg.calvin.cli_eval", "Table II and Fig. 3 with the shipped models"),
}


def _usage(prog: str) -> str:
    lines = [f"usage: {prog} {{{','.join(SUBCOMMANDS)}}} ..."]
    lines += [f"  {name:10s} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def parse(argv: list[str], prog: str = "ldmg calvin") -> tuple[str, Any]:
    """The subcommand named by ``argv[0]`` and its parsed config; after a user error in the
    subcommand's options (printed as one line naming it), ``(FAILED, None)``."""
    import importlib

    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(prog))
        raise SystemExit(0)
    if argv[0] not in SUBCOMMANDS:
        raise CliError(f"unknown subcommand {argv[0]!r}; expected one of {sorted(SUBCOMMANDS)}")
    module = importlib.import_module(SUBCOMMANDS[argv[0]][0])
    sub = f"{prog} {argv[0]}"
    try:
        return argv[0], module.parse(argv[1:], sub)
    except USER_ERRORS as err:  # the one-line error names the subcommand
        print(error_line(sub, err), file=sys.stderr)
        return FAILED, None


def main(parsed: tuple[str, Any]) -> int:
    import importlib

    name, config = parsed
    if name == FAILED:
        return 2
    return int(importlib.import_module(SUBCOMMANDS[name][0]).main(config) or 0)
