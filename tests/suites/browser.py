"""Checking the HTML report: its files (every image there and decodable, one table row per method), and the
page in a real headless browser (Debian's chromium)."""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

# After the load event: how many images loaded, and the src of every one that did not.
IMAGE_CHECK = ("<script>window.addEventListener('load', () => { const im = [...document.images]; "
               "const bad = im.filter(i => !(i.complete && i.naturalWidth > 0)); "
               "document.body.setAttribute('data-images-loaded', (im.length - bad.length) + '/' + im.length); "
               "document.body.setAttribute('data-images-failed', bad.map(i => i.getAttribute('src')).join(' ')); "
               "});</script>")
# An image that cannot load, planted next to the report's own: the check must name it and only it.
PLANTED = "planted-missing-image.png"


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    assert exe, ("the report test needs Debian's chromium: `sudo apt-get install chromium` "
                 "(scripts/setup.sh installs it when run as root)")
    return exe


def browser_dom(index: Path, tmp_path: Path, extra_html: str = "") -> str:
    """Load a copy of ``index`` (same folder, so relative links resolve) with the image check and
    ``extra_html`` before ``</body>``; the final DOM."""
    probe = index.with_name("browser_probe.html")
    probe.write_text(index.read_text().replace("</body>", extra_html + IMAGE_CHECK + "</body>"))
    try:
        out = subprocess.run(
            [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
             f"--user-data-dir={tmp_path / 'chromium-profile'}", "--virtual-time-budget=10000", "--dump-dom",
             probe.resolve().as_uri()], capture_output=True, text=True, timeout=90)
    finally:
        probe.unlink()
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def _check_tables(page: str, methods: set[str]) -> None:
    tables = re.findall(r'<table class="leaderboard" id="(success[^"]*)">(.*?)</table>', page, re.S)
    assert tables
    for _, body in tables:
        rows = re.findall(r'<tr data-method="([^"]+)"', body)
        assert sorted(rows) == sorted(methods)


def check_report_files(index: Path, methods: set[str]) -> str:
    """Without a browser: every image the page links is a decodable picture in the report folder, and each
    leaderboard table has one row per method. Returns the page."""
    import imageio.v3 as iio

    page = index.read_text()
    srcs = [html.unescape(s) for s in re.findall(r"<img src='([^']+)'", page)]
    assert srcs
    for src in srcs:
        img = iio.imread(index.parent / src)
        assert img.ndim == 3 and min(img.shape[:2]) > 50 and img.std() > 10, src  # a picture, not a blank fill
    _check_tables(page, methods)
    return page


def check_report_in_browser(index: Path, tmp_path: Path, methods: set[str]) -> str:
    """The page loads in chromium, every image of the report loads (and the planted missing one is the one
    image reported missing, so the check can fail), each leaderboard table has one row per method.
    Returns the DOM."""
    dom = browser_dom(index, tmp_path, extra_html=f"<img id='planted' src='{PLANTED}'>")
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert loaded, "the page's load event never fired"
    ok, total = map(int, loaded.groups())
    failed = re.search(r'data-images-failed="([^"]*)"', dom).group(1).split()
    assert failed == [PLANTED], f"images that did not load: {failed}"
    assert total > 1 and ok == total - 1, f"{ok} of {total} images loaded"
    _check_tables(dom, methods)
    return dom
