"""Normalised scores: each task's two reference points, measured with the project's own tools and shipped as data.

    success:   a uniformly random policy = 0, the task's scripted solver = 100
    coverage:  a uniformly random policy = 0, the scripted explorer (room coverage's solver) = 100

A normalised score is ``(x - random) / (reference - random)`` (shown x 100); it can exceed 100 or fall below 0.
Reference points belong to a *setting*: the task, the simulator and the evaluation env's kwargs (horizon,
layout, control mode): a run is normalised only by points of its own setting. ``cvm-bench normalize SUITE``
measures them for every task of a suite under the suite's evaluation settings:

- the random policy plays ``episodes`` evaluation episodes exactly as a trained policy is evaluated
  (``Evaluator.play(uniform_random=True)``: the evaluation envs, seeds and fixed horizon of the run's config);
- the solver plays ``episodes`` episodes (reset seeds 0..episodes-1) on one env of the same task, simulator and
  env kwargs plus the solver's own (its control mode, ``state`` observations: it is privileged); its success is
  success once, its coverage the coverage when its episode ends (success or the horizon).

The package ships the points of its suites in ``cvm_bench/suites/normalization.json`` (each entry with the
command that measured it, the versions and the machine); ``cvm-bench leaderboard --points FILE`` adds a user's.
"""

from __future__ import annotations

import json
import math
import platform
import time
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from cvm_bench.suites.results import SUMMARY_KEYS, RunRecord

FORMAT = "cvm-bench-normalization"
VERSION = 1
SHIPPED = "normalization.json"  # cvm_bench/suites/normalization.json
NORMALIZED_METRICS = {"success_once": "solver", "coverage": "explorer"}  # metric -> its 100 point


def simulator_of(config: dict[str, Any]) -> str:
    """The simulator family of a run config (as ``RunRecord.simulator`` names it)."""
    return RunRecord(path=Path("."), config=config, final=None).simulator


def setting_of(config: dict[str, Any]) -> dict[str, Any]:
    """The setting of a run config: task, simulator and the evaluation env's kwargs (env_kwargs + eval_env_kwargs)."""
    env = {**(config.get("env_kwargs") or {}), **(config.get("eval_env_kwargs") or {})}
    return {"task": config["task"], "simulator": simulator_of(config), "env_kwargs": env}


def _key(setting: dict[str, Any]) -> str:
    return json.dumps(setting, sort_keys=True, default=str)


# ------------------------------------------------------------------------------------------ the data
def check_points_file(data: Any, source: str) -> list[dict[str, Any]]:
    """The entries of a points file; ValueError naming ``source`` and the entry for a malformed one."""
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("entries"), list):
        raise ValueError(f"{source}: not a cvm-bench normalization file (format {FORMAT!r} with 'entries')")
    for i, e in enumerate(data["entries"]):
        ok = isinstance(e, dict) and isinstance(e.get("setting"), dict) and {"task", "simulator", "env_kwargs"} <= set(
            e["setting"])
        for metric, top in NORMALIZED_METRICS.items():
            pts = e.get(metric) if isinstance(e, dict) else None
            if pts is None:
                continue
            ok = ok and isinstance(pts, dict) and all(
                isinstance(pts.get(k), (int, float)) and not isinstance(pts.get(k), bool) and math.isfinite(pts[k])
                for k in ("random", top))
        if not ok:
            raise ValueError(f"{source}: entries[{i}] must hold 'setting' (task, simulator, env_kwargs) and, per "
                             f"metric, finite 'random' and reference points ({NORMALIZED_METRICS})")
    return data["entries"]


def load_points(extra: Iterable[str | Path] = ()) -> list[dict[str, Any]]:
    """The shipped entries, then those of each ``extra`` file (a later entry of a setting replaces an earlier)."""
    path = resources.files("cvm_bench.suites") / SHIPPED
    entries = check_points_file(json.loads(path.read_text()), f"cvm_bench/suites/{SHIPPED}") if path.is_file() else []
    for p in extra:
        try:
            data = json.loads(Path(p).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
        entries = [*entries, *check_points_file(data, str(p))]
    by_key: dict[str, dict] = {}
    for e in entries:
        by_key[_key(e["setting"])] = e
    return list(by_key.values())


def points_for(config: dict[str, Any], entries: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The entry of ``config``'s setting, or None."""
    want = _key(setting_of(config))
    return next((e for e in entries if _key(e["setting"]) == want), None)


def normalized(value: float | None, metric: str, entry: dict[str, Any] | None) -> float | None:
    """``(value - random) / (reference - random)``; None without a value, the entry's points, or a spread."""
    if value is None or entry is None or not isinstance(entry.get(metric), dict):
        return None
    pts = entry[metric]
    lo, hi = pts["random"], pts[NORMALIZED_METRICS[metric]]
    return (value - lo) / (hi - lo) if hi - lo > 1e-9 else None


def normalize_records(records: Sequence[RunRecord], entries: Sequence[dict[str, Any]]) -> tuple[
        list[RunRecord], list[str]]:
    """(copies of ``records`` whose final success and coverage are normalised scores (a fraction: 1 = the
    reference point), the settings (one line each) that have no points: their runs keep no such metric)."""
    out = []
    for r in records:
        if r.final is None:
            out.append(r)
            continue
        entry = points_for(r.config, entries)
        final = dict(r.final)
        for metric in NORMALIZED_METRICS:
            summary = SUMMARY_KEYS.get(metric, metric)  # final.json's summary key of the metric
            raw = r.metric(metric)
            if raw is None:
                continue
            v = normalized(raw, metric, entry)
            final[f"eval/{metric}"] = v
            final[summary] = v
        out.append(RunRecord(path=r.path, config=r.config, final=final, bench=r.bench, embedded=r.embedded))
    missing = sorted({m for metric in NORMALIZED_METRICS for m in missing_settings(records, entries, metric)})
    return out, missing


def missing_settings(records: Sequence[RunRecord], entries: Sequence[dict[str, Any]], metric: str) -> list[str]:
    """One line per setting of the finished ``records`` that report ``metric`` but have no points for it."""
    out = {}
    for r in records:
        if r.final is None or r.metric(metric) is None:
            continue
        entry = points_for(r.config, entries)
        if normalized(0.0, metric, entry) is None:
            s = setting_of(r.config)
            out[_key(s)] = f"{s['task']} ({s['simulator']}, env_kwargs {json.dumps(s['env_kwargs'], sort_keys=True)})"
    return sorted(out.values())


# ------------------------------------------------------------------------------------------ measuring
def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def measure(config: dict[str, Any], episodes: int = 20, progress: bool = False) -> dict[str, Any]:
    """The reference points of ``config``'s setting (see the module docstring): an entry of the points file."""
    import gymnasium as gym
    import torch

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.agents.evaluation import Evaluator
    from cvm_bench.tasks.solutions import get_solver

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    cfg = TrainConfig.from_dict({**config, "eval_episodes": episodes})
    setting = setting_of(config)
    t0 = time.perf_counter()
    ev = Evaluator(cfg)
    try:
        rand, _ = ev.play(None, episodes, uniform_random=True)
    finally:
        ev.close()
    t_random = time.perf_counter() - t0
    solve_episode, solver_kwargs = get_solver(cfg.task)
    backend = "torch" if cfg.sim_backend == "torch" else "cpu"
    kw = {**solver_kwargs, **setting["env_kwargs"], "obs_mode": "state", "sim_backend": backend}
    if backend == "torch":
        kw = {"device": "cpu", **kw, "auto_reset": False}
    env = gym.make(cfg.task, num_envs=1, **kw)
    t1 = time.perf_counter()
    try:
        with torch.no_grad():
            results = [solve_episode(env, s) for s in range(episodes)]
    finally:
        env.close()
    t_solver = time.perf_counter() - t1
    entry: dict[str, Any] = {"setting": setting, "episodes": episodes,
                             "success_once": {"random": rand.get("eval/success_once"),
                                              "solver": _mean([float(bool(r["success"])) for r in results])}}
    cov = [float(r["coverage"]) for r in results if r.get("coverage") is not None]
    if rand.get("eval/coverage") is not None and cov:
        entry["coverage"] = {"random": rand["eval/coverage"], "explorer": _mean(cov)}
    entry["seconds"] = {"random": round(t_random, 1), "solver": round(t_solver, 1)}
    return entry


def measure_suite(suite, episodes: int = 20, tasks: Sequence[str] | None = None, progress: bool = False,
                  source: str | None = None) -> list[dict[str, Any]]:
    """One entry per distinct setting of ``suite``'s runs (optionally only ``tasks``); ``source``: how the suite was
    named on the command line (its entries' ``command``; default its name)."""
    from cvm_bench import __version__

    seen: dict[str, dict[str, Any]] = {}
    for spec in suite.runs():
        if tasks and spec.task not in tasks:
            continue
        key = _key(setting_of(spec.config))
        if key not in seen:
            seen[key] = spec.config
    if tasks:
        unknown = sorted(set(tasks) - {c["task"] for c in seen.values()})
        if unknown:
            raise ValueError(f"--tasks {unknown} not in suite {suite.name!r}; its tasks: {', '.join(suite.tasks)}")
    out = []
    for config in seen.values():
        entry = measure(config, episodes, progress)
        entry["command"] = (f"cvm-bench normalize {source or suite.name} --episodes {episodes}"
                            + (f" --tasks {','.join(tasks)}" if tasks else ""))
        entry["versions"] = {"cvm_bench": __version__, "python": platform.python_version()}
        entry["machine"] = f"{platform.machine()}, {__import__('os').cpu_count()} CPUs"
        out.append(entry)
        if progress:
            print(f"{config['task']}: {json.dumps({k: entry[k] for k in ('success_once', 'coverage') if k in entry})}",
                  flush=True)
    return out


def merge_into(path: str | Path, entries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """``path``'s points file with ``entries`` added (replacing those of the same setting); written atomically."""
    from cvm_bench.io import atomic_write_json

    path = Path(path)
    old: list[dict[str, Any]] = []
    if path.exists():
        try:
            old = check_points_file(json.loads(path.read_text()), str(path))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e}); choose another --out") from None
    by_key = {_key(e["setting"]): e for e in old}
    for e in entries:
        by_key[_key(e["setting"])] = e
    data = {"format": FORMAT, "version": VERSION,
            "doc": "reference points of normalised scores (cvm_bench/suites/normalize.py): random policy = 0, "
                   "scripted solver = 100 (success), scripted explorer = 100 (coverage), per setting",
            "entries": sorted(by_key.values(), key=_key)}
    atomic_write_json(path, data)
    return data
