"""``ldmg report build``: write the report pages (``docs/report/``) and the README's
generated blocks from ``results/``.

It reads results files and figures only (no benchmark is imported, nothing is run), and its
output depends on those files alone, so on a clean checkout it leaves ``git status`` clean.
``--check`` compares instead of writing (status 1 when a page or block differs).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ldmg.harness.cli import command_main, parse_typed
from ldmg.report.build import pages, readme_blocks, splice

PROG = "ldmg report build"


@dataclasses.dataclass(frozen=True)
class ReportCommand:
    """Build the report pages and the README's generated blocks from results/."""

    root: Path = Path(
        "."
    )  # the checkout: reads ROOT/results, writes ROOT/docs/report, ROOT/README.md
    check: bool = (
        False  # compare with the files on disk instead of writing; status 1 if any differs
    )


def outputs(root: Path) -> dict[Path, str]:
    """Every file the command writes, with its text."""
    out = {root / "docs" / "report" / name: text for name, text in pages(root).items()}
    readme = root / "README.md"
    out[readme] = splice(readme.read_text(), readme_blocks(root))
    return out


def parse(argv: list[str], prog: str = PROG) -> ReportCommand:
    """The command's config from ``argv``."""
    return parse_typed(ReportCommand, argv, prog)


def run(config: ReportCommand) -> int:
    """Write (or, with ``check``, compare) the pages and the README blocks."""
    if not (config.root / "results").is_dir():
        raise FileNotFoundError(f"{config.root / 'results'}: no results folder")
    stale = []
    for path, text in outputs(config.root).items():
        if config.check:
            if not path.exists() or path.read_text() != text:
                stale.append(path)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
            print(f"wrote {path}")
    if config.check:
        for path in stale:
            print(f"{path}: differs from what results/ gives")
        print("report up to date" if not stale else f"{len(stale)} file(s) stale")
        return 1 if stale else 0
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg report build``."""
    return command_main(argv, prog, parse, run)
