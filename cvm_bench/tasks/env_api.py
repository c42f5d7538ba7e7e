"""The arguments of ``reset`` and ``set_state_dict``, checked the same way on every task and both room-coverage
backends (SAPIEN-free): a ValueError that names the argument, the bad value and what is valid, where ManiSkill
would fail later with an AttributeError or a TypeError deep in its code.

ManiSkill's conventions: ``reset(seed=None | int | list of num_envs ints, options=None | dict)``, with
``options["env_idx"]`` the envs to reset; ``set_state_dict(state)`` takes what ``get_state_dict()`` returns
(nested dicts of (N, ...) tensors), rows of the envs ``env_idx`` when that is given.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from cvm_bench.devices import host_reads_free

__all__ = ["check_reset_args", "check_state_dict"]


def _is_int(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer))


def check_reset_args(env_name: str, num_envs: int, seed: Any, options: Any) -> None:
    """ValueError for a ``reset`` argument ManiSkill's convention does not allow (see the module docstring)."""
    if options is not None and not isinstance(options, Mapping):
        raise ValueError(f"{env_name}.reset(options={options!r}): options must be a dict (e.g. "
                         f"{{'env_idx': [0], 'reconfigure': True}}) or None, got {type(options).__name__}")
    if seed is not None:
        seeds = seed.tolist() if isinstance(seed, (np.ndarray, torch.Tensor)) else seed
        if isinstance(seeds, (list, tuple)):
            if not seeds or not all(_is_int(s) and s >= 0 for s in seeds):
                raise ValueError(f"{env_name}.reset(seed={seed!r}): a list of seeds must hold ints >= 0, one per env")
        elif not (_is_int(seeds) and seeds >= 0):
            raise ValueError(f"{env_name}.reset(seed={seed!r}): seed must be None, an int >= 0 or a list of "
                             f"num_envs={num_envs} ints, got {type(seed).__name__}")
    idx = None if options is None else options.get("env_idx")
    if idx is not None:
        try:
            rows = torch.as_tensor(idx).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            rows = None
        indices = rows is not None and not rows.is_floating_point() and rows.dtype != torch.bool
        if indices and not host_reads_free(rows.device):
            return  # an accelerator batch's auto-reset passes its done envs every few steps: values not read
        if not indices or rows.numel() == 0 or rows.min() < 0 or rows.max() >= num_envs:
            raise ValueError(f"{env_name}.reset(options={{'env_idx': {idx!r}}}): env_idx must hold env indices in "
                             f"[0, {num_envs})")


def _shape(v: Any) -> tuple[int, ...] | None:
    return tuple(v.shape) if isinstance(v, (torch.Tensor, np.ndarray)) else None


def check_state_dict(env_name: str, expected: Mapping, given: Any, rows: int | None = None, path: str = "state") -> None:
    """ValueError naming the key path and both shapes where ``given`` does not have the layout of ``expected`` (a
    ``get_state_dict()`` of the env): a missing or unknown key, or a tensor of another shape. ``rows``: the
    number of envs ``given`` holds (``len(env_idx)``), default the same as ``expected``."""
    if not isinstance(given, Mapping):
        raise ValueError(f"{env_name}.set_state_dict: {path} must be a dict like get_state_dict()'s, "
                         f"got {type(given).__name__}")
    missing = sorted(set(expected) - set(given))
    unknown = sorted(set(given) - set(expected))
    if missing or unknown:
        parts = ([f"lacks {missing}"] if missing else []) + ([f"has unknown keys {unknown}"] if unknown else [])
        raise ValueError(f"{env_name}.set_state_dict: {path} {' and '.join(parts)}; valid keys: {sorted(expected)}")
    for k, want in expected.items():
        got, where = given[k], f"{path}[{k!r}]"
        if isinstance(want, Mapping):
            check_state_dict(env_name, want, got, rows, where)
            continue
        ws = _shape(want)
        if ws is None:
            continue
        gs = _shape(got)
        if gs is None:
            try:
                gs = tuple(torch.as_tensor(got).shape)
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(f"{env_name}.set_state_dict: {where} must be a tensor of shape {ws}, got "
                                 f"{type(got).__name__}") from None
        need = ws if rows is None or not ws else (rows, *ws[1:])
        if gs != need and not (rows is None and len(ws) >= 1 and gs == ws[1:] and ws[0] == 1):
            raise ValueError(f"{env_name}.set_state_dict: {where} has shape {gs}, expected {need}")
