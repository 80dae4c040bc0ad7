"""The ``ldmg`` command line. Each subcommand lives in its own module, imported lazily,
so that ``ldmg --help`` is fast and the core library never imports the benchmark."""

from __future__ import annotations

import argparse
import importlib
import sys

from ldmg.harness.cli import run_command

# name -> (module, help). A module provides ``parse(argv, prog) -> config`` and
# ``main(config) -> int``: its options are a typed config (tyro, docs/cli.md). This parser
# only picks the subcommand.
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("ldmg.cubes.collect", "collect scripted CubeTouch demonstrations"),
    "show": ("ldmg.cubes.show", "draw a layout (several jittered draws overlaid)"),
    "train": ("ldmg.cubes.train_cli", "train the base policy or the classifier"),
    "eval": ("ldmg.cubes.evaluation.cli_eval", "evaluate guidance rules on layouts"),
    "reproduce": ("ldmg.cubes.evaluation.cli_reproduce", "reproduce Table I and Fig. 2"),
    "conditions": ("ldmg.cubes.latent.cli_conditions", "build latent guidance conditions"),
    "calvin": ("ldmg.calvin.cli", "CALVIN table D: collect, train, eval, reproduce"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="ldmg", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser.print_help() if not argv or argv[0] in ("-h", "--help") else parser.parse_args(argv)
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    prog = f"ldmg {name}"
    return run_command(prog, lambda: module.main(module.parse(argv[1:], prog)))


if __name__ == "__main__":
    raise SystemExit(main())
