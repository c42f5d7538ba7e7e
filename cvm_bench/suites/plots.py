"""Learning-curve plots (matplotlib PNG) from run records: success, coverage, log-det growth, drift.

Each plot is one task, one line per method: the mean over seeds with a shaded
band of +/- one standard error. Seeds are put on a common env-step grid by
linear interpolation (``aggregate_curves``) over the steps every seed reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvm_bench import io
from cvm_bench.suites.leaderboard import short_task, task_sort_key
from cvm_bench.suites.results import ADHOC_SUITE, Group, RecordError

# metric name -> (candidate (metrics.jsonl key, y label) pairs: the first key a run has is used; scale)
CURVES = {
    "success": ((("train/success_once", "success rate (%)"), ("eval/success_once", "eval success rate (%)")),
                100.0),
    "coverage": ((("train/coverage", "map revealed (%)"), ("eval/coverage", "eval map revealed (%)")), 100.0),
    "logdet": ((("intrinsic/logdet_growth", "Δ log det Σ_t = log det Σ_t - log det Σ_0 (Fig. 12)"),
                ("intrinsic/logdet", "log det Σ_t (Fig. 12)")), 1.0),
    "drift": ((("intrinsic/drift_normalized", "representation drift, in typical displacements (Fig. 11)"),
               ("intrinsic/drift", "representation drift (Fig. 11)")), 1.0),
}


@dataclass(frozen=True)
class PlotInfo:
    path: Path
    task: str
    metric: str
    title: str
    suite: str
    reward_free: bool


def aggregate_curves(curves: list[tuple[np.ndarray, np.ndarray]], points: int = 100):
    """Mean and standard error over runs on a common x grid.

    curves: per run, (x (L,), y (L,)) with x increasing (env steps). The grid
    spans the steps every run covers, [max of first x, min of last x], in
    ``points`` steps; each run is linearly interpolated (``np.interp``).
    Returns (grid (P,), mean (P,), sem (P,)); sem is 0 with one run.
    """
    curves = [(x, y) for x, y in curves if len(x) > 0]
    if not curves:
        raise ValueError("no curve has any point")
    start = max(float(x[0]) for x, _ in curves)
    end = min(float(x[-1]) for x, _ in curves)
    grid = np.linspace(start, end, points) if end > start else np.full(1, end)
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    mean = ys.mean(0)
    sem = ys.std(0, ddof=1) / math.sqrt(len(curves)) if len(curves) > 1 else np.zeros_like(mean)
    return grid, mean, sem


def run_curve(curves: dict[str, list[float]], keys: tuple[str, ...]) -> tuple[str, np.ndarray, np.ndarray] | None:
    """(key, env_steps, values) of the first key in ``keys`` that has finite values; None when none has."""
    if "env_steps" not in curves:
        return None
    x = np.asarray(curves["env_steps"], dtype=float)
    for k in keys:
        if k in curves:
            y = np.asarray(curves[k], dtype=float)
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.any():
                order = np.argsort(x[ok], kind="stable")
                return k, x[ok][order], y[ok][order]
    return None


def plot_metric(groups: list[Group], metric: str, path: str | Path, title: str) -> bool:
    """Plot ``metric`` (a key of CURVES) for each group (method) on one axis; False when no run has it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    candidates, scale = CURVES[metric]
    keys = tuple(k for k, _ in candidates)
    used: set[str] = set()
    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=100)
    drawn = 0
    for g in sorted(groups, key=lambda g: g.label):
        per_run = []
        for r in g.runs:
            try:
                c = run_curve(r.curves(), keys)
            except RecordError:
                continue
            if c is not None:
                used.add(c[0])
                per_run.append(c[1:])
        if not per_run:
            continue
        x, m, s = aggregate_curves(per_run)
        line, = ax.plot(x, m * scale, label=f"{g.label} (n={len(per_run)})", lw=1.8)
        ax.fill_between(x, (m - s) * scale, (m + s) * scale, color=line.get_color(), alpha=0.2, lw=0)
        drawn += 1
    if not drawn:
        plt.close(fig)
        return False
    ax.set_xlabel("env steps")
    ax.set_ylabel(" / ".join(label for k, label in candidates if k in used), fontsize=9)
    return _finish(fig, ax, title, path)


def _finish(fig, ax, title: str, path: str | Path) -> bool:
    """Title, grid and legend; the figure written atomically as a PNG at ``path`` and closed. True."""
    import matplotlib.pyplot as plt

    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(path, lambda f: fig.savefig(f, format="png"))
    plt.close(fig)
    return True


PROFILE_METRICS = ("success_once", "coverage")  # [0, 1] scores: a performance profile each


def plot_profile(groups: list[Group], metric: str, path: str | Path, title: str) -> bool:
    """Performance profile of ``metric`` (Agarwal et al., 2021): per method (label), the fraction of its runs,
    pooled over the tasks, whose final score exceeds tau, for tau in [0, 1]; False when no run reports it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cvm_bench.suites.stats import performance_profile

    taus = np.linspace(0.0, 1.0, 101)
    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=100)
    drawn = 0
    for label in sorted({g.label for g in groups}):
        scores = {g.task: [float(v) for v in (r.metric(metric) for r in g.runs) if v is not None]
                  for g in groups if g.label == label}
        n = sum(len(v) for v in scores.values())
        if not n:
            continue
        ax.step(100 * taus, performance_profile(scores, taus), where="post", lw=1.8, label=f"{label} (n={n})")
        drawn += 1
    if not drawn:
        plt.close(fig)
        return False
    ax.set_xlabel(f"final {metric} tau (%)")
    ax.set_ylabel(f"fraction of runs with {metric} > tau", fontsize=9)
    ax.set_ylim(-0.02, 1.02)
    return _finish(fig, ax, title, path)


def make_profiles(groups: list[Group], out_dir: str | Path) -> list[PlotInfo]:
    """A performance profile per (suite, regime) and metric of PROFILE_METRICS, runs pooled over tasks."""
    out_dir = Path(out_dir)
    infos = []
    for suite, rf in sorted({(g.suite, g.reward_free) for g in groups}):
        gs = [g for g in groups if (g.suite, g.reward_free) == (suite, rf)]
        for metric in PROFILE_METRICS:
            name = f"{suite}{'-rf' if rf else ''}__profile__{metric}.png".replace("(", "").replace(")", "")
            title = (f"performance profile: {metric}" + (" (reward-free)" if rf else "")
                     + ("" if suite == ADHOC_SUITE else f" — suite {suite}"))
            if plot_profile(gs, metric, out_dir / name, title):
                infos.append(PlotInfo(out_dir / name, "", f"profile-{metric}", title, suite, rf))
    return infos


def make_plots(groups: list[Group], out_dir: str | Path) -> list[PlotInfo]:
    """Every metric of CURVES for every (suite, regime, task) that has it; returns the PNGs written."""
    out_dir = Path(out_dir)
    infos = []
    keys = sorted({(g.suite, g.reward_free, g.task) for g in groups}, key=lambda k: (k[0], k[1], task_sort_key(k[2])))
    for suite, rf, task in keys:
        gs = [g for g in groups if (g.suite, g.reward_free, g.task) == (suite, rf, task)]
        for metric in CURVES:
            name = f"{suite}{'-rf' if rf else ''}__{task}__{metric}.png".replace("(", "").replace(")", "")
            title = (f"{short_task(task)}: {metric}" + (" (reward-free)" if rf else "")
                     + ("" if suite == ADHOC_SUITE else f" — suite {suite}"))
            if plot_metric(gs, metric, out_dir / name, title):
                infos.append(PlotInfo(out_dir / name, task, metric, title, suite, rf))
    return infos
