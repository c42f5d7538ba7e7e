"""Checkpoint files of a run directory, and the one configuration check of a resume.

A checkpoint (``checkpoints/ckpt_XXXXXX.pt``, written atomically) is::

    {"format": "cvm-bench-checkpoint", "version": 3,
     "config": asdict(cfg), "config_hash": cfg.config_hash(),   # the loop's: checked once, for every trainer
     "trainer": trainer.state_dict()}                           # a Trainer's own state

Version 2 files (written before the loop owned the configuration) hold ``config`` and
``config_hash`` inside ``trainer``; they load the same.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.io import atomic_torch_save

CKPT_FORMAT = "cvm-bench-checkpoint"
CKPT_VERSION = 3
READABLE_VERSIONS = (2, 3)


def check_config(cfg: TrainConfig, saved_hash: str | None, saved_config: dict[str, Any] | None, what: str) -> None:
    """Raise ValueError ``"{what} a different configuration (fields differ: ...)"`` unless the stored run
    (``saved_hash`` and, when known, ``saved_config``: its fields) is of ``cfg``'s configuration.

    THE check of every resume (a checkpoint, a finished run). A hash that differs while no hashed
    field does is a hash from older code (``NOT_HASHED`` changed): the same configuration.
    """
    if saved_hash == cfg.config_hash():
        return
    changed = cfg.differences(saved_config) if isinstance(saved_config, dict) else None
    if changed == []:
        return
    raise ValueError(f"{what} a different configuration" + (f" (fields differ: {', '.join(changed)})" if changed else ""))


def checkpoint_paths(run_dir: str | Path) -> list[Path]:
    """``checkpoints/ckpt_XXXXXX.pt`` files of a run, oldest first."""
    d = Path(run_dir) / "checkpoints"
    return sorted(d.glob("ckpt_*.pt")) if d.is_dir() else []


def save_checkpoint(trainer, path: str | Path) -> None:
    """Write ``trainer.state_dict()`` (a ``Trainer``) with the format tag and its configuration to ``path``, atomically."""
    cfg = trainer.cfg
    atomic_torch_save({"format": CKPT_FORMAT, "version": CKPT_VERSION, "config": asdict(cfg),
                       "config_hash": cfg.config_hash(), "trainer": trainer.state_dict()}, Path(path))


def _read(path: Path) -> dict[str, Any]:
    """The checkpoint's dict; ValueError naming the file if truncated, foreign or of an unreadable version."""
    try:
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001
            if "Weights only load failed" not in str(e):
                raise
            ckpt = torch.load(path, map_location="cpu", weights_only=False)  # own run dir: trusted objects
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"checkpoint {path} is truncated or not a checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"checkpoint {path} is not a cvm-bench training checkpoint (no {CKPT_FORMAT!r} format tag)")
    if ckpt.get("version") not in READABLE_VERSIONS:
        raise ValueError(f"checkpoint {path} has format version {ckpt.get('version')!r}; this trainer reads "
                         f"{', '.join(map(str, READABLE_VERSIONS))}")
    return ckpt


def load_checkpoint(path: str | Path, cfg: TrainConfig | None = None) -> dict[str, Any]:
    """The trainer state in a checkpoint file (for ``Trainer.load_state_dict``); ValueError naming the file
    if truncated, foreign or too old. ``cfg``: also ``check_config`` the checkpoint against it."""
    path = Path(path)
    return _trainer_state(_read(path), path, cfg)


def _trainer_state(ckpt: dict[str, Any], path: Path, cfg: TrainConfig | None) -> dict[str, Any]:
    state = ckpt["trainer"]
    if cfg is not None:
        saved = ckpt if "config_hash" in ckpt else state  # version 2: inside the trainer's state
        check_config(cfg, saved.get("config_hash"), saved.get("config"), f"checkpoint {path.name} was written by")
    return state


def newest_intact_checkpoint(run_dir: Path, cfg: TrainConfig) -> dict[str, Any] | None:
    """The trainer state of the newest loadable checkpoint of a run (a warning per unreadable newer one),
    checked against ``cfg``; None if there is none.

    ValueError naming every file when checkpoints exist but none can be read, and when the newest
    readable one is of another configuration.
    """
    paths = checkpoint_paths(run_dir)
    errors = []
    for path in reversed(paths):
        try:
            ckpt = _read(path)
        except ValueError as e:
            errors.append(str(e))
            continue
        for msg in errors:
            warnings.warn(f"{msg}; resuming from the older {path.name}", stacklevel=2)
        return _trainer_state(ckpt, path, cfg)
    if errors:
        raise ValueError("; ".join(errors))
    return None
