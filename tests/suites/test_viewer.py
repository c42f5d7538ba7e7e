"""The coverage-map viewer (cvm_bench/suites/viewer.py) in a real headless browser: the page loads from one file
(no network), moving the step slider redraws every method's frame, step and coverage so far and moves the curve's
cursor, and the visitation maps cover every evaluation episode. The episodes are real: random-policy evaluation
episodes on the torch simulator, written where a run writes its final evaluation."""

from __future__ import annotations

import base64
import importlib.util
import json
import re
import subprocess
from pathlib import Path

import pytest
from browser import chromium

from cvm_bench.commands import main

EASY = "CVM-RoomCoverage-Easy-v1"
METHODS = ("cvm", "rnd")


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.agents.evaluation import Evaluator

    spec = importlib.util.spec_from_file_location("suites_fixtures", Path(__file__).with_name("conftest.py"))
    fixtures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fixtures)
    root = tmp_path_factory.mktemp("viewer")
    env_kwargs = {"layout_seed": 0, "max_episode_steps": 60}
    for k, method in enumerate(METHODS):
        for seed in (0, 1):
            d = fixtures.write_run(root, EASY, method, seed, 0.0, coverage=0.3, sim_backend="torch",
                                   env_kwargs=env_kwargs)
            cfg = TrainConfig(task=EASY, method="ppo", seed=seed, sim_backend="torch", device="cpu", num_envs=3,
                              obs_mode="egocentric", env_kwargs=env_kwargs)
            ev = Evaluator(cfg)
            try:  # another policy per method: another action stream (iteration), the same episode starts (seed)
                _, records = ev.play(None, 3, iteration=k, uniform_random=True)
            finally:
                ev.close()
            (d / "eval").mkdir()
            for i, rec in enumerate(records):
                (d / "eval" / f"episode_{i:03d}.json").write_text(json.dumps(rec))
    assert main(["report", str(root)]) == 0
    return root


# Synchronous on purpose: at the load event every image of the page has loaded (the initial frames and the
# heat maps are checked there); the slider then swaps each frame's src, and the new src is compared with the
# frame the report wrote (decoded in Python). Waiting on img.decode() raced chromium's virtual-time dump on a
# loaded machine: the dump came before the promise and the probe never ran.
PROBE = """<script>window.addEventListener('load', () => {
  const sec = document.querySelector('section.viewer');
  const ok = i => i.complete && i.naturalWidth > 0;
  const loaded = [...sec.querySelectorAll('figure.episode img.frame')].map(ok);
  const s = sec.querySelector('input.step');
  s.value = 5; s.dispatchEvent(new Event('input'));
  const figs = [...sec.querySelectorAll('figure.episode')].map((f, k) => ({
    method: f.dataset.method, index: Number(f.querySelector('img.frame').dataset.index), step: Number(f.dataset.step),
    coverage: Number(f.dataset.coverage), text: f.querySelector('.cov').textContent, loaded: loaded[k],
    src: f.querySelector('img.frame').getAttribute('src')}));
  const heat = [...sec.querySelectorAll('figure.heat')].map(f => ({method: f.dataset.method,
    episodes: Number(f.dataset.episodes), drawn: ok(f.querySelector('img'))}));
  const c = sec.querySelector('line.cursor');
  document.body.setAttribute('data-probe', JSON.stringify({figs, heat, x: Number(c.getAttribute('x1')),
    left: Number(c.dataset.left), width: Number(c.dataset.width), steps: Number(sec.querySelector('svg.curve').dataset.steps),
    position: sec.dataset.position}));
});</script>"""


def _dom(page: Path, tmp_path: Path) -> dict:
    probe = page.with_name("viewer_probe.html")
    probe.write_text(page.read_text().replace("</body>", PROBE + "</body>"))
    try:
        out = subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu",
                              f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom",
                              probe.resolve().as_uri()], capture_output=True, text=True, timeout=90)
    finally:
        probe.unlink()
    assert out.returncode == 0, out.stderr[-2000:]
    m = re.search(r'data-probe="([^"]*)"', out.stdout)
    assert m, "the probe never ran (the page's script failed?)"
    import html

    return json.loads(html.unescape(m.group(1)))


def test_the_slider_redraws_every_method_and_the_cursor(results_dir, tmp_path):
    import imageio.v3 as iio

    from cvm_bench.coverage.pictures import episode_replay
    from cvm_bench.suites.viewer import CURVE_POINTS, FRAMES, SCALE, _png_uri

    page = results_dir / "report" / "viewer.html"
    text = page.read_text()
    assert "http://" not in text and "https://" not in text and "src='maps/" not in text  # one self-contained file
    assert "viewer.html" in (results_dir / "report" / "index.html").read_text()
    probe = _dom(page, tmp_path)
    assert [f["method"] for f in probe["figs"]] == list(METHODS) and probe["position"] == "5"
    for f in probe["figs"]:
        rec = json.loads((results_dir / f"{EASY}__{f['method']}__s0" / "eval" / "episode_000.json").read_text())
        want = episode_replay(rec, FRAMES, CURVE_POINTS, SCALE)
        assert f["loaded"] and f["index"] == 5
        assert f["src"] == _png_uri(want["frames"][5])  # the slider swapped in the report's frame 5
        frame = iio.imread(base64.b64decode(f["src"].split(",", 1)[1]))
        assert frame.ndim == 3 and frame.std() > 10  # a picture, not a blank fill
        assert f["step"] == want["frame_steps"][5]
        assert f["coverage"] == pytest.approx(want["frame_coverage"][5], abs=1e-4)
        assert f["text"] == f"{100 * want['frame_coverage'][5]:.1f}%"
    assert probe["x"] == pytest.approx(probe["left"] + probe["width"] * probe["figs"][0]["step"] / probe["steps"])
    assert probe["x"] < probe["left"] + probe["width"]  # moved off the last step
    assert [h["method"] for h in probe["heat"]] == list(METHODS)
    assert all(h["drawn"] and h["episodes"] == 6 for h in probe["heat"])  # 3 episodes x 2 seeds


def test_methods_share_the_episode_start_and_the_sizes_are_small(results_dir):
    a, b = (json.loads((results_dir / f"{EASY}__{m}__s0" / "eval" / "episode_000.json").read_text()) for m in METHODS)
    assert a["start"] == b["start"] and a["goal"] == b["goal"] and a["trajectory"] != b["trajectory"]
    size = (results_dir / "report" / "viewer.html").stat().st_size
    assert 10_000 < size < 2_000_000
