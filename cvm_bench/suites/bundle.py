"""Results bundles: every finished run of a results folder in one JSON file (``cvm-bench export DIR``), which
the leaderboard and the report read like the folder itself; and the reference results shipped with the
package (``cvm-bench leaderboard DIR --reference quick``).

A bundle is ``{"format": "cvm-bench-results", "version": 1, "source": ..., "runs": [run, ...]}`` with, per
run, its folder's name relative to the exported folder (``run``), ``config`` (config.json), ``final``
(final.json), ``bench`` (bench.json or null), ``usage`` (the runner's usage.json or null) and ``curves``
(metrics.jsonl as {key: values}, null where a row lacks the key). Every run of a bundle passes the checks
of a run folder (``results.check_record``); a bad one is named as ``FILE: runs[i] (RUN)``. A bundle may be
gzip-compressed (``export --out FILE.json.gz``; read by its first bytes), as a large shipped reference may be.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path
from typing import Any

from cvm_bench.suites import results
from cvm_bench.suites.results import (
    BUNDLE_FORMAT,
    BUNDLE_VERSION,
    LoadResult,
    RecordError,
    RunRecord,
    load_bundle,
)

__all__ = ["BUNDLE_FORMAT", "BUNDLE_VERSION", "ReferenceError", "check_against_reference", "export", "load_bundle",
           "load_reference", "place_against_reference", "reference_names"]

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


REFERENCE_SUFFIXES = (".json", ".json.gz")  # a shipped reference: NAME.json, or gzip-compressed NAME.json.gz


def _reference_files() -> dict[str, Path]:
    folder = resources.files("cvm_bench.suites") / "reference"
    if not folder.is_dir():
        return {}
    out = {}
    for p in folder.iterdir():
        for suffix in REFERENCE_SUFFIXES:
            if p.name.endswith(suffix):
                out[p.name[:-len(suffix)]] = Path(str(p))
    return out


def reference_names() -> list[str]:
    """The reference results shipped with the package (``cvm_bench/suites/reference/<name>.json[.gz]``)."""
    return sorted(_reference_files())


def load_reference(name: str) -> LoadResult:
    files = _reference_files()
    if name not in files:
        raise ValueError(f"unknown reference {name!r}; shipped references: {', '.join(sorted(files)) or 'none'}")
    return load_bundle(files[name])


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
