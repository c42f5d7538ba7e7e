"""The env side of the CPU vector envs: episode seeds, per-env generators, the worker wrapper.

``episode_seed(run_seed, purpose, i, k)`` is THE seed of env i's k-th episode (a pure function).
``make_cpu_env`` builds one CPU ManiSkill env as a gymnasium vector env worker runs it (in a
spawned process for ``AsyncVectorEnv``, in the trainer's process for ``SyncVectorEnv``):

    gym.make(task, num_envs=1, sim_backend="cpu")  -> FlattenRGBDObservationWrapper (images)
      -> FlattenActionSpaceWrapper (Dict of Box actions)  -> CPUGymWrapper(ignore_terminations)
      -> SeededEpisodes (seeded resets, private generators, replay)

``SeededEpisodes`` resets episode k with ``episode_seed(run_seed, purpose, index, k)``, also
when gymnasium's SAME_STEP auto-reset calls ``reset()``, and runs every env call under the env's
OWN python/numpy/torch generator states (seeded from ``(run_seed, purpose, index)``), so an
unseeded draw inside the env cannot read another env's or the trainer's generators: ``sync``
and ``async`` give the same numbers. It logs the actions since the episode's reset, so that
``replay_state()`` / ``apply_restore()`` rebuild the episode bit-exactly on the CPU sim.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import random
import signal
import sys
import warnings

import gymnasium as gym
import numpy as np
import torch

PURPOSES = ("train", "eval")
_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _u64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.int64).astype(np.uint64)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def _hash31(*words) -> np.ndarray:
    h = np.zeros(np.broadcast(*[np.asarray(w) for w in words]).shape, dtype=np.uint64)
    for w in words:
        h = _splitmix64(h ^ _u64(w))
    return (h >> np.uint64(33)).astype(np.int64)  # 31 bits: what ManiSkill's own seeds use


def _purpose_code(purpose: str) -> int:
    if purpose not in PURPOSES:
        raise ValueError(f"unknown purpose {purpose!r}; valid values: {', '.join(PURPOSES)}")
    return PURPOSES.index(purpose)


def episode_seed(run_seed: int, purpose: str, env_index, episode):
    """Seed in [0, 2**31) of env ``env_index``'s ``episode``-th episode (0-based) of a run.

    A pure function of its arguments; ``env_index`` and ``episode`` may be int arrays
    (broadcast; returns an int64 array), else returns an int. ``purpose``: ``train``/``eval``.
    """
    code = _purpose_code(purpose)
    for name, v in (("env_index", env_index), ("episode", episode)):
        if np.any(np.asarray(v) < 0):
            raise ValueError(f"episode_seed: {name}={v!r} must be >= 0")
    out = _hash31(run_seed, code, env_index, episode)
    return int(out) if out.ndim == 0 else out


def worker_seed(run_seed: int, purpose: str, env_index: int) -> int:
    """Seed of env ``env_index``'s private python/numpy/torch generators (distinct from episode seeds)."""
    return int(_hash31(run_seed, 16 + _purpose_code(purpose), env_index))


def batch_seed(seeds) -> int:
    """One seed in [0, 2**31) from a set of episode seeds (order-independent; no Python loop)."""
    seeds = np.atleast_1d(np.asarray(seeds))
    return int(_hash31(np.bitwise_xor.reduce(_splitmix64(_u64(seeds))).astype(np.int64), len(seeds)))


class PrivateRng:
    """One env's own python ``random``, numpy global and torch CPU generator states.

    ``with rng.active():`` swaps them in for the block and back out after, so draws inside
    the block neither read nor advance the surrounding process's generators (about 0.3 ms per
    swap, mostly numpy's state copy). ``dedicated=True`` (a worker process that runs only this
    env): the process's own generators are seeded once and ``active()`` swaps nothing.
    """

    def __init__(self, seed: int, dedicated: bool = False):
        self.dedicated = dedicated
        outer = None if dedicated else self._get()
        random.seed(seed)
        np.random.seed(seed % 2**32)
        torch.manual_seed(seed)
        if not dedicated:
            self.state = self._get()
            self._set(outer)

    @staticmethod
    def _get():
        return random.getstate(), np.random.get_state(), torch.get_rng_state()

    @staticmethod
    def _set(state) -> None:
        random.setstate(state[0])
        np.random.set_state(state[1])
        torch.set_rng_state(state[2])

    @contextlib.contextmanager
    def active(self):
        if self.dedicated:
            yield
            return
        outer = self._get()
        self._set(self.state)
        try:
            yield
        finally:
            self.state = self._get()
            self._set(outer)


def die_with_parent() -> None:
    """In a spawned worker on Linux: the kernel SIGKILLs this process when its parent exits.

    ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` through ctypes; a no-op on other platforms and in the
    main process. The signal follows the parent THREAD that spawned the worker, so build async
    vector envs from a thread that lives as long as they do (the main thread).
    """
    parent = multiprocessing.parent_process()
    if not sys.platform.startswith("linux") or parent is None:
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:  # 1 = PR_SET_PDEATHSIG
            warnings.warn(f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(ctypes.get_errno())}", stacklevel=2)
    except (OSError, AttributeError) as e:
        warnings.warn(f"prctl(PR_SET_PDEATHSIG) unavailable: {e}", stacklevel=2)
        return
    if os.getppid() != parent.pid:  # the parent died before prctl took effect
        os._exit(1)


class SeededEpisodes(gym.Wrapper):
    """Seeded episodes, private generators and exact replay for one CPU env (see module docstring).

    ``episode``: k, the episode the env plays now; incremented by the step that ends it, so the
    auto-reset that follows starts episode k+1. ``reset(seed=None)`` (re)starts episode k.
    Multi-agent Dict action spaces are exposed flat (``FlattenActionSpaceWrapper`` is below).
    """

    pending_restore: tuple[int, np.ndarray] | None = None

    def __init__(self, env: gym.Env, run_seed: int, purpose: str, index: int, rng: PrivateRng):
        super().__init__(env)
        flat = env.get_wrapper_attr("single_action_space")
        # CPUGymWrapper re-exposes the base env's (unflattened) space; the flatten wrapper's is the truth
        self.action_space = flat if isinstance(env.action_space, gym.spaces.Dict) else env.action_space
        self.run_seed, self.purpose, self.index, self.rng = int(run_seed), purpose, int(index), rng
        self.episode = 0
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            raise ValueError("SeededEpisodes.reset: seeds come from episode_seed(run seed, purpose, index, "
                             f"episode); got seed={seed!r} (use set_episode to choose the episode)")
        with self.rng.active():
            obs, info = self.env.reset(seed=episode_seed(self.run_seed, self.purpose, self.index, self.episode),
                                       options=options)
        self.actions = []
        return obs, info

    def step(self, action):
        with self.rng.active():
            obs, reward, terminated, truncated, info = self.env.step(action)
        self.actions.append(np.array(action, copy=True))
        if terminated or truncated:
            self.episode += 1
        return obs, reward, terminated, truncated, info

    # reached through the vector env's call / set_attr
    def get_episode(self) -> int:
        return self.episode

    def set_episode(self, k: int) -> None:
        self.episode = int(k)

    def replay_state(self) -> tuple[int, np.ndarray]:
        """(k, actions since episode k's reset as one (L, *A) array)."""
        shape = self.action_space.shape
        acts = np.stack(self.actions) if self.actions else np.zeros((0, *shape), dtype=self.action_space.dtype)
        return self.episode, acts

    def apply_restore(self):
        """Reset to episode ``pending_restore[0]`` and replay its actions; returns the observation."""
        if self.pending_restore is None:
            raise RuntimeError("SeededEpisodes.apply_restore: set pending_restore first")
        k, actions = self.pending_restore
        self.pending_restore = None
        self.episode = int(k)
        obs, _ = self.reset()
        for a in actions:
            obs, _, terminated, truncated, _ = self.step(a)
            if terminated or truncated:
                raise RuntimeError(f"env {self.index}: a replayed action ended episode {k}; the state was "
                                   "saved by a different env configuration")
        return obs


def wrap_maniskill(env: gym.Env, obs_mode: str) -> gym.Env:
    """Image modes -> {state, rgb, depth} dict observations; Dict (multi-agent) actions -> one Box."""
    from mani_skill.utils.wrappers.flatten import FlattenActionSpaceWrapper, FlattenRGBDObservationWrapper

    if obs_mode != "state":
        env = FlattenRGBDObservationWrapper(
            env, rgb=obs_mode in ("rgb", "rgbd"), depth=obs_mode in ("depth", "rgbd"), state=True
        )
    if isinstance(env.unwrapped.single_action_space, gym.spaces.Dict):
        env = FlattenActionSpaceWrapper(env)
    return env


def make_cpu_env(task: str, obs_mode: str, env_kwargs: dict, run_seed: int, purpose: str, index: int,
                 ignore_terminations: bool, worker_process: bool = False) -> SeededEpisodes:
    """One CPU ManiSkill env for a vector env worker (module-level: spawned workers unpickle it).

    ``worker_process``: this runs in a spawned worker (die with the parent process).
    """
    if worker_process:
        die_with_parent()
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from cvm_bench.tasks import load_task_modules

    load_task_modules()  # a spawned worker: register the CVM-* ids and ManiSkill's built-ins

    rng = PrivateRng(worker_seed(run_seed, purpose, index), dedicated=worker_process)
    with rng.active():
        env = gym.make(task, num_envs=1, obs_mode=obs_mode, sim_backend="cpu", **env_kwargs)
        env = CPUGymWrapper(wrap_maniskill(env, obs_mode), ignore_terminations=ignore_terminations)
    return SeededEpisodes(env, run_seed, purpose, index, rng)
