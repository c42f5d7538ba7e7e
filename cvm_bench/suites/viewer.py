"""The coverage-map viewer: one self-contained HTML file (no network, every picture a data URI) of the room-coverage
runs of a results folder, written by the report (``report/viewer.html``).

Per (suite, task), for the methods side by side on the same layout and seed (the lowest seed's first final
evaluation episode: one run seed gives every method the same episode starts):

- a step slider over the episode: fog of war, path so far, start, goal and robot, every floor side by side,
  and each method's coverage so far (frames recorded at a stride: ``frames`` per episode);
- the coverage-vs-step curve of each method under it, with the slider's step marked;
- a visitation heat map per method over all its evaluation episodes (every seed's run, the same plan).

``data-*`` attributes carry what each element shows (the frame index, the step, the coverage so far), so a test in
a real browser can read what the page draws.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvm_bench.suites import maps
from cvm_bench.suites.results import Group

PALETTE = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22",
           "#7f7f7f")
FRAMES = 24          # slider positions per episode
CURVE_POINTS = 120   # points of each coverage-vs-step curve
SCALE = 1            # pixels per 5 cm map cell (a 10 m floor: 200 px)


@dataclass
class ViewerInfo:
    path: Path
    size_bytes: int
    sections: int
    methods: int
    notes: list[str] = field(default_factory=list)


def _png_uri(img) -> str:
    from cvm_bench.coverage.render import png_bytes

    return "data:image/png;base64," + base64.b64encode(png_bytes(img)).decode("ascii")


def _records(run_dir: Path) -> list[dict[str, Any]]:
    out = []
    for p in maps.episode_files(run_dir):
        try:
            rec = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(rec, dict) and all(k in rec for k in maps.RECORD_KEYS):
            out.append(rec)
    return out


def _section(suite: str, task: str, groups: list[Group], frames: int, notes: list[str]) -> dict[str, Any] | None:
    from cvm_bench.coverage.pictures import episode_replay, visitation_image

    methods = []
    for g in sorted(groups, key=lambda g: g.label):
        runs = sorted((r for r in g.runs if r.embedded is None and maps.episode_files(r.path)), key=lambda r: r.seed)
        if not runs:
            continue
        first = _records(runs[0].path)
        if not first:
            continue
        try:
            replay = episode_replay(first[0], frames, CURVE_POINTS, SCALE)
            everything = [rec for r in runs for rec in _records(r.path)]
            heat, used = visitation_image(everything, SCALE)
        except ValueError as e:
            notes.append(f"viewer: {g.label} on {task}: {e}")
            continue
        methods.append({"label": g.label, "seed": runs[0].seed, "record": first[0], "replay": replay,
                        "heat": _png_uri(heat), "heat_episodes": used,
                        "frames": [_png_uri(f) for f in replay["frames"]]})
    if not methods:
        return None
    ref = methods[0]["record"]
    differ = [m["label"] for m in methods[1:] if m["record"].get("plan") != ref.get("plan")
              or m["record"].get("start") != ref.get("start") or m["record"].get("goal") != ref.get("goal")]
    if differ:
        notes.append(f"viewer: on {task}, {', '.join(differ)} played another layout or start than "
                     f"{methods[0]['label']} (different run seeds or layouts)")
    return {"suite": suite, "task": task, "methods": methods, "same_episode": not differ}


def _curve_svg(section: dict[str, Any], width: int = 640, height: int = 180) -> str:
    e = html.escape
    t_max = max(max(m["replay"]["curve_steps"] or [1]) for m in section["methods"])
    pad = 34
    w, h = width - pad - 8, height - 24
    parts = [f"<svg class='curve' width='{width}' height='{height}' viewBox='0 0 {width} {height}' "
             f"data-steps='{t_max}'>",
             f"<rect x='{pad}' y='4' width='{w}' height='{h}' fill='none' stroke='#999'/>"]
    for frac in (0.0, 0.5, 1.0):
        y = 4 + h * (1 - frac)
        parts.append(f"<text x='{pad - 4}' y='{y + 4:.1f}' text-anchor='end' font-size='10'>{int(frac * 100)}%</text>")
    parts.append(f"<text x='{pad + w / 2:.0f}' y='{height - 4}' text-anchor='middle' font-size='10'>step (of {t_max})"
                 f"</text>")
    for i, m in enumerate(section["methods"]):
        pts = " ".join(f"{pad + w * s / t_max:.1f},{4 + h * (1 - c):.1f}"
                       for s, c in zip(m["replay"]["curve_steps"], m["replay"]["curve_coverage"]))
        parts.append(f"<polyline points='{pts}' fill='none' stroke='{PALETTE[i % len(PALETTE)]}' stroke-width='1.5' "
                     f"data-method='{e(m['label'])}'/>")
    parts.append(f"<line class='cursor' x1='{pad + w}' x2='{pad + w}' y1='4' y2='{4 + h}' stroke='#000' "
                 f"stroke-dasharray='3,3' data-left='{pad}' data-width='{w}'/>")
    parts.append("</svg>")
    return "".join(parts)


STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
section.viewer { margin-bottom: 2.5em; }
.row { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0; }
figure img { image-rendering: pixelated; border: 1px solid #ccc; }
figcaption { font-size: 13px; }
.controls { margin: 0.6em 0; }
.controls input { width: 420px; vertical-align: middle; }
.swatch { display: inline-block; width: 10px; height: 10px; margin-right: 4px; }
"""

SCRIPT = """
document.querySelectorAll('section.viewer').forEach(sec => {
  const data = JSON.parse(sec.querySelector('script.viewer-data').textContent);
  const slider = sec.querySelector('input.step');
  const cursor = sec.querySelector('line.cursor');
  const tMax = Number(sec.querySelector('svg.curve').dataset.steps);
  const show = k => {
    data.methods.forEach((m, i) => {
      const j = Math.round(k * (m.frames.length - 1) / Math.max(1, data.positions - 1));
      const fig = sec.querySelector(`figure.episode[data-i="${i}"]`);
      const img = fig.querySelector('img.frame');
      img.src = m.frames[j];
      img.dataset.index = j;
      fig.dataset.step = m.steps[j];
      fig.dataset.coverage = m.coverage[j].toFixed(4);
      fig.querySelector('.cov').textContent = (100 * m.coverage[j]).toFixed(1) + '%';
      fig.querySelector('.stepno').textContent = m.steps[j];
    });
    const step = data.methods[0].steps[Math.round(k * (data.methods[0].frames.length - 1) / Math.max(1, data.positions - 1))];
    const x = Number(cursor.dataset.left) + Number(cursor.dataset.width) * step / tMax;
    cursor.setAttribute('x1', x); cursor.setAttribute('x2', x);
    sec.dataset.position = k;
  };
  slider.addEventListener('input', () => show(Number(slider.value)));
  show(Number(slider.value));
});
"""


def render_viewer(sections: list[dict[str, Any]], title: str) -> str:
    e = html.escape
    parts = ["<!doctype html><html lang='en'><head><meta charset='utf-8'>", f"<title>{e(title)}</title>",
             f"<style>{STYLE}</style></head><body>", f"<h1>{e(title)}</h1>",
             "<p>Per task: the first final-evaluation episode of each method's lowest-seed run, methods side by side "
             "(one run seed: the same layout, start and goal for every method). Move the slider to replay the fog "
             "of war, path, start (green), goal (yellow) and robot (purple), every floor side by side; the curves "
             "give the coverage so far, the dashed line the slider's step. Below: where each method went over all "
             "its evaluation episodes (log visits per 0.2 m bin; grey: never).</p>"]
    for si, sec in enumerate(sections):
        n = max(len(m["frames"]) for m in sec["methods"])
        data = {"positions": n, "methods": [{"label": m["label"], "frames": m["frames"],
                                             "steps": m["replay"]["frame_steps"],
                                             "coverage": m["replay"]["frame_coverage"]} for m in sec["methods"]]}
        parts.append(f"<section class='viewer' id='viewer-{si}' data-task='{e(sec['task'])}' "
                     f"data-suite='{e(sec['suite'])}' data-position='{n - 1}'>")
        parts.append(f"<h2>{e(sec['task'])} <small>(suite {e(sec['suite'])})</small></h2>")
        parts.append(f"<div class='controls'><label>step <input type='range' class='step' min='0' max='{n - 1}' "
                     f"value='{n - 1}'></label> ({n} positions, every ~{max(1, sec['methods'][0]['replay']['steps'] // max(1, n)):d} "
                     f"steps)</div><div class='row'>")
        for i, m in enumerate(sec["methods"]):
            colour = PALETTE[i % len(PALETTE)]
            parts.append(f"<figure class='episode' data-i='{i}' data-method='{e(m['label'])}'>"
                         f"<img class='frame' src='{m['frames'][-1]}' alt='{e(m['label'])}' data-index='{len(m['frames']) - 1}'>"
                         f"<figcaption><span class='swatch' style='background:{colour}'></span>{e(m['label'])} "
                         f"(seed {m['seed']}): step <span class='stepno'></span>, coverage <span class='cov'></span>"
                         f"</figcaption></figure>")
        parts.append("</div>")
        parts.append(_curve_svg(sec))
        parts.append("<h3>Visitation over all evaluation episodes</h3><div class='row'>")
        for m in sec["methods"]:
            parts.append(f"<figure class='heat' data-method='{e(m['label'])}' data-episodes='{m['heat_episodes']}'>"
                         f"<img src='{m['heat']}' alt='visitation of {e(m['label'])}'><figcaption>{e(m['label'])}: "
                         f"{m['heat_episodes']} episodes</figcaption></figure>")
        parts.append("</div>")
        parts.append(f"<script type='application/json' class='viewer-data'>{json.dumps(data)}</script></section>")
    parts.append(f"<script>{SCRIPT}</script></body></html>\n")
    return "\n".join(parts)


def write_viewer(groups: list[Group], out: str | Path, frames: int = FRAMES, title: str = "cvm-bench coverage maps"
                 ) -> ViewerInfo | None:
    """Write the viewer of ``groups``' room-coverage runs to ``out``; None when no run has episode records."""
    from cvm_bench.io import atomic_write_text

    notes: list[str] = []
    by_task: dict[tuple[str, bool, str], list[Group]] = {}
    for g in groups:
        by_task.setdefault((g.suite, g.reward_free, g.task), []).append(g)
    sections = []
    for (suite, rf, task), gs in sorted(by_task.items()):
        sec = _section(suite + (" (reward-free)" if rf else ""), task, gs, frames, notes)
        if sec is not None:
            sections.append(sec)
    if not sections:
        return None
    text = render_viewer(sections, title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, text)
    return ViewerInfo(path=out, size_bytes=len(text.encode()), sections=len(sections),
                      methods=sum(len(s["methods"]) for s in sections), notes=notes)
