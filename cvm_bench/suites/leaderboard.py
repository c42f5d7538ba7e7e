"""Paper-style tables from run records: success (Table 2/3), coverage (Fig. 6/9), throughput (Table 4).

``build_tables(groups, throughput=...)`` turns pooled runs (``results.pool``)
into ``Table`` objects; ``render(tables, fmt)`` prints them as Markdown, CSV
(one tidy row per cell) or HTML. The metric tables are data: each metric the runs declare
(final.json's ``"metrics"``, see ``cvm_bench.metrics``) with ``table=True`` gets one, laid out by
``METRIC_TABLES`` (the paper's success and coverage tables) or ``metric_table_spec``'s default.
Methods are ranked by their mean over the task columns they have, in the metric's direction; the
best mean of each column is bold.
"""

from __future__ import annotations

import csv
import dataclasses
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cvm_bench.metrics import SUCCESS_METRICS, Metric
from cvm_bench.suites import normalize, stats
from cvm_bench.suites.results import ADHOC_SUITE, LEGACY_METRICS, Group, Stat, stat, union_metrics
from cvm_bench.suites.stats import Interval
from cvm_bench.tasks import cvm_task_ids, task_fact

BASELINE_METHOD = "ppo"  # plain PPO: the throughput baseline
# the plain learner's names (the intrinsic registry's NO_BONUS and its alias; named here, so that the tables never
# import the registry and torch; tests/suites/test_leaderboard.py holds the two together)
PLAIN_METHODS = ("ppo", "sac+bc")
FORMATS = ("md", "csv", "html")


def task_sort_key(task: str) -> tuple:
    """Columns in the paper's order (Table 2: :func:`cvm_bench.tasks.cvm_task_ids`), other tasks after, sorted."""
    order = cvm_task_ids()
    return (order.index(task), "") if task in order else (len(order), task)


def short_task(task: str) -> str:
    """A task's column name: its class's ``LEADERBOARD_COLUMN``, else its id."""
    return task_fact(task, "LEADERBOARD_COLUMN") or task


@dataclass
class Cell:
    """One table entry: a statistic shown as ``mean ± spread`` (``spread``: "std", "sem" or None)."""

    stat: Stat | None
    unit: str = "%"          # "%" (value already x100), "steps/s", "p" (a probability) or ""
    spread: str | None = "std"
    bold: bool = False
    show_n: bool = True      # append "(n=K)" when K differs from the table's usual seed count
    interval: Interval | None = None  # an aggregate with its confidence interval (then ``stat`` is None)

    def text(self, n_expected: int | None = None) -> str:
        if self.interval is not None:
            v = self.interval
            if self.unit == "%":
                return f"{100 * v.value:.1f}% [{100 * v.low:.1f}, {100 * v.high:.1f}]"
            return f"{v.value:.2f} [{v.low:.2f}, {v.high:.2f}]"
        s = self.stat
        if s is None:
            return "—"
        if self.unit == "%":
            body = f"{s.mean:.1f}%"
        elif self.unit == "steps/s":
            body = f"{s.mean:,.0f}" if abs(s.mean) >= 100 else f"{s.mean:.1f}"
        else:
            body = f"{s.mean:.3g}"
        spread = {"std": s.std, "sem": s.sem}.get(self.spread or "", None)
        if spread is not None:
            body += f" ± {spread:.1f}%" if self.unit == "%" else f" ± {spread:,.0f}" if self.unit == "steps/s" \
                else f" ± {spread:.2g}"
        if self.show_n and n_expected is not None and s.n != n_expected:
            body += f" (n={s.n})"
        return body


@dataclass
class Row:
    method: str
    cells: list[Cell]
    rank: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    sim: str | None = None  # the simulator(s) the row's runs trained on (the "Sim" column)
    marks: tuple[str, ...] = ()  # "privileged", "mixed versions": shown after the method (CSV: the marks column)

    @property
    def shown(self) -> str:
        """The method as the tables print it: with its marks in brackets."""
        return self.method + "".join(f" [{m}]" for m in self.marks)


@dataclass
class Table:
    key: str          # stable id, e.g. "success-quick"
    title: str
    caption: str
    columns: list[str]
    rows: list[Row]
    ranked: bool = True

    @property
    def n_expected(self) -> int | None:
        ns = [c.stat.n for r in self.rows for c in r.cells if c.stat is not None and c.show_n]
        return max(ns) if ns else None


def _bold_best(rows: list[Row], n_cols: int, higher_is_better: bool = True) -> None:
    for j in range(n_cols):
        vals = [r.cells[j].stat.mean for r in rows if r.cells[j].stat is not None]
        if len(vals) < 2:
            continue
        best = max(vals) if higher_is_better else min(vals)
        for r in rows:
            s = r.cells[j].stat
            if s is not None and math.isclose(s.mean, best, rel_tol=1e-12, abs_tol=1e-12):
                r.cells[j].bold = True


def _rank(rows: list[Row], n_cols: int, higher_is_better: bool = True) -> list[Row]:
    """Sort rows (best first) by ``extra["rank_by"]`` where every row has one (the IQM of its runs), else by the
    mean of their column means; set ``rank`` (ties share a rank)."""
    worst = -math.inf if higher_is_better else math.inf
    by_key = all(r.extra.get("rank_by") is not None for r in rows)

    def avg(r: Row) -> float:
        if by_key:
            return r.extra["rank_by"]
        vals = [c.stat.mean for c in r.cells[:n_cols] if c.stat is not None]
        return sum(vals) / len(vals) if vals else worst

    rows.sort(key=lambda r: (-avg(r) if higher_is_better else avg(r), r.method))
    prev, rank = None, 0
    for i, r in enumerate(rows):
        a = avg(r)
        if prev is None or not math.isclose(a, prev):
            rank = i + 1
        r.rank, prev = rank, a
    return rows


def _offline(groups: list[Group]) -> bool:
    """Whether the groups are offline-regime runs (the leaderboard never pools regimes)."""
    return any(g.regime == "offline" for g in groups)


def _suite_title(suite: str, reward_free: bool, groups: list[Group] = ()) -> str:
    where = "" if suite == ADHOC_SUITE else f"suite {suite!r}"
    regime = "reward-free" if reward_free else ""
    offline = "offline regime (SAC+BC on demonstrations)" if _offline(groups) else ""
    parts = [p for p in (where, offline, regime) if p]
    return f" ({', '.join(parts)})" if parts else ""


@dataclass(frozen=True)
class MetricTable:
    """How a declared metric (``cvm_bench.metrics.Metric``) becomes a table: data, one per metric.

    The metric gives the values (``RunRecord.metric``) and the direction (``higher_is_better``:
    ranking and bold); this gives the presentation. ``caption`` is formatted with ``which``
    (``Table 2``/``Table 3``), ``budget`` (the runs' budgets), ``unit`` (env steps or gradient
    updates), ``doc`` (the metric's), ``name`` and ``order`` ("higher" or "lower").
    """

    key: str                       # the table key's prefix: "<key>-<suite>-<sup|rf>"
    title: str
    caption: str
    scale: float = 1.0             # 100.0 for a fraction shown in percent
    unit: str = ""                 # the Cell unit: "%" or ""
    spread: str = "std"            # the task cells' spread: "std" or "sem"
    summary: str = "Average"       # the last column's header
    per_seed_summary: bool = False  # last column: mean over tasks per seed, then over seeds (± its spread);
    #                                 else the mean of the row's task columns
    all_tasks: bool = False        # a column for every task of the suite, not only the ones that report it


_GENERIC_CAPTION = ("{doc}: the final evaluation's `{name}` per run, mean ± std over seeds; {budget} {unit} per "
                    "run. Methods ranked by the IQM of all their runs ({order} is better; the last column is the "
                    "average over tasks); the best entry of each column is bold.")

METRIC_TABLES: dict[str, MetricTable] = {
    "success_once": MetricTable(
        key="success", title="Success rate", scale=100.0, unit="%", all_tasks=True,
        caption=("{which}-style: final-evaluation success rate (success once per episode), mean ± std over "
                 "seeds; {budget} {unit} per run. Methods ranked by the IQM of all their runs (the aggregate "
                 "table gives it with its confidence interval; the last column is the average over tasks); "
                 "the best entry of each column is bold.")),
    "coverage": MetricTable(
        key="coverage", title="Exploration coverage", scale=100.0, unit="%", spread="sem",
        summary="Mean over tiers", per_seed_summary=True,
        caption=("Fig. 6/9-style: map revealed (%) in the final evaluation, mean ± standard error over seeds; "
                 "the last column averages the tiers per seed (only seeds that ran every tier). Methods ranked by "
                 "the IQM of all their runs.")),
}
"""The paper's tables (Table 2/3, Fig. 6/9) by metric name; any other metric gets ``metric_table_spec``'s default."""


def metric_table_spec(metric: Metric) -> MetricTable:
    """The presentation of ``metric``'s table: the paper's (``METRIC_TABLES``), else its raw values, mean ± std."""
    if metric.name in METRIC_TABLES:
        return METRIC_TABLES[metric.name]
    return MetricTable(key=metric.name.replace("_", "-"), title=metric.doc or metric.name, caption=_GENERIC_CAPTION)


def _privileged_mark(groups: list[Group]) -> tuple[str, ...]:
    """("privileged",) if any run of these groups (one method's) trained on privileged observations, else ()."""
    return ("privileged",) if any(r.privileged for g in groups for r in g.runs) else ()


# row marks: "privileged" (trained on state observations, results.RunRecord.privileged), "mixed versions" (seeds
# under different software versions, results.version_mix)


def metric_table(groups: list[Group], suite: str, reward_free: bool, metric: Metric) -> Table | None:
    """The table of one declared metric over the suite's groups; None when no run reports it."""
    spec = metric_table_spec(metric)
    reporting = [g for g in groups if any(r.metric(metric.name) is not None for r in g.runs)]
    shown = groups if spec.all_tasks else reporting
    if not shown:
        return None
    tasks = sorted({g.task for g in shown}, key=task_sort_key)
    labels = sorted({g.label for g in shown})
    by = {(g.task, g.label): g for g in shown}
    rows = []
    for label in labels:
        cells = [Cell(by[(t, label)].metric_stat(metric.name, spec.scale) if (t, label) in by else None,
                      unit=spec.unit, spread=spec.spread) for t in tasks]
        if spec.per_seed_summary:
            # mean over tasks per seed, then over seeds (so its error bar is across runs, as in Fig. 6)
            per_seed: dict[int, list[float]] = {}
            for t in tasks:
                for r in by[(t, label)].runs if (t, label) in by else []:
                    if r.metric(metric.name) is not None:
                        per_seed.setdefault(r.seed, []).append(spec.scale * r.metric(metric.name))
            complete = [sum(v) / len(v) for v in per_seed.values() if len(v) == len(tasks)]
            cells.append(Cell(stat(complete), unit=spec.unit, spread=spec.spread))
        else:
            means = [c.stat.mean for c in cells if c.stat is not None]
            cells.append(Cell(Stat(mean=sum(means) / len(means), std=None, n=len(means)) if means else None,
                              unit=spec.unit, spread=None, show_n=False))
        sims = sorted({r.simulator for t in tasks if (t, label) in by for r in by[(t, label)].runs})
        pooled = [r.metric(metric.name) for t in tasks if (t, label) in by for r in by[(t, label)].runs]
        pooled = [float(v) for v in pooled if v is not None and math.isfinite(v)]
        rank_by = float(stats.iqm(np.asarray(pooled))) if pooled else None  # the IQM of every run of the row
        mixed = any(by[(t, label)].mixed_versions for t in tasks if (t, label) in by)
        marks = _privileged_mark([by[(t, label)] for t in tasks if (t, label) in by]) + (
            ("mixed versions",) if mixed else ())
        rows.append(Row(method=label, cells=cells, sim=", ".join(sims), extra={"rank_by": rank_by}, marks=marks))
    _rank(rows, len(tasks), metric.higher_is_better)
    _bold_best(rows, len(tasks) + 1, metric.higher_is_better)
    budget = sorted({g.runs[0].config.get("total_steps") for g in shown})
    caption = spec.caption.format(
        which="Table 3" if suite == "ablations" else "Table 2", budget=", ".join(f"{b:,}" for b in budget),
        unit="gradient updates" if _offline(shown) else "env steps", doc=metric.doc or metric.name,
        name=metric.name, order="higher" if metric.higher_is_better else "lower")
    return Table(
        key=f"{spec.key}-{suite}-{'rf' if reward_free else 'sup'}".replace("(", "").replace(")", ""),
        title=f"{spec.title}{_suite_title(suite, reward_free, groups)}",
        caption=caption,
        columns=[short_task(t) for t in tasks] + [spec.summary],
        rows=rows,
    )


AGGREGATE_METRICS = ("success_once", "coverage")  # the metrics whose scores lie in [0, 1]: aggregated over tasks
MIN_SEEDS = 3  # fewer runs per task than this: the aggregate table warns that its intervals mean little


def _is_ppo(g: Group) -> bool:
    """Runs of the plain learner (PPO online, SAC+BC offline)."""
    return all(r.method in PLAIN_METHODS for r in g.runs)


def _is_cvm(g: Group) -> bool:
    return all(r.method.startswith("cvm") for r in g.runs)


def aggregate_table(groups: list[Group], suite: str, reward_free: bool, metric: Metric,
                    n_resamples: int = stats.BOOTSTRAP_SAMPLES) -> Table | None:
    """Robust aggregates over tasks of one [0, 1] metric (``AGGREGATE_METRICS``): per method, the IQM, mean and
    optimality gap of all its runs with 95% stratified-bootstrap intervals (:mod:`cvm_bench.suites.stats`), and
    the probability that one of its runs beats one of plain PPO's and of the best baseline's (the method that is
    neither PPO nor a CVM variant with the highest IQM). Ranked by IQM; in every column, each entry whose
    interval overlaps the best entry's is bold. None when no run reports the metric."""
    if metric.name not in AGGREGATE_METRICS:
        return None
    reporting = [g for g in groups if any(r.metric(metric.name) is not None for r in g.runs)]
    if not reporting:
        return None
    tasks = sorted({g.task for g in reporting}, key=task_sort_key)
    labels = sorted({g.label for g in reporting})
    scores = {lab: {g.task: [float(v) for v in (r.metric(metric.name) for r in g.runs) if v is not None]
                    for g in reporting if g.label == lab} for lab in labels}
    agg = {lab: stats.aggregate(scores[lab], n_resamples) for lab in labels}
    labels = [lab for lab in labels if agg[lab]]
    sign = 1.0 if metric.higher_is_better else -1.0
    ppo = next((g.label for g in reporting if _is_ppo(g)), None)
    baselines = sorted({g.label for g in reporting if not _is_ppo(g) and not _is_cvm(g)} & set(labels),
                       key=lambda lab: (-sign * agg[lab]["iqm"].value, lab))
    best_base = baselines[0] if baselines else None
    rows = []
    for lab in labels:
        cells = [Cell(None, unit="%", interval=agg[lab][k]) for k in ("iqm", "mean", "optimality_gap")]
        for ref in (ppo, best_base):
            poi = stats.probability_of_improvement(scores[lab], scores[ref], n_resamples) if ref else None
            if poi is not None and not metric.higher_is_better:
                poi = Interval(1 - poi.value, 1 - poi.high, 1 - poi.low, poi.runs)
            cells.append(Cell(None, unit="p", interval=poi) if poi is not None else Cell(None))
        sims = sorted({r.simulator for g in reporting if g.label == lab for r in g.runs})
        marks = _privileged_mark([g for g in reporting if g.label == lab])
        rows.append(Row(method=lab, cells=cells, sim=", ".join(sims), extra={"rank_by": agg[lab]["iqm"].value},
                        marks=marks))
    _rank(rows, 1, metric.higher_is_better)
    # bold: every interval that overlaps the best one of its column (optimality gap: lower is better)
    for j, better in enumerate((sign, sign, -sign, 1.0, 1.0)):
        ivs = [(r, r.cells[j].interval) for r in rows if r.cells[j].interval is not None]
        if len(ivs) < 2:
            continue
        best = max(ivs, key=lambda x: better * x[1].value)[1]
        for r, iv in ivs:
            r.cells[j].bold = iv.overlaps(best)
    counts = [len([r for r in g.runs if r.metric(metric.name) is not None]) for g in reporting]  # per task, method
    runs_per_task = min(counts)
    spec = metric_table_spec(metric)
    warn = (f"WARNING: {runs_per_task} run(s) per task for some method: with fewer than {MIN_SEEDS} the intervals "
            f"say little. ") if runs_per_task < MIN_SEEDS else ""
    n_runs = sum(len(g.runs) for g in reporting)
    caption = (f"{warn}Aggregates over {len(tasks)} task(s) of the final evaluation's `{metric.name}` "
               f"({metric.doc or metric.name}): every run of a method pooled ({n_runs} runs in all, "
               f"{min(counts)}-{max(counts)} per task and method). IQM = interquartile mean; "
               f"optimality gap = mean shortfall from 100%; 95% stratified-bootstrap intervals in brackets "
               f"({n_resamples} bootstrap samples, runs resampled within each task). P(> X): the probability that "
               f"a run of the method beats a run of X on the same task, averaged over tasks"
               f"{f' (best baseline: {best_base})' if best_base else ''}. Ranked by IQM; bold: every entry whose "
               f"interval overlaps the best entry's.")
    return Table(
        key=f"aggregate-{spec.key}-{suite}-{'rf' if reward_free else 'sup'}".replace("(", "").replace(")", ""),
        title=f"{spec.title}, aggregate over tasks{_suite_title(suite, reward_free, groups)}",
        caption=caption,
        columns=["IQM", "Mean", "Optimality gap", f"P(> {ppo or BASELINE_METHOD})", "P(> best baseline)"],
        rows=rows,
    )


def success_table(groups: list[Group], suite: str, reward_free: bool) -> Table:
    """Final-evaluation success rate, mean ± std over seeds, per task (Table 2; Table 3 for ablation suites)."""
    return metric_table(groups, suite, reward_free, SUCCESS_METRICS[0])


def coverage_table(groups: list[Group], suite: str, reward_free: bool) -> Table | None:
    """Map revealed (%) per navigation tier, mean ± standard error over seeds, and the mean over tiers (Fig. 6/9)."""
    coverage = next(m for m in LEGACY_METRICS if m.name == "coverage")
    return metric_table(groups, suite, reward_free, coverage)


def throughput_table_from_json(data: dict, source: str = "") -> Table:
    """Table 4 from a ``cvm-bench throughput --json`` result (side-by-side measurement)."""
    methods = data["methods"]
    with_cpu = all("steps_per_cpu_s" in m for m in methods.values())
    one = lambda v, unit="%": Cell(None if v is None else Stat(mean=float(v), std=None, n=1),  # noqa: E731
                                   unit=unit, spread=None)
    rows = []
    for name, m in methods.items():
        cells = [one(m["steps_per_s"], "steps/s"), one(m.get("overhead_pct"))]
        if with_cpu:
            cells += [one(m["steps_per_cpu_s"], "steps/s"), one(m.get("overhead_cpu_pct"))]
        rows.append(Row(method=name, cells=cells))
    rows.sort(key=lambda r: (r.method != BASELINE_METHOD, -r.cells[0].stat.mean))
    where = f" ({source})" if source else ""
    reps = data.get("repeats", 1)
    return Table(
        key=f"throughput-{data.get('task', 'x')}",
        title=f"Throughput on {short_task(data.get('task', '?'))}{where}",
        caption=(f"Table 4-style: env steps/s of training, {data.get('steps', '?'):,} steps per method"
                 + (f", median of {reps} round-robin repeats" if reps > 1 else "")
                 + ", one method at a time in one invocation; overhead = (sps_ppo - sps) / sps_ppo."
                 + (" The CPU columns divide by the CPU seconds of each run's process tree (robust to other "
                    "jobs sharing the machine)." if with_cpu else "")),
        columns=["steps/s", "Overhead vs ppo"] + (["steps per CPU s", "CPU overhead"] if with_cpu else []),
        rows=rows, ranked=False,
    )


def throughput_table_from_runs(groups: list[Group], suite: str, reward_free: bool, task: str) -> Table | None:
    """Table 4-style from the training runs' own steps/s (runs may have shared the machine unevenly)."""
    gs = [g for g in groups if g.task == task]
    base = next((g for g in gs if g.runs[0].method == BASELINE_METHOD), None)
    if base is None or len(gs) < 2:
        return None
    base_sps = base.stat("sps")
    cpu = {g.label: stat(r.steps_per_cpu_s() for r in g.runs) for g in gs}
    with_cpu = all(v is not None and v.n == len(g.runs) for g, v in zip(gs, cpu.values()))
    rows = []
    for g in gs:
        s = g.stat("sps")
        ov = None if s is None or base_sps is None else Stat(
            mean=100.0 * (base_sps.mean - s.mean) / base_sps.mean, std=None, n=s.n)
        cells = [Cell(s, unit="steps/s", spread="std"), Cell(ov, spread=None)]
        if with_cpu:
            c, b = cpu[g.label], cpu[base.label]
            cells += [Cell(c, unit="steps/s", spread="std"),
                      Cell(Stat(mean=100.0 * (b.mean - c.mean) / b.mean, std=None, n=c.n), spread=None)]
        rows.append(Row(method=g.label, cells=cells))
    rows.sort(key=lambda r: (r.method != base.label, -(r.cells[0].stat.mean if r.cells[0].stat else 0)))
    unit, plain = ("gradient updates", "SAC+BC without a bonus") if _offline(groups) else ("env steps", "plain PPO")
    return Table(
        key=f"throughput-runs-{suite}-{task}".replace("(", "").replace(")", ""),
        title=f"Throughput on {short_task(task)}{_suite_title(suite, reward_free, groups)}",
        caption=(f"Table 4-style from the training runs: {unit}/s, mean ± std over seeds; overhead vs the "
                 f"`ppo` ({plain}) runs. Runs that shared a machine unevenly distort the wall-clock figures"
                 + (f"; the CPU columns ({unit} per CPU second of each run's process tree, evaluation "
                    "included) barely move with other load" if with_cpu else "")
                 + ". `cvm-bench throughput` measures one method at a time."),
        columns=["steps/s", "Overhead vs ppo"] + (["steps per CPU s", "CPU overhead"] if with_cpu else []),
        rows=rows, ranked=False,
    )


def load_throughput_files(root: str | Path) -> list[tuple[Path, dict]]:
    """Every ``throughput*.json`` under ``root`` written by ``cvm-bench throughput --out``."""
    out = []
    if not Path(root).is_dir():  # a results bundle holds runs only
        return out
    for p in sorted(Path(root).rglob("throughput*.json")):
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(data, dict) and isinstance(data.get("methods"), dict):
            out.append((p, data))
    return out


def _normalized_groups(groups: list[Group], points: list[dict]) -> list[Group]:
    """The groups with their runs' success and coverage as normalised scores (``suites/normalize.py``)."""
    return [dataclasses.replace(g, runs=normalize.normalize_records(g.runs, points)[0]) for g in groups]


NORM_NOTE = {"success_once": "random policy = 0, scripted solver = 100",
             "coverage": "random policy = 0, scripted explorer = 100"}


def build_tables(groups: list[Group], throughput: list[tuple[Path, dict]] = (), points: list[dict] | None = None,
                 normalized: bool = False) -> list[Table]:
    """Per (suite, regime), one table per declared metric with ``table=True`` (the runs' declarations,
    in order: success, then coverage for room coverage, then any other), then throughput tables.

    ``points``: normalised-score reference points (default the shipped ones, ``normalize.load_points()``).
    Aggregates over tasks of success and coverage use normalised scores wherever every task of the table has
    points of its setting (raw scores otherwise, said in the caption); ``normalized`` shows the per-task tables
    normalised too."""
    tables: list[Table] = []
    points = normalize.load_points() if points is None else points
    keys = sorted({(g.suite, g.reward_free) for g in groups})
    for suite, rf in keys:
        gs = [g for g in groups if g.suite == suite and g.reward_free == rf]
        norm = _normalized_groups(gs, points)
        for metric in union_metrics(r for g in gs for r in g.runs):
            if not metric.table:
                continue
            normable = metric.name in normalize.NORMALIZED_METRICS
            lacking = normalize.missing_settings([r for g in gs for r in g.runs], points, metric.name) if normable else []
            use_norm = normable and not lacking
            note = ""
            if normable:
                note = (f" Scores normalised per task ({NORM_NOTE[metric.name]}; reference points: "
                        f"`cvm-bench normalize`)." if use_norm else
                        f" Raw scores: no normalisation reference points for {'; '.join(lacking)} "
                        f"(measure them with `cvm-bench normalize SUITE`, pass them with --points).")
            per_task = metric_table(norm if normalized and use_norm else gs, suite, rf, metric)
            if per_task is not None and normalized and normable:
                if use_norm:
                    per_task.title += f" (normalised: {NORM_NOTE[metric.name]})"
                per_task.caption += note
            agg = aggregate_table(norm if use_norm else gs, suite, rf, metric)
            if agg is not None and normable:
                agg.caption += note
            for t in (per_task, agg):
                if t is not None:
                    tables.append(t)
    for path, data in throughput:
        tables.append(throughput_table_from_json(data, source=path.name))
    if not throughput:
        for suite, rf in keys:
            gs = [g for g in groups if g.suite == suite and g.reward_free == rf]
            for task in sorted({g.task for g in gs}, key=task_sort_key):
                t = throughput_table_from_runs(gs, suite, rf, task)
                if t is not None:
                    tables.append(t)
    return tables


def _has_sim(t: Table) -> bool:
    return any(r.sim for r in t.rows)


def _header(t: Table) -> list[str]:
    return (["Rank"] if t.ranked else []) + ["Method"] + (["Sim"] if _has_sim(t) else []) + t.columns


def render_md(tables: list[Table]) -> str:
    out = []
    for t in tables:
        n = t.n_expected
        out.append(f"### {t.title}\n\n{t.caption}\n")
        head = _header(t)
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "|".join("---:" if h == "Rank" else "---" for h in head) + "|")
        for r in t.rows:
            cells = [f"**{c.text(n)}**" if c.bold else c.text(n) for c in r.cells]
            lead = ([str(r.rank)] if t.ranked else []) + [r.shown] + ([r.sim or "—"] if _has_sim(t) else [])
            out.append("| " + " | ".join(lead + cells) + " |")
        out.append("")
    return "\n".join(out)


def render_csv(tables: list[Table]) -> str:
    """One tidy row per cell: table, rank, method, sim, column, mean, std, sem, n, unit, ci_low, ci_high, marks
    (``;``-separated: privileged, mixed versions)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["table", "rank", "method", "sim", "column", "mean", "std", "sem", "n", "unit", "ci_low", "ci_high",
                "marks"])
    fmt = lambda x: "" if x is None else f"{x:.6g}"  # noqa: E731
    for t in tables:
        for r in t.rows:
            for col, c in zip(t.columns, r.cells):
                s, iv = c.stat, c.interval
                if iv is not None:  # an aggregate: its value (x100 for percent, as the table prints it) and interval
                    k = 100.0 if c.unit == "%" else 1.0
                    w.writerow([t.key, r.rank if t.ranked else "", r.method, r.sim or "", col, fmt(k * iv.value),
                                "", "", iv.runs, c.unit, fmt(k * iv.low), fmt(k * iv.high), ";".join(r.marks)])
                    continue
                w.writerow([t.key, r.rank if t.ranked else "", r.method, r.sim or "", col,
                            fmt(s.mean if s else None), fmt(s.std if s else None), fmt(s.sem if s else None),
                            s.n if s else 0, c.unit, "", "", ";".join(r.marks)])
    return buf.getvalue()


def render_html_tables(tables: list[Table]) -> str:
    """The tables as HTML fragments: ``<table class="leaderboard" id=KEY>``, one ``<tr data-method>`` per method."""
    out = []
    for t in tables:
        n = t.n_expected
        e = html.escape
        out.append(f'<section class="table-section"><h3>{e(t.title)}</h3><p class="caption">{e(t.caption)}</p>')
        out.append(f'<table class="leaderboard" id="{e(t.key)}"><thead><tr>'
                   + "".join(f"<th>{e(h)}</th>" for h in _header(t)) + "</tr></thead><tbody>")
        for r in t.rows:
            tds = [f"<td>{r.rank}</td>"] if t.ranked else []
            tds.append(f'<td class="method">{e(r.shown)}</td>')
            if _has_sim(t):
                tds.append(f'<td class="sim">{e(r.sim or "—")}</td>')
            for c in r.cells:
                txt = e(c.text(n))
                tds.append(f'<td class="best"><b>{txt}</b></td>' if c.bold else f"<td>{txt}</td>")
            out.append(f'<tr data-method="{e(r.method)}">' + "".join(tds) + "</tr>")
        out.append("</tbody></table></section>")
    return "\n".join(out)


def render_html(tables: list[Table], title: str = "cvm-bench leaderboard") -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title></head>"
            f"<body><h1>{html.escape(title)}</h1>\n{render_html_tables(tables)}\n</body></html>\n")


def render(tables: list[Table], fmt: str) -> str:
    if fmt == "md":
        return render_md(tables)
    if fmt == "csv":
        return render_csv(tables)
    if fmt == "html":
        return render_html(tables)
    raise ValueError(f"unknown format {fmt!r} (valid: {', '.join(FORMATS)})")
