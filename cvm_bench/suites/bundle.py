"""Results bundles: every finished run of a results folder in one JSON file (``cvm-bench export DIR``), which
the leaderboard and the report read like the folder itself; and the reference results shipped with the
package (``cvm-bench leaderboard DIR --reference quick``).

A bundle is ``{"format": "cvm-bench-results", "version": 1, "source": ..., "runs": [run, ...]}`` with, per
run, its folder's name relative to the exported folder (``run``), ``config`` (config.json), ``final``
(final.json), ``bench`` (bench.json or null), ``usage`` (the runner's usage.json or null) and ``curves``
(metrics.jsonl as {key: values}, null where a row lacks the key). Every run of a bundle passes the checks
of a run folder (``results.check_record``); a bad one is named as ``FILE: runs[i] (RUN)``.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path
from typing import Any

from cvm_bench.suites import results
from cvm_bench.suites.results import LoadResult, RecordError, RunRecord

__all__ = ["BUNDLE_FORMAT", "BUNDLE_VERSION", "ReferenceError", "check_against_reference", "export", "load_bundle",
           "load_reference", "place_against_reference", "reference_names"]

BUNDLE_FORMAT = "cvm-bench-results"
BUNDLE_VERSION = 1
YOURS = " (yours)"  # appended to the labels of a user's runs placed against a reference


class ReferenceError(results.PoolingError):
    """A user's run cannot be compared with the reference results (a config field differs)."""


def _json_curves(curves: dict[str, list[float]]) -> dict[str, list[float | None]]:
    return {k: [None if isinstance(v, float) and math.isnan(v) else v for v in vals] for k, vals in curves.items()}


def export(root: str | Path) -> dict[str, Any]:
    """The bundle of every finished run under ``root`` (its unreadable runs are left out: see ``errors``)."""
    root = Path(root)
    loaded = results.load_runs(root)
    runs = []
    for r in sorted(loaded.finished, key=lambda r: str(r.path)):
        usage = None
        if r.embedded is not None:
            usage = r.embedded.get("usage")
        elif (r.path / "usage.json").is_file():
            try:
                usage = json.loads((r.path / "usage.json").read_text())
            except (OSError, ValueError):
                usage = None
        try:
            curves = _json_curves(r.curves())
        except RecordError:
            curves = {}
        name = r.path.name if r.embedded is not None else r.path.relative_to(root).as_posix() if r.path != root \
            else r.path.name
        runs.append({"run": name, "config": r.config, "final": r.final, "bench": r.bench, "usage": usage,
                     "curves": curves})
    return {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "source": root.name, "runs": runs,
            "errors": [str(e) for e in loaded.errors]}


def load_bundle(path: str | Path) -> LoadResult:
    """A bundle file's runs as a :class:`~cvm_bench.suites.results.LoadResult` (a run folder's equivalent)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno}); a results "
                         f"bundle is written by `cvm-bench export DIR`") from None
    if not isinstance(data, dict) or data.get("format") != BUNDLE_FORMAT:
        raise ValueError(f"{path}: not a cvm-bench results bundle (its 'format' must be {BUNDLE_FORMAT!r}); "
                         f"give a results folder or a file written by `cvm-bench export DIR`")
    if data.get("version") != BUNDLE_VERSION:
        raise ValueError(f"{path}: results bundle version {data.get('version')!r}; this cvm-bench reads version "
                         f"{BUNDLE_VERSION}")
    runs = data.get("runs")
    if not isinstance(runs, list):
        raise ValueError(f"{path}: 'runs' must be a list, got {type(runs).__name__}")
    res = LoadResult()
    for i, run in enumerate(runs):
        where = f"{path}: runs[{i}]"
        if not isinstance(run, dict):
            res.errors.append(RecordError(where, f"must be an object, got {type(run).__name__}"))
            continue
        name = str(run.get("run", i))
        where = f"{where} ({name})"
        curves = run.get("curves") or {}
        if not isinstance(curves, dict) or not all(isinstance(v, list) for v in curves.values()):
            res.errors.append(RecordError(where, "'curves' must map keys to lists of numbers"))
            continue
        try:
            rec = results.check_record(Path(f"{path}::{name}"), run.get("config"), run.get("final"), run.get("bench"),
                                       f"{where} config", f"{where} final", f"{where} bench",
                                       embedded={"curves": curves, "usage": run.get("usage")})
        except RecordError as e:
            res.errors.append(e)
            continue
        res.records.append(rec)
    return res


def reference_names() -> list[str]:
    """The reference results shipped with the package (``cvm_bench/suites/reference/<name>.json``)."""
    folder = resources.files("cvm_bench.suites") / "reference"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json")) if folder.is_dir() else []


def load_reference(name: str) -> LoadResult:
    names = reference_names()
    if name not in names:
        raise ValueError(f"unknown reference {name!r}; shipped references: {', '.join(names) or 'none'}")
    return load_bundle(Path(str(resources.files("cvm_bench.suites") / "reference" / f"{name}.json")))


# config fields a run may differ in from the reference's: the method's own, the seed, and bookkeeping
_FREE = frozenset({"method", "method_kwargs", "seed"}) | results.BOOKKEEPING_FIELDS


def check_against_reference(mine: list[RunRecord], reference: list[RunRecord]) -> None:
    """Raise :class:`ReferenceError` naming the run and the field when one of ``mine`` was configured otherwise
    than the reference's runs of its task (anything but the method, its kwargs, the seed and bookkeeping)."""
    by_task = {}
    for r in reference:
        by_task.setdefault(r.task, r)
    for r in mine:
        ref = by_task.get(r.task)
        if ref is None:
            raise ReferenceError(f"{r.path}: task {r.task!r} is not in the reference (its tasks: "
                                 f"{', '.join(sorted(by_task))})")
        for k in sorted(set(r.config) | set(ref.config)):
            if k in _FREE:
                continue
            if r.config.get(k) != ref.config.get(k):
                raise ReferenceError(f"{r.path}: config field {k!r} is {r.config.get(k)!r}, the reference's "
                                     f"{ref.config.get(k)!r}; only the method may differ")


def place_against_reference(mine: list[RunRecord], reference: list[RunRecord]) -> list[RunRecord]:
    """``mine`` checked against ``reference`` and moved into its suite (labels marked ``(yours)``), then the two."""
    check_against_reference(mine, reference)
    suite = reference[0].suite if reference else results.ADHOC_SUITE
    placed = [RunRecord(path=r.path, config=r.config, final=r.final,
                        bench={**(r.bench or {}), "suite": suite, "label": r.label + YOURS}, embedded=r.embedded)
              for r in mine]
    return placed + list(reference)
