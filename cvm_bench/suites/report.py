"""One static HTML page: the leaderboard tables, the learning-curve plots and coverage maps.

``write_report(root)`` reads every run under ``root`` and writes
``root/report/index.html`` with ``plots/*.png`` and ``maps/*.png`` next to it
(relative links, so the folder can be copied or served as is).
"""

from __future__ import annotations

import datetime as _dt
import html
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from cvm_bench import io
from cvm_bench.suites import leaderboard, maps, plots, results

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table.leaderboard { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.92em; }
table.leaderboard th, table.leaderboard td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: right; }
table.leaderboard td.method { text-align: left; }
td.best { background: #eef7ee; }
p.caption { color: #555; font-size: 0.9em; max-width: 60em; }
.grid { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
.warn { color: #a40; }
"""


@dataclass
class ReportInfo:
    index: Path
    tables: int
    plots: list[Path] = field(default_factory=list)
    maps: list[Path] = field(default_factory=list)
    viewer: Path | None = None
    viewer_bytes: int = 0
    errors: list[str] = field(default_factory=list)


def _slug(*parts: str) -> str:
    s = "__".join(parts)
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in s)


def _maps(groups: list[results.Group], out_dir: Path) -> tuple[list[tuple[Path, str]], list[str]]:
    """One map per (suite, task, method): the lowest seed's first evaluation episode."""
    out, notes = [], []
    for g in groups:
        run = next((r for r in g.runs if r.embedded is None and maps.episode_files(r.path)), None)
        if run is None:
            continue
        try:
            path, record = maps.load_episode(run.path)
            png = maps.write_map(record, out_dir / f"{_slug(g.suite, g.task, g.label)}.png")
        except (ValueError, ImportError, OSError) as e:
            notes.append(f"no coverage map for {g.label} on {g.task}: {e}")
            continue
        cov = record.get("coverage")
        cap = (f"{g.label} on {leaderboard.short_task(g.task)} (seed {run.seed}, {path.name}"
               + (f", coverage {100 * cov:.1f}%" if isinstance(cov, (int, float)) else "") + ")")
        out.append((png, cap))
    return out, notes


def write_report(root: str | Path, out_dir: str | Path | None = None) -> ReportInfo:
    """Write the HTML report of the runs under ``root``; returns what was written.

    Raises ValueError when there is no finished run, and PoolingError (a
    ValueError) when runs cannot be pooled.
    """
    root = Path(root)
    if out_dir is None:  # a results folder's report/, or <bundle>-report/ beside a results bundle
        out_dir = root / "report" if root.is_dir() else root.with_name(f"{root.stem}-report")
    out_dir = Path(out_dir)
    loaded = results.load_runs(root)
    groups = results.pool(loaded.finished)
    throughput = leaderboard.load_throughput_files(root)
    if not groups and not throughput:
        raise ValueError(f"no finished runs under {root}")
    for sub in ("plots", "maps"):  # a stale image from an older report must not linger
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    tables = leaderboard.build_tables(groups, throughput)
    plot_infos = plots.make_plots(groups, out_dir / "plots")
    profile_infos = plots.make_profiles(groups, out_dir / "plots")
    map_files, notes = _maps(groups, out_dir / "maps")
    from cvm_bench.suites.viewer import write_viewer

    viewer = write_viewer(groups, out_dir / "viewer.html", title=f"cvm-bench coverage maps: {root.name}")
    if viewer is None:
        (out_dir / "viewer.html").unlink(missing_ok=True)
    else:
        notes += viewer.notes
    e = html.escape

    commits = sorted({str(r.config.get("git_commit")) for r in loaded.finished if r.config.get("git_commit")})
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>cvm-bench report: {e(root.name)}</title><style>{STYLE}</style></head><body>",
        f"<h1>cvm-bench report: {e(root.name)}</h1>",
        f"<p>{len(loaded.finished)} finished run(s), {len(loaded.unfinished)} unfinished, "
        f"{len(loaded.errors)} unreadable; generated {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M UTC}"
        + (f"; code at git commit {e(', '.join(commits))}" if commits else "") + ".</p>",
    ]
    notes = [f"{w} (learning curves left out)" for w in loaded.warnings] + notes
    if loaded.errors or notes:
        parts.append("<ul class='warn'>" + "".join(f"<li>{e(str(x))}</li>" for x in loaded.errors)
                     + "".join(f"<li>{e(n)}</li>" for n in notes) + "</ul>")
    parts.append("<h2>Leaderboard</h2>")
    parts.append(leaderboard.render_html_tables(tables))
    sections = (
        ("Performance profiles", "plot profile", profile_infos,
         "Per method, the fraction of its runs (every task pooled) whose final score exceeds tau: a curve above "
         "another is better at every threshold (Agarwal et al., 2021)."),
        ("Learning curves", "plot", plot_infos,
         "Mean over seeds, shaded ± one standard error; seeds interpolated onto a common env-step grid."))
    for heading, css, infos, caption in sections:
        if not infos:
            continue
        parts.append(f"<h2>{heading}</h2><p class='caption'>{e(caption)}</p><div class='grid'>")
        for p in infos:
            rel = p.path.relative_to(out_dir).as_posix()
            parts.append(f"<figure class='{css}'><img src='{e(rel)}' alt='{e(p.title)}' width='600' height='400'>"
                         f"<figcaption>{e(p.title)}</figcaption></figure>")
        parts.append("</div>")
    if viewer is not None:
        parts.append(f"<h2>Coverage-map viewer</h2><p class='caption'><a href='viewer.html'>viewer.html</a> "
                     f"({viewer.size_bytes / 2**20:.1f} MB, self-contained): a step slider over one final-evaluation "
                     f"episode per method, methods side by side on the same layout and seed, the coverage-vs-step "
                     f"curves and visitation heat maps, for {viewer.sections} task(s).</p>")
    if map_files:
        parts.append("<h2>Coverage maps</h2><p class='caption'>Fog-of-war map of a final-evaluation episode: "
                     "revealed floor, trajectory, start and goal, every floor side by side.</p><div class='grid'>")
        for png, cap in map_files:
            rel = png.relative_to(out_dir).as_posix()
            parts.append(f"<figure class='map'><img src='{e(rel)}' alt='{e(cap)}'>"
                         f"<figcaption>{e(cap)}</figcaption></figure>")
        parts.append("</div>")
    parts.append("</body></html>\n")
    out_dir.mkdir(parents=True, exist_ok=True)
    index = out_dir / "index.html"
    io.atomic_write_text(index, "\n".join(parts))
    return ReportInfo(index=index, tables=len(tables), plots=[p.path for p in profile_infos + plot_infos],
                      maps=[m for m, _ in map_files], errors=[str(x) for x in loaded.errors] + notes,
                      viewer=None if viewer is None else viewer.path,
                      viewer_bytes=0 if viewer is None else viewer.size_bytes)
