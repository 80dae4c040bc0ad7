"""Every command the README and the docs write exists in the command tree, with its flags,
and the CLI reference is what the tree's own --help prints."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ldmg.cli import TREE
from ldmg.report import cli_reference

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
# the CLI reference is the tree's own help (checked below against the tree), not a use of it
USES = [p for p in PAGES if p != ROOT / cli_reference.PAGE]
# shell and text blocks and inline code; Python blocks name the package, not the command
CODE = re.compile(r"```(?:bash|sh|console|text)?\n(.*?)```|```\w+\n.*?```|`([^`\n]+)`", re.S)
COMMAND = re.compile(
    r"(?:^|(?<![\w.])(?<!import )(?<!from )(?<=[\s/(;&|]))ldmg ([a-z][\w-]*)(?: ([a-z][\w-]*))?"
    r"((?:[^\n#;|&`)]|\\\n)*)",
    re.M,
)


def _commands(pages: list[Path] = USES) -> list[tuple[str, str, str, list[str]]]:
    """(page, group, command, flags) for every ``ldmg ...`` in a code span or block."""
    out = []
    for page in pages:
        text = page.read_text()
        for m in CODE.finditer(text):
            code = (m.group(1) or m.group(2) or "").replace("\\\n", " ")
            for c in COMMAND.finditer(code):
                group, cmd, rest = c.group(1), c.group(2) or "", c.group(3)
                flags = re.findall(r"(?:^|\s)(--[a-z][\w-]*)", rest)
                out.append((page.name, group, cmd, flags))
    return out


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    return cli_reference.help_texts()


def test_the_pages_name_commands():
    assert len(_commands()) > 50


def test_the_extractor_sees_commands_in_code_only(tmp_path):
    page = tmp_path / "p.md"
    page.write_text(
        "ldmg steers policies. `ldmg cubes eval --runs 5 --out d`\n"
        "```bash\nldmg study latent \\\n  --seed 1  # a comment --not-a-flag\n```\n"
        "```python\nimport ldmg\nldmg.guidance\n```\n"
    )
    assert _commands([page]) == [
        ("p.md", "cubes", "eval", ["--runs", "--out"]),
        ("p.md", "study", "latent", ["--seed"]),
    ]


def test_a_wrong_command_or_flag_is_caught(helps):
    assert "--no-such-flag" not in helps["ldmg cubes eval"]
    assert "eval" not in TREE["study"][1]


def test_every_written_command_is_in_the_tree_with_its_flags(helps):
    bad = []
    for page, group, cmd, flags in _commands():
        if group not in TREE or (cmd and cmd not in TREE[group][1]):
            bad.append(f"{page}: ldmg {group} {cmd}")
            continue
        prog = f"ldmg {group} {cmd}"
        text = "\n".join(v for k, v in helps.items() if k == prog or k.startswith(prog + " "))
        bad += [f"{page}: {prog} {f}" for f in flags if not re.search(rf"{f}\b", text)]
    assert not bad, bad


def test_no_page_writes_a_python_m_entry_point():
    bad = [
        f"{p.relative_to(ROOT)}: {m.group(0)}"
        for p in PAGES
        # the report quotes what old results files recorded: “python -m ...” (recorded)
        for m in re.finditer(r"(?<!“)python -m ldmg(?!\.cli )[\w.]*", p.read_text())
    ]
    assert not bad, bad


def test_the_cli_reference_is_generated_from_the_tree(helps):
    assert (ROOT / cli_reference.PAGE).read_text() == cli_reference.render(helps), (
        "run `ldmg report cli`"
    )
