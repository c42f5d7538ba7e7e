"""Counter-based random numbers in torch, on any device, equal to the host functions bit for bit.

A batched simulator cannot hold one generator per env, and a shared generator makes env i's
draws depend on which other envs reset with it. So every draw here is a pure function of
integers: ``splitmix64`` over (seed, counter) words, in int64 torch arithmetic (multiplication
wraps as on uint64; logical right shifts are masked arithmetic shifts).

- :func:`episode_seed` equals :func:`host_episode_seed` (the seed of env i's k-th episode of a run;
  ``cvm_bench.agents.env_worker.episode_seed``), computed on the env device with no host sync;
- :func:`uniforms` gives ``(B, K)`` float64 uniforms in [0, 1) from ``(B,)`` seeds: the draws of
  the room-coverage episode sampler (:mod:`cvm_bench.tasks.room_episodes`), the same on the CPU
  and on CUDA.

The host side, for everything else that seeds or saves RNGs (one place: trainers, evaluation, the
CPU env workers and the intrinsic methods use these, never the RNG APIs directly):

- :func:`host_episode_seed`, :func:`worker_seed`, :func:`batch_seed` (numpy; the CPU envs' seeds),
  :func:`derive_seed` (independent streams of a run: policy sampling, each evaluation);
- :func:`seed_globals`, :func:`rng_state` / :func:`set_rng_state` (Python's, numpy's, torch's CPU and
  CUDA RNG states, as a checkpoint field with ``portable=True``), :func:`isolated_rngs` (a block
  whose draws never reach the caller) and :func:`seeded` (initialisations from a seed).

Imports torch and numpy only.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

__all__ = ["PURPOSE_CODES", "batch_seed", "derive_seed", "episode_seed", "hash31", "host_episode_seed", "host_hash31",
           "isolated_rngs", "purpose_code", "rng_state", "seed_globals", "seeded", "set_rng_state", "splitmix64",
           "uniforms", "worker_seed"]

PURPOSE_CODES = {"train": 0, "eval": 1}
"""The purpose words of :func:`episode_seed` and their codes (``env_worker.PURPOSES`` is their order)."""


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
    """31-bit hash of int64 tensors (broadcast) -> int64 in [0, 2**31); equals :func:`host_hash31`."""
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


# ---------------------------------------------------------------------------------------------
# Host side: the same seeds in numpy, derived seeds, and the process-wide RNG states.
# Every module that seeds something or saves / restores RNG states uses these (trainers,
# evaluation, the CPU env workers, the intrinsic methods); nothing else calls the RNG
# state APIs of random / numpy / torch directly.
# ---------------------------------------------------------------------------------------------
_M64_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _np_splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on uint64 arrays (wrapping arithmetic): :func:`splitmix64` in numpy."""
    with np.errstate(over="ignore"):
        x = x + _M64_GOLDEN
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def host_hash31(*words) -> np.ndarray:
    """31-bit hash of integers or int arrays (broadcast) -> int64 array in [0, 2**31); equals :func:`hash31`."""
    h = np.zeros(np.broadcast(*[np.asarray(w) for w in words]).shape, dtype=np.uint64)
    for w in words:
        h = _np_splitmix64(h ^ np.asarray(w, dtype=np.int64).astype(np.uint64))
    return (h >> np.uint64(33)).astype(np.int64)  # 31 bits: what ManiSkill's own seeds use


def purpose_code(purpose: str) -> int:
    """The code of a purpose word (``PURPOSE_CODES``); ValueError naming the valid words."""
    if purpose not in PURPOSE_CODES:
        raise ValueError(f"unknown purpose {purpose!r}; valid values: {', '.join(PURPOSE_CODES)}")
    return PURPOSE_CODES[purpose]


def host_episode_seed(run_seed: int, purpose: str, env_index, episode):
    """Seed in [0, 2**31) of env ``env_index``'s ``episode``-th episode (0-based) of a run, on the host.

    THE episode seed (``cvm_bench.agents.env_worker.episode_seed`` is this function); :func:`episode_seed`
    gives the same numbers on a torch device. A pure function of its arguments; ``env_index`` and
    ``episode`` may be int arrays (broadcast; returns an int64 array), else returns an int.
    ``purpose``: ``train``/``eval``.
    """
    code = purpose_code(purpose)
    for name, v in (("env_index", env_index), ("episode", episode)):
        if np.any(np.asarray(v) < 0):
            raise ValueError(f"episode_seed: {name}={v!r} must be >= 0")
    out = host_hash31(run_seed, code, env_index, episode)
    return int(out) if out.ndim == 0 else out


def worker_seed(run_seed: int, purpose: str, env_index: int) -> int:
    """Seed of CPU env ``env_index``'s private python/numpy/torch generators (distinct from episode seeds)."""
    return int(host_hash31(run_seed, 16 + purpose_code(purpose), env_index))


def batch_seed(seeds) -> int:
    """One seed in [0, 2**31) from a set of episode seeds (order-independent; no Python loop)."""
    seeds = np.atleast_1d(np.asarray(seeds))
    mixed = np.bitwise_xor.reduce(_np_splitmix64(np.asarray(seeds, dtype=np.int64).astype(np.uint64)))
    return int(host_hash31(mixed.astype(np.int64), len(seeds)))


def derive_seed(*ints: int) -> int:
    """A 31-bit seed derived from integers: an independent stream per tuple (``(seed, 1)``: PPO's policy
    sampling and minibatch order, ``(seed, 2, iteration)``: an evaluation's draws, ...)."""
    return int(np.random.SeedSequence([int(i) & 0xFFFFFFFF for i in ints]).generate_state(1)[0] % (2**31 - 1))


def seed_globals(seed: int) -> None:
    """Seed Python's ``random``, numpy's global RNG and torch's (CPU and every CUDA device) with ``seed``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state(portable: bool = False, cuda: bool = True) -> dict[str, Any]:
    """The process-wide RNG states: ``{"python", "numpy", "torch"[, "cuda"]}`` (``cuda``: every CUDA
    device's, ``[]`` without CUDA).

    ``portable=True``: numpy's state as a tuple holding an int64 tensor, so that the dict is a
    checkpoint field ``torch.load(weights_only=True)`` reads back; otherwise numpy's own tuple (cheaper:
    the CPU env workers swap states around every env call).
    """
    state: dict[str, Any] = {"python": random.getstate(), "numpy": np.random.get_state(),
                             "torch": torch.get_rng_state()}
    if portable:
        name, keys, pos, has_gauss, cached = state["numpy"]
        state["numpy"] = (name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached))
    if cuda:
        state["cuda"] = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned (either form); a missing key leaves that RNG as it is."""
    if "python" in state:
        version, internal, gauss = state["python"]
        random.setstate((version, tuple(internal), gauss))  # tuple: a checkpoint may hold a list
    if "numpy" in state:
        name, keys, pos, has_gauss, cached = state["numpy"]
        if isinstance(keys, torch.Tensor):
            keys = keys.numpy().astype(np.uint32)
        np.random.set_state((name, keys, pos, has_gauss, cached))
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@contextlib.contextmanager
def isolated_rngs(cuda: bool = True) -> Iterator[None]:
    """Run the block with the process-wide RNGs saved and restored on exit (``cuda``: also every CUDA
    device's): what the block draws, or what a library reseeds inside it, never reaches the caller."""
    saved = rng_state(cuda=cuda)
    try:
        yield
    finally:
        set_rng_state(saved)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run the block with torch's global RNG seeded from ``seed``, its state restored on exit: network
    initialisations drawn from ``seed`` without advancing the caller's torch RNG. ``torch.manual_seed`` seeds the
    CUDA generators too: their states are saved and restored as well (where CUDA is initialised), so the block
    leaves every generator as it found it."""
    saved = torch.get_rng_state()
    cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
    saved_cuda = torch.cuda.get_rng_state_all() if cuda else None
    try:
        torch.manual_seed(int(seed))
        yield
    finally:
        torch.set_rng_state(saved)
        if saved_cuda is not None:
            torch.cuda.set_rng_state_all(saved_cuda)
