"""The env side of the CPU vector envs: episode seeds, per-env generators, the worker wrapper.

``episode_seed(run_seed, purpose, i, k)`` is THE seed of env i's k-th episode (a pure function;
``cvm_bench.seeding.host_episode_seed``, where every seed and RNG-state helper lives).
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

import gymnasium as gym
import numpy as np

from cvm_bench.process import die_with_parent
from cvm_bench.seeding import (
    PURPOSE_CODES,
    host_episode_seed,
    rng_state,
    seed_globals,
    set_rng_state,
    worker_seed,
)

PURPOSES = tuple(PURPOSE_CODES)  # "train", "eval": the purpose words of episode_seed
episode_seed = host_episode_seed  # THE episode seed, defined with every other seed in cvm_bench.seeding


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
        seed_globals(seed)
        if not dedicated:
            self.state = self._get()
            self._set(outer)

    @staticmethod
    def _get():
        return rng_state(cuda=False)  # a CPU env's draws: python, numpy, torch CPU

    @staticmethod
    def _set(state) -> None:
        set_rng_state(state)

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
    """Image modes -> {state, rgb, depth} dict observations; Dict (multi-agent) actions -> one Box.
    The torch simulator's env gets the same layout from its own wrapper (no ManiSkill import)."""
    if getattr(env.unwrapped, "sim_backend", None) == "torch":
        from cvm_bench.sim.spaces import FlattenObservation

        return env if obs_mode == "state" else FlattenObservation(env)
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
    if worker_process:  # the kernel kills this worker when the trainer that spawned it dies
        die_with_parent()
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from cvm_bench.tasks import load_task_modules

    load_task_modules()  # a spawned worker: register the CVM-* ids and ManiSkill's built-ins

    rng = PrivateRng(worker_seed(run_seed, purpose, index), dedicated=worker_process)
    with rng.active():
        env = gym.make(task, num_envs=1, obs_mode=obs_mode, sim_backend="cpu", **env_kwargs)
        env = CPUGymWrapper(wrap_maniskill(env, obs_mode), ignore_terminations=ignore_terminations)
    return SeededEpisodes(env, run_seed, purpose, index, rng)
