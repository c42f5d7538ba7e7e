"""Fixture run directories in the layout ``cvm_bench.training.train`` writes (see the contracts)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def write_run(root: Path, task: str, method: str, seed: int, success: float, *, coverage: float | None = None,
              sps: float = 1000.0, label: str | None = None, suite: str | None = None, curve_len: int = 5,
              cpu_s: float | None = None, old_final_keys: bool = False, **config) -> Path:
    """A finished run folder: config.json, metrics.jsonl (``curve_len`` rows), final.json [, bench.json].

    ``old_final_keys``: final.json as older trainers wrote it (top-level ``logdet_growth``/``drift``).
    """
    d = Path(root) / f"{task}__{label or method}__s{seed}"
    d.mkdir(parents=True)
    cfg = {"task": task, "method": method, "seed": seed, "total_steps": 1000, "num_envs": 2,
           "reward_free": False, "ext_coef": 1.0, "int_coef": 1.0, "method_kwargs": {}, "env_kwargs": {},
           "checkpoint_every": 0, "eval_episodes": 4, "versions": {"torch": "x"}, "git_commit": "abc",
           "hardware": {"cpu": "test"}}
    cfg.update(config)
    (d / "config.json").write_text(json.dumps(cfg))
    with open(d / "metrics.jsonl", "w") as f:
        for i in range(curve_len):
            frac = (i + 1) / curve_len
            row = {"iteration": i, "env_steps": int(cfg["total_steps"] * frac), "time_s": float(i),
                   "charts/SPS": sps, "train/success_once": success * frac, "train/return": frac,
                   "intrinsic/logdet": 3.0 * frac, "intrinsic/drift": 0.1 * (1 - frac)}
            if coverage is not None:
                row["train/coverage"] = coverage * frac
            f.write(json.dumps(row) + "\n")
    final = {"task": task, "method": method, "seed": seed, "total_steps": cfg["total_steps"],
             "env_steps": cfg["total_steps"], "success_rate": success, "success_at_end": success,
             "coverage": coverage, "return": 1.0, "sps": sps, "wall_time_s": 1.0,
             "intrinsic/logdet_growth": 3.0, "intrinsic/drift": 0.0, "config_hash": "0" * 16}
    if old_final_keys:
        final["logdet_growth"], final["drift"] = final.pop("intrinsic/logdet_growth"), final.pop("intrinsic/drift")
    (d / "final.json").write_text(json.dumps(final))
    if cpu_s is not None:  # the runner's usage.json
        (d / "usage.json").write_text(json.dumps({"segments": [], "wall_s": 1.0, "cpu_s": cpu_s,
                                                  "env_steps": cfg["total_steps"]}))
    if label is not None or suite is not None:
        (d / "bench.json").write_text(json.dumps({"suite": suite or "test", "entry": label or method,
                                                  "label": label or method}))
    return d


@pytest.fixture
def make_run():
    return write_run
