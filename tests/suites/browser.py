"""Loading the HTML report in a real headless browser (Debian's chromium) and checking what it shows."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

IMAGE_CHECK = ("<script>window.addEventListener('load', () => { const im = [...document.images]; "
               "document.body.setAttribute('data-images-loaded', "
               "im.filter(i => i.complete && i.naturalWidth > 0).length + '/' + im.length); });</script>")


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    assert exe, ("the report test needs Debian's chromium: `sudo apt-get install chromium` "
                 "(scripts/setup.sh installs it when run as root)")
    return exe


def browser_dom(index: Path, tmp_path: Path) -> str:
    """Load a copy of ``index`` (same folder, so relative links resolve) with an image check; the final DOM."""
    probe = index.with_name("browser_probe.html")
    probe.write_text(index.read_text().replace("</body>", IMAGE_CHECK + "</body>"))
    try:
        out = subprocess.run(
            [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
             f"--user-data-dir={tmp_path / 'chromium-profile'}", "--virtual-time-budget=10000", "--dump-dom",
             probe.resolve().as_uri()], capture_output=True, text=True, timeout=90)
    finally:
        probe.unlink()
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def check_report_in_browser(index: Path, tmp_path: Path, methods: set[str]) -> str:
    """The page loads, each leaderboard table has one row per method, every image loads. Returns the DOM."""
    dom = browser_dom(index, tmp_path)
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert loaded, "the page's load event never fired"
    ok, total = map(int, loaded.groups())
    assert total > 0 and ok == total, f"{ok} of {total} images loaded"
    tables = re.findall(r'<table class="leaderboard" id="(success[^"]*)">(.*?)</table>', dom, re.S)
    assert tables
    for _, body in tables:
        rows = re.findall(r'<tr data-method="([^"]+)"', body)
        assert sorted(rows) == sorted(methods)
    return dom
