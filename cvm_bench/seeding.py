"""Counter-based random numbers in torch, on any device, equal to the host functions bit for bit.

A batched simulator cannot hold one generator per env, and a shared generator makes env i's
draws depend on which other envs reset with it. So every draw here is a pure function of
integers: ``splitmix64`` over (seed, counter) words, in int64 torch arithmetic (multiplication
wraps as on uint64; logical right shifts are masked arithmetic shifts).

- :func:`episode_seed` equals :func:`cvm_bench.agents.env_worker.episode_seed` (the seed of env
  i's k-th episode of a run), computed on the env device with no host sync;
- :func:`uniforms` gives ``(B, K)`` float64 uniforms in [0, 1) from ``(B,)`` seeds: the draws of
  the room-coverage episode sampler (:mod:`cvm_bench.tasks.room_episodes`), the same on the CPU
  and on CUDA.

Imports torch only.
"""

from __future__ import annotations

import torch

__all__ = ["PURPOSE_CODES", "episode_seed", "hash31", "splitmix64", "uniforms"]

PURPOSE_CODES = {"train": 0, "eval": 1}
"""The purpose words of :func:`episode_seed` (the index in env_worker.PURPOSES)."""


def _signed(c: int) -> int:
    """A uint64 constant as the int64 with the same bits."""
    return c - (1 << 64) if c >= 1 << 63 else c


_GOLDEN = _signed(0x9E3779B97F4A7C15)
_M1 = _signed(0xBF58476D1CE4E5B9)
_M2 = _signed(0x94D049BB133111EB)


def _shr(x: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int64 bits (torch's >> is arithmetic: mask off the copied sign bits)."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """The splitmix64 finaliser on int64 tensors holding uint64 bits (wrapping arithmetic)."""
    x = x + _GOLDEN
    x = (x ^ _shr(x, 30)) * _M1
    x = (x ^ _shr(x, 27)) * _M2
    return x ^ _shr(x, 31)


def hash31(*words) -> torch.Tensor:
    """31-bit hash of int64 tensors (broadcast) -> int64 in [0, 2**31); equals env_worker._hash31."""
    tensors = [w for w in words if isinstance(w, torch.Tensor)]
    dev = tensors[0].device if tensors else None
    ws = [torch.as_tensor(w, dtype=torch.int64, device=dev) for w in words]
    h = torch.zeros(torch.broadcast_shapes(*[w.shape for w in ws]), dtype=torch.int64, device=dev)
    for w in ws:
        h = splitmix64(h ^ w)
    return _shr(h, 33)


def episode_seed(run_seed, purpose: str | int, env_index: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """(N,) int64 seeds of env ``env_index``'s ``episode``-th episode, on their device.

    The same numbers as ``cvm_bench.agents.env_worker.episode_seed(run_seed, purpose, i, k)``, so a
    ManiSkill env reset with that seed and the torch simulator's env i in episode k play the same
    episode. ``purpose``: ``"train"`` / ``"eval"`` or its code.
    """
    code = PURPOSE_CODES[purpose] if isinstance(purpose, str) else int(purpose)
    return hash31(run_seed, code, env_index, episode)


def uniforms(seeds: torch.Tensor, k: int, stream: int = 0) -> torch.Tensor:
    """(B, k) float64 uniforms in [0, 1) from (B,) int64 ``seeds``: draw j of a seed is a pure function of
    (seed, stream, j), 53 bits of splitmix64, identical on every device."""
    j = torch.arange(k, dtype=torch.int64, device=seeds.device)
    h = splitmix64(splitmix64(seeds.reshape(-1, 1).to(torch.int64) ^ _signed(0xD1B54A32D192ED03 + stream)) ^ j)
    return _shr(h, 11).to(torch.float64) * (2.0 ** -53)
