"""The run loop: one training run into its run directory, for any ``Trainer`` (PPO online, SAC+BC offline).

``train(cfg, out_dir)`` writes (see ``docs/architecture.md``)::

    config.json          every TrainConfig field + versions, git commit, hardware
    metrics.jsonl        one JSON row per iteration (eval/* keys on evaluated iterations)
    tb/                  TensorBoard events of the same scalars (step axis: the trainer's env_steps)
    checkpoints/ckpt_XXXXXX.pt   the newest ``keep_checkpoints`` checkpoints (``training/checkpoints.py``)
    eval/episode_XXX.json        room-coverage records of the last evaluation
    final.json           the run's summary, written last

Checkpoints are taken every ``cfg.checkpoint_interval`` iterations and after the last one. A
checkpoint holds everything that decides the rest of the run (``Trainer.state_dict``: for PPO
networks, optimiser, intrinsic module, normaliser, the training envs' state, episode statistics,
every RNG), so ``train(..., resume=True)`` continues exactly where the checkpoint was taken;
``metrics.jsonl`` is cut back to it and TensorBoard purges the steps after it. Every file is
written atomically (``cvm_bench.io``).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.envs import resolve_sim_backend
from cvm_bench.agents.evaluation import Evaluator, describe_eval_schedule, eval_schedule
from cvm_bench.io import atomic_write_text
from cvm_bench.metrics import Metric
from cvm_bench.process import check_interrupted
from cvm_bench.training.checkpoints import (
    check_config,
    checkpoint_paths,
    newest_intact_checkpoint,
    save_checkpoint,
)
from cvm_bench.training.trainer import Trainer, check_regime_inputs, make_trainer


def run_metadata() -> dict[str, Any]:
    """Versions, git commit and hardware of this machine, stored in ``config.json`` (``config.RUN_METADATA``)."""
    import gymnasium

    versions = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
                "gymnasium": gymnasium.__version__}
    from importlib.metadata import PackageNotFoundError, version

    for mod, dist in (("mani_skill", "mani-skill"), ("sapien", "sapien"), ("cvm_bench", "cvm-bench")):
        try:  # the installed distribution's version: no import (a torch-simulator run never loads SAPIEN)
            versions[mod] = version(dist)
        except PackageNotFoundError:  # a missing optional package is just not reported
            versions[mod] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10,
        ).stdout.strip() or None
    except Exception:  # noqa: BLE001
        commit = None
    hardware = {"platform": platform.platform(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
                "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    return {"versions": versions, "git_commit": commit, "hardware": hardware}


def _read_rows(path: Path, max_iteration: int) -> list[str]:
    """The lines of ``metrics.jsonl`` up to ``max_iteration`` (a torn last line from a kill ends it)."""
    keep = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                if json.loads(line)["iteration"] <= max_iteration:
                    keep.append(line)
            except (json.JSONDecodeError, KeyError, TypeError):
                break
    return keep


def _stored_config(out: Path) -> dict[str, Any] | None:
    """The fields in a run directory's ``config.json``; None when it is missing or unreadable."""
    try:
        stored = json.loads((out / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return stored if isinstance(stored, dict) else None


def final_record(cfg: TrainConfig, trainer: Trainer, last_row: dict[str, Any],
                 metrics: Sequence[Metric] | None = None) -> dict[str, Any]:
    """The ``final.json`` content: the run's identity and timing, the summary keys (``success_rate``
    = ``eval/success_once``, ``success_at_end``, ``coverage``, ``return``), ``metrics``: the task's
    metric declarations (``Metric.to_dict()``; what the leaderboard builds its tables from), then
    every ``intrinsic/*`` and ``eval/*`` key of the last metrics row (and ``train/success_once``)
    as logged. ``metrics``: default the trainer's ``episode_metrics``, when it has them."""
    if metrics is None:
        metrics = trainer.episode_metrics
    final: dict[str, Any] = {
        "task": cfg.task, "method": cfg.method, "seed": cfg.seed, "total_steps": cfg.total_steps,
        "env_steps": trainer.env_steps,
        "success_rate": last_row.get("eval/success_once"),
        "success_at_end": last_row.get("eval/success_at_end"),
        "coverage": last_row.get("eval/coverage"),
        "return": last_row.get("eval/return"),
        "sps": trainer.env_steps / trainer.train_time_s if trainer.train_time_s > 0 else None,
        "wall_time_s": trainer.time_s,
        "config_hash": cfg.config_hash(),
    }
    if metrics is not None:
        final["metrics"] = [m.to_dict() for m in metrics]
    for k, v in last_row.items():
        if k.startswith(("intrinsic/", "eval/")) or k == "train/success_once":
            final[k] = v
    return final


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False, progress: bool = True) -> dict:
    """Train ``cfg`` into the run directory ``out_dir``; returns the ``final.json`` content.

    ``resume=True`` continues from the newest intact checkpoint in ``out_dir`` (or starts
    fresh when there is none); a finished run (``final.json`` exists) is returned as is.
    Without ``resume`` an existing run in ``out_dir`` is an error; so is resuming a run of another
    configuration (``check_config``). ``progress``: tqdm bars on stderr for training and
    evaluation, and the evaluation cost stated at the start.
    """
    out = Path(out_dir)
    final_path = out / "final.json"
    if not resume and (final_path.exists() or checkpoint_paths(out)):
        raise ValueError(f"run directory {out} already holds a run; pass resume=True (--resume) or choose another --out")
    check_regime_inputs(cfg)
    if resume and final_path.exists():
        try:
            final = json.loads(final_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{final_path} is not valid JSON ({e})") from None
        check_config(cfg, final.get("config_hash"), _stored_config(out), f"run directory {out} holds a finished run of")
        return final
    state = newest_intact_checkpoint(out, cfg) if resume else None
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    threads_before = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    elif resolve_sim_backend(cfg.sim_backend) == "cpu":
        torch.set_num_threads(1)
    trainer = evaluator = None
    try:
        trainer = make_trainer(cfg)
        evaluator = Evaluator(cfg)
        if state is not None:
            trainer.load_state_dict(state)
        else:
            meta = run_metadata()
            atomic_write_text(out / "config.json", json.dumps({**asdict(cfg), **meta}, indent=2, default=str) + "\n")
        return _run_loop(trainer, evaluator, out, progress)
    finally:
        if evaluator is not None:
            evaluator.close()
        if trainer is not None:
            trainer.close()
        torch.set_num_threads(threads_before)


def _run_loop(trainer: Trainer, evaluator: Evaluator, out: Path, progress: bool) -> dict:
    cfg = trainer.cfg
    metrics_path = out / "metrics.jsonl"
    kept = _read_rows(metrics_path, trainer.iteration)
    atomic_write_text(metrics_path, "".join(line + "\n" for line in kept))
    last_row: dict[str, Any] = json.loads(kept[-1]) if kept else {}
    horizon = _eval_horizon(cfg, trainer)
    eval_episodes, eval_its = eval_schedule(cfg, horizon)
    check_env = getattr(trainer, "check_eval_env", None)  # offline: the dataset against the envs, before training
    if check_env is not None and eval_its and eval_episodes:
        check_env(evaluator.env_spec(eval_episodes))
    writer = bar = None
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        # drop events logged after the checkpoint by a killed run (the step axis is env_steps)
        writer = SummaryWriter(str(out / "tb"), purge_step=trainer.env_steps + 1)
    if progress:
        from tqdm import tqdm

        print(describe_eval_schedule(cfg, horizon), file=sys.stderr, flush=True)
        bar = tqdm(total=cfg.num_iterations * cfg.batch_size, initial=trainer.env_steps, unit="step",
                   unit_scale=True, desc=f"{cfg.task} {cfg.method} s{cfg.seed}", file=sys.stderr, dynamic_ncols=True)
    t_start = time.perf_counter()
    time_base = trainer.time_s
    try:
        with open(metrics_path, "a") as metrics_file:
            while trainer.iteration < cfg.num_iterations:
                check_interrupted()  # a Ctrl-C swallowed in a destructor (SAPIEN's teardown) still stops the run
                row = trainer.iterate()
                it = trainer.iteration
                _stop_if_diverged(trainer, out, it)  # before anything of the iteration is written
                records: list[dict] = []
                if it in eval_its:
                    ev, records = evaluator.play(trainer.actor, eval_episodes, it, progress=progress)
                    row.update(ev)
                trainer.time_s = time_base + (time.perf_counter() - t_start)
                row["time_s"] = trainer.time_s
                metrics_file.write(json.dumps(row) + "\n")
                metrics_file.flush()
                last_row = row
                if writer is not None:
                    for k, v in row.items():
                        if "/" in k and isinstance(v, (int, float)):
                            writer.add_scalar(k, v, trainer.env_steps)
                    writer.flush()
                if it == cfg.num_iterations and records:
                    _save_records(out / "eval", records)
                if it % cfg.checkpoint_interval == 0 or it == cfg.num_iterations:
                    _checkpoint(trainer, out)
                if bar is not None:
                    bar.update(cfg.batch_size)
                    bar.set_postfix(_postfix(row), refresh=False)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    # a trainer without envs (offline) declares no metrics: the evaluation envs' are the task's
    final = final_record(cfg, trainer, last_row, trainer.episode_metrics or evaluator.metrics)
    atomic_write_text(out / "final.json", json.dumps(final, indent=2) + "\n")
    return final


def _stop_if_diverged(trainer: Trainer, out: Path, iteration: int) -> None:
    """DivergenceError naming the first non-finite quantity of the iteration (``trainer.nonfinite``, found by the
    divergence guard on the metrics row's host copy), the iteration and the newest checkpoint, which stays the
    newest: nothing of the diverged iteration is written."""
    bad = list(getattr(trainer, "nonfinite", None) or ())
    if not bad:
        return
    from cvm_bench.errors import DivergenceError

    ckpts = checkpoint_paths(out)
    raise DivergenceError(", ".join(bad), iteration, str(ckpts[-1]) if ckpts else None)


def _eval_horizon(cfg: TrainConfig, trainer: Trainer) -> int | None:
    """The evaluation envs' time limit: ``max_episode_steps`` of ``eval_env_kwargs`` / ``env_kwargs``,
    else the trainer's (its env's, or its dataset's; no registry look-up here, so a torch-sim run never
    imports ManiSkill for it)."""
    limit = {**cfg.env_kwargs, **cfg.eval_env_kwargs}.get("max_episode_steps")
    return int(limit) if limit is not None else trainer.max_episode_steps


def _postfix(row: dict[str, Any]) -> dict[str, str]:
    post = {"SPS": f"{row['charts/SPS']:.0f}"}
    for key, name, fmt in (("train/return", "ret", ".3g"), ("train/success_once", "succ", ".2f"),
                           ("train/coverage", "cov", ".3f")):
        if row.get(key) is not None:
            post[name] = format(row[key], fmt)
    return post


def _save_records(eval_dir: Path, records: list[dict]) -> None:
    eval_dir.mkdir(parents=True, exist_ok=True)
    for i, rec in enumerate(records):
        atomic_write_text(eval_dir / f"episode_{i:03d}.json", json.dumps(rec) + "\n")


def _checkpoint(trainer: Trainer, out: Path) -> None:
    d = out / "checkpoints"
    d.mkdir(parents=True, exist_ok=True)
    save_checkpoint(trainer, d / f"ckpt_{trainer.iteration:06d}.pt")
    for old in checkpoint_paths(out)[: -trainer.cfg.keep_checkpoints]:
        old.unlink(missing_ok=True)
