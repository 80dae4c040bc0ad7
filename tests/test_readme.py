"""The README's "Steer your own policy" example runs as written."""

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_first_lines_give_the_two_commands():
    head = README.read_text().splitlines()[:6]
    assert any("make reproduce" in line for line in head)
    assert any("make test" in line for line in head)


def test_steer_your_own_policy_example_runs():
    text = README.read_text()
    section = text.split("## Steer your own policy", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "torch.Size([8, 16, 2]) torch.Size([8])" in out.stdout


def test_core_library_does_not_import_the_benchmark():
    code = (
        "import ldmg, sys; print(sorted(m for m in ('pymunk', 'zarr', 'matplotlib') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
