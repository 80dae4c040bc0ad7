"""The docs site, built and opened in a real browser (headless Chromium, file://, offline):
the index, a report page (CALVIN's: tables and figures), an API page and a page of
equations render with their tables, images and math, no image is missing, no internal link
is broken, nothing is fetched from the network."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PAGES = {  # page -> (tables, images, math) it must at least show
    "index.html": (0, 2, 0),
    "report/calvin.html": (8, 8, 0),
    "reference/api.html": (0, 0, 0),  # and the docstrings' headings, checked below
    "concepts/rules.html": (0, 0, 10),
}
IMAGE_MAGIC = (b"\x89PNG", b"GIF8", b"<svg", b"<?xml", b"\xff\xd8")


class Dom(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: dict[str, int] = {}
        self.imgs: list[str] = []
        self.links: list[str] = []
        self.remote: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self.tags[tag] = self.tags.get(tag, 0) + 1
        if tag == "img" and a.get("src"):
            self.imgs.append(a["src"] or "")
        if tag == "a" and a.get("href"):
            self.links.append(a["href"] or "")
        for key in ("src", "href"):
            if tag in ("script", "link", "img", "iframe") and (a.get(key) or "").startswith("http"):
                self.remote.append(f"<{tag} {key}={a[key]}>")


def _local(page: Path, ref: str) -> Path | None:
    """The file a relative reference of ``page`` points to (None for other schemes)."""
    url = urlparse(ref)
    if url.scheme or ref.startswith(("#", "mailto:", "//")):
        return None
    return (page.parent / unquote(url.path)).resolve() if url.path else None


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("mkdocs", reason="mkdocs not installed: pip install -e '.[docs]'")
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    build = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "-d", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr[-3000:]
    return out


def test_every_internal_link_and_image_of_the_site_resolves(site: Path):
    bad = []
    for page in sorted(site.rglob("*.html")):
        if page.name == "404.html":  # served at any path, so its links are absolute
            continue
        dom = Dom()
        dom.feed(page.read_text())
        for ref in dom.links + dom.imgs:
            target = _local(page, ref)
            if target is not None and not (target.exists() or (target / "index.html").exists()):
                bad.append(f"{page.relative_to(site)}: {ref}")
    assert not bad, bad[:20]


def test_pages_render_in_headless_chromium(site: Path, tmp_path: Path):
    if CHROMIUM is None:
        pytest.skip("chromium not found: install it with `apt-get install chromium` (Debian)")
    for name, (tables, images, maths) in PAGES.items():
        page = site / name
        out = subprocess.run(
            [
                CHROMIUM,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-extensions",
                "--no-first-run",
                f"--user-data-dir={tmp_path / 'profile'}",
                "--virtual-time-budget=1000",
                "--dump-dom",
                page.as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr[-2000:]
        dom = Dom()
        dom.feed(out.stdout)
        assert dom.tags.get("h1", 0) >= 1, f"{name}: no heading rendered"
        assert dom.tags.get("table", 0) >= tables, f"{name}: {dom.tags.get('table', 0)} tables"
        assert len(dom.imgs) >= images, f"{name}: {len(dom.imgs)} images"
        assert dom.tags.get("math", 0) >= maths, f"{name}: {dom.tags.get('math', 0)} equations"
        assert not dom.remote, f"{name}: fetches {dom.remote}"
        if name.startswith("reference/"):
            assert "ldmg.guidance.ldmg" in out.stdout, f"{name}: no API entries"
        for src in dom.imgs:
            target = _local(page, src)
            if target is None:
                assert src.startswith("data:"), f"{name}: image {src} is not local"
                continue
            assert target.is_file(), f"{name}: missing image {src}"
            assert target.read_bytes()[:5].startswith(IMAGE_MAGIC), f"{name}: {src} is no image"
        for href in dom.links:
            target = _local(page, href)
            if target is not None:
                assert target.exists(), f"{name}: broken link {href}"
