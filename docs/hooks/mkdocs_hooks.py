"""MkDocs hooks for the ldmg site (mkdocs.yml ``hooks:``); nothing here reaches the network.

- The figures under ``results/`` (outside ``docs/``) are added to the site as
  ``results/...``, so pages link them where they are committed, without copies in ``docs/``.
- Equations are rendered at build time to MathML (``latex2mathml``), which browsers draw
  natively: ``$$ ... $$`` on lines of their own (display) and ``\\( ... \\)`` inline. No
  MathJax or KaTeX script and no CDN.
"""

from __future__ import annotations

import re
from pathlib import Path

from latex2mathml.converter import convert
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
FIGURES = (".png", ".gif", ".svg", ".jpg")
_DISPLAY = re.compile(r"^\$\$\n(.+?)\n\$\$$", re.S | re.M)
_INLINE = re.compile(r"\\\((.+?)\\\)")
_FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def on_files(files, config):
    for path in sorted((ROOT / "results").rglob("*")):
        if path.suffix in FIGURES:
            uri = path.relative_to(ROOT).as_posix()
            files.append(File.generated(config, uri, abs_src_path=str(path)))
    return files


def _math(text: str) -> str:
    text = _DISPLAY.sub(lambda m: "\n" + convert(m.group(1).strip(), display="block") + "\n", text)
    # inline math inside a span, so that a line starting with it stays in its paragraph
    return _INLINE.sub(lambda m: f'<span class="math">{convert(m.group(1).strip())}</span>', text)


def on_page_markdown(markdown, page, config, files):
    out, last = [], 0
    for m in _FENCE.finditer(markdown):  # leave code blocks alone
        out += [_math(markdown[last : m.start()]), m.group(0)]
        last = m.end()
    out.append(_math(markdown[last:]))
    return "".join(out)
