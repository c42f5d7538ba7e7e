"""Vector environments for the PPO loop: one interface over ManiSkill's GPU batch and CPU envs.

``make_vec_env(cfg, purpose)`` returns a ``VecEnv`` whose ``reset``/``step`` speak torch on one
device, with observations as dicts (``state``/``rgb``/``depth``, see
``cvm_bench.agents.types.EnvSpec``) and flat actions. Three kinds:

- ``maniskill``: one ManiSkill batch: the GPU sim (``physx_cuda``), or the CPU sim with one env
  and ``vector="auto"``. Tensors stay on the env device.
- ``async`` / ``sync``: CPU sim, gymnasium's ``AsyncVectorEnv`` (one spawned process per env)
  or ``SyncVectorEnv`` over ``CPUGymWrapper`` (numpy, converted to torch here), each env inside
  a ``SeededEpisodes`` worker wrapper (``cvm_bench.agents.env_worker``).

Both auto-reset in the SAME step (gymnasium's ``SAME_STEP`` mode): where an episode ended at
step t, ``StepResult.obs`` is the first observation of the next episode and
``StepResult.final_obs`` the last observation of the finished one. Multi-agent ``Dict`` action
spaces are flattened to one Box (ManiSkill's ``FlattenActionSpaceWrapper``, inside the worker on
CPU); image observation modes use ``FlattenRGBDObservationWrapper``.

Seeding (see ``docs/protocol.md``): env i's k-th episode (k = 0, 1, ...) is reset with
``episode_seed(run_seed, purpose, i, k)``, auto-resets included; CPU workers own private
python/numpy/torch generators seeded from ``(run_seed, purpose, i)``. So on the CPU sim a run
is a pure function of its seed for any ``num_envs`` and vector mode, and ``sync`` and ``async``
give the same numbers. ``state_dict``/``load_state_dict`` save and rebuild the envs' current
episodes (CPU: bit-exact, by replaying the actions since each episode's seeded reset).
"""

from __future__ import annotations

import difflib
import functools
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from cvm_bench.agents.env_worker import (
    PURPOSES,
    SeededEpisodes,
    batch_seed,
    episode_seed,
    make_cpu_env,
    wrap_maniskill,
)
from cvm_bench.agents.types import EnvSpec, Obs

__all__ = ["OBS_KEYS", "StepResult", "VecEnv", "check_task", "episode_seed", "make_vec_env", "to_obs_dict",
           "SeededEpisodes"]

OBS_KEYS = ("state", "rgb", "depth")


@dataclass
class StepResult:
    """One vector step. All tensors (N, ...) on the VecEnv device.

    obs: observation to act on next (the reset observation where an episode ended).
    final_obs: s_{t+1} of the transition: equals ``obs`` except where done, where it is the
        final observation of the finished episode.
    reward: (N,) float32. terminated, truncated: (N,) bool.
    success: (N,) bool ``info["success"]`` of this step (before any reset), or None.
    coverage: (N,) float32 ``info["coverage"]`` of this step (room coverage), or None.
    """

    obs: Obs
    final_obs: Obs
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    success: torch.Tensor | None
    coverage: torch.Tensor | None


def resolve_sim_backend(sim_backend: str) -> str:
    """``auto`` -> ``physx_cuda`` when CUDA is available, else ``cpu``; aliases normalised."""
    if sim_backend == "auto":
        return "physx_cuda" if torch.cuda.is_available() else "cpu"
    aliases = {"cpu": "cpu", "physx_cpu": "cpu", "gpu": "physx_cuda", "cuda": "physx_cuda", "physx_cuda": "physx_cuda"}
    if sim_backend not in aliases:
        raise ValueError(f"unknown sim_backend {sim_backend!r}; valid values: auto, {', '.join(aliases)}")
    return aliases[sim_backend]


def registered_tasks() -> list[str]:
    """All ManiSkill task ids, sorted (importing ``cvm_bench`` registered the CVM-* tasks)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cvm_bench.tasks import load_task_modules

    load_task_modules()
    return sorted(REGISTERED_ENVS)


def check_task(task: str) -> None:
    """Raise ValueError naming the valid tasks (CVM-* first) and the closest id when unknown."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if isinstance(task, str) and task in REGISTERED_ENVS:  # a built-in, or a task module already imported
        return
    valid = registered_tasks()
    if task in valid:
        return
    cvm = [t for t in valid if t.startswith("CVM-")]
    others = [t for t in valid if not t.startswith("CVM-")]
    close = difflib.get_close_matches(str(task), valid, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(
        f"unknown task {task!r}.{hint} Valid tasks: {', '.join(cvm) or '(no CVM tasks registered)'}; "
        f"ManiSkill built-ins: {', '.join(others)}"
    )


def max_episode_steps_of(task: str, env_kwargs: dict) -> int | None:
    """The episode time limit: ``env_kwargs["max_episode_steps"]`` or the registered one."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_kwargs.get("max_episode_steps") is not None:
        return int(env_kwargs["max_episode_steps"])
    return REGISTERED_ENVS[task].max_episode_steps


def to_obs_dict(obs, device: torch.device) -> Obs:
    """Env observation (tensor, ndarray or dict) -> {"state"/"rgb"/"depth": (N, ...) tensor on device}.

    A bare array is the state vector; a dict with other keys (e.g. ``state_dict`` mode) is
    flattened into ``state`` with ManiSkill's ``flatten_state_dict``.
    """
    if isinstance(obs, dict):
        if set(obs) <= set(OBS_KEYS):
            return {k: torch.as_tensor(v, device=device) for k, v in obs.items()}
        from mani_skill.utils.common import flatten_state_dict

        obs = flatten_state_dict(obs, use_torch=True, device=device)
    return {"state": torch.as_tensor(obs, device=device).float()}


def _stack_obs(items: list):
    """Per-env numpy observations (arrays or dicts of arrays) -> one batched observation."""
    if isinstance(items[0], dict):
        return {k: np.stack([it[k] for it in items]) for k in items[0]}
    return np.stack(items)


class VecEnv:
    """Uniform torch interface over a batch of N envs (see module docstring).

    Args: task, num_envs, obs_mode, sim_backend, vector (``auto``/``async``/``sync``; an explicit
    mode is honoured at any N on the CPU sim), env_kwargs (for ``gym.make``), device, seed (the
    run seed of the episode seeds), purpose (``train``/``eval``: separate episode streams),
    ignore_terminations (success/failure never end an episode; only the time limit does;
    ``StepResult.success`` is still reported).

    Attributes: num_envs, device, spec (EnvSpec, set by the first reset), kind, max_episode_steps,
    discrete, has_episode_records (the task offers ``last_episode_records()``).
    """

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        obs_mode: str = "state",
        sim_backend: str = "auto",
        vector: str = "auto",
        env_kwargs: dict | None = None,
        device: str = "auto",
        seed: int = 0,
        purpose: str = "train",
        ignore_terminations: bool = False,
    ):
        check_task(task)
        from mani_skill.utils.registration import REGISTERED_ENVS

        if obs_mode not in ("state", "rgb", "depth", "rgbd"):
            raise ValueError(f"unknown obs_mode {obs_mode!r}; valid values: state, rgb, depth, rgbd")
        if vector not in ("auto", "async", "sync"):
            raise ValueError(f"unknown vector mode {vector!r}; valid values: auto, async, sync")
        if purpose not in PURPOSES:
            raise ValueError(f"unknown purpose {purpose!r}; valid values: {', '.join(PURPOSES)}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r}; must be an integer >= 1")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed={seed!r}; must be an integer")
        env_kwargs = dict(env_kwargs or {})
        self.task, self.num_envs, self.obs_mode = task, int(num_envs), obs_mode
        self.seed, self.purpose, self.ignore_terminations = int(seed), purpose, bool(ignore_terminations)
        self.sim_backend = resolve_sim_backend(sim_backend)
        self.max_episode_steps = max_episode_steps_of(task, env_kwargs)
        task_cls = REGISTERED_ENVS[task].cls
        self.domain = str(getattr(task_cls, "domain", "manipulation"))
        self.has_episode_records = hasattr(task_cls, "last_episode_records")
        if self.sim_backend == "cpu" and (self.num_envs > 1 or vector != "auto"):
            self.kind = "sync" if vector == "sync" else "async"
        else:
            self.kind = "maniskill"
        if self.sim_backend != "cpu" and vector != "auto":
            warnings.warn(f"vector={vector!r} applies to the CPU sim only; {self.sim_backend} runs one batch", stacklevel=2)

        # ManiSkill refuses a bad obs/reward/control mode with AssertionError or NotImplementedError
        # (raised again in the parent by the async workers): one named error at this boundary.
        try:
            if self.kind == "maniskill":
                from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

                env = gym.make(task, num_envs=self.num_envs, obs_mode=obs_mode, sim_backend=self.sim_backend, **env_kwargs)
                # resets are ours (seeded per env, see _reset_done); the wrapper only zeroes terminations
                self.env = ManiSkillVectorEnv(wrap_maniskill(env, obs_mode), auto_reset=False,
                                              ignore_terminations=self.ignore_terminations)
                env_device = torch.device(self.env.device)
                single_action_space = self.env.single_action_space
                self._episode = np.zeros(self.num_envs, dtype=np.int64)  # k_i: the episode env i plays
                # CPU sim: actions since each episode's reset, for state_dict (GPU: not kept, see load_state_dict)
                self._actions: list[list[torch.Tensor]] | None = [[] for _ in range(self.num_envs)] \
                    if self.sim_backend == "cpu" else None
            else:
                fns = [functools.partial(make_cpu_env, task, obs_mode, env_kwargs, self.seed, purpose, i,
                                         self.ignore_terminations, self.kind == "async") for i in range(self.num_envs)]
                mode = gym.vector.AutoresetMode.SAME_STEP  # gymnasium calls reset(): SeededEpisodes seeds it
                if self.kind == "async":
                    self.env = gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
                else:
                    self.env = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
                env_device = torch.device("cpu")
                single_action_space = self.env.single_action_space
        except (AssertionError, NotImplementedError) as e:
            raise ValueError(f"task {task!r} cannot be built with obs_mode={obs_mode!r}, "
                             f"env_kwargs={env_kwargs!r}: {e}") from None
        self.device = env_device if device == "auto" else torch.device(device)

        if isinstance(single_action_space, gym.spaces.Discrete):
            self.discrete = True
            self.action_shape: tuple[int, ...] = ()
            self.num_actions: int | None = int(single_action_space.n)
            self.action_low = self.action_high = None
        elif isinstance(single_action_space, gym.spaces.Box):
            self.discrete = False
            self.action_shape = tuple(single_action_space.shape)
            self.num_actions = None
            self.action_low = torch.as_tensor(single_action_space.low, device=self.device, dtype=torch.float32)
            self.action_high = torch.as_tensor(single_action_space.high, device=self.device, dtype=torch.float32)
        else:
            self.close()
            raise ValueError(f"task {task!r}: unsupported action space {single_action_space}; "
                             "the env must give a Box or Discrete space (Dict spaces of Boxes are flattened)")
        self.spec: EnvSpec | None = None

    # ------------------------------------------------------------------------------ episodes
    def _seeds(self, env_idx: np.ndarray) -> list[int]:
        seeds = episode_seed(self.seed, self.purpose, env_idx, self._episode[env_idx])
        return [int(s) for s in np.atleast_1d(seeds)]

    def _set_spec(self, obs: Obs) -> Obs:
        if self.spec is None:
            self.spec = EnvSpec(
                obs_shapes={k: tuple(v.shape[1:]) for k, v in obs.items()},
                action_shape=self.action_shape, num_actions=self.num_actions,
                num_envs=self.num_envs, device=self.device, domain=self.domain,
            )
        return obs

    def reset(self, seed: int | None = None) -> Obs:
        """Start episode k_i of every env i (the counters; 0 after construction): obs (N, ...).

        Sets ``spec``. Each env is reset with ``episode_seed(seed, purpose, i, k_i)``. ``seed`` is
        a deprecated, ignored argument (episode seeds come from the run seed and the counters).
        """
        if seed is not None:
            warnings.warn("VecEnv.reset(seed=...) is ignored: episode seeds come from the run seed and the "
                          "episode counters (see reset_episode_counters)", DeprecationWarning, stacklevel=2)
        if self.kind == "maniskill":
            obs, _ = self.env.reset(seed=self._seeds(np.arange(self.num_envs)))
            if self._actions is not None:
                self._actions = [[] for _ in range(self.num_envs)]
        else:
            obs, _ = self.env.reset()
        return self._set_spec(to_obs_dict(obs, self.device))

    def reset_episode_counters(self) -> None:
        """Set every env's episode counter k_i to 0 (the next ``reset()`` replays episodes 0)."""
        if self.kind == "maniskill":
            self._episode[:] = 0
        else:
            self.env.call("set_episode", 0)

    @property
    def episode_counters(self) -> np.ndarray:
        """(N,) int64 host array: k_i, the index of the episode env i plays now."""
        if self.kind == "maniskill":
            return self._episode.copy()
        return np.asarray(self.env.call("get_episode"), dtype=np.int64)

    def state_dict(self) -> dict:
        """Counters and, per env, the actions since its episode started (CPU tensors; torch.save-able)."""
        state = {"task": self.task, "num_envs": self.num_envs, "seed": self.seed, "purpose": self.purpose,
                 "kind": self.kind}
        if self.kind == "maniskill":
            state["episode"] = self._episode.tolist()
            state["actions"] = None if self._actions is None else [
                torch.stack(a).cpu() if a else torch.zeros(0, *self.action_shape) for a in self._actions]
        else:
            replay = self.env.call("replay_state")
            state["episode"] = [int(k) for k, _ in replay]
            state["actions"] = [torch.as_tensor(a) for _, a in replay]
        return state

    def load_state_dict(self, state: dict) -> Obs:
        """Rebuild every env's current episode from ``state_dict()``; returns the obs to act on next.

        CPU sim: each env is reset with its episode's seed and the saved actions are replayed, so
        the continuation is bit-exact. GPU batch (best effort): the counters are restored and every
        env restarts its current episode k_i from its seeded reset (the actions of an unfinished
        episode are not kept; GPU resets of a whole batch also draw torch randomness batch-wise).
        """
        if not isinstance(state, dict) or "episode" not in state:
            raise ValueError(f"VecEnv.load_state_dict: expected the dict of VecEnv.state_dict(), got {type(state).__name__}")
        for key in ("task", "num_envs", "seed", "purpose"):
            if state.get(key) != getattr(self, key):
                raise ValueError(f"VecEnv.load_state_dict: state has {key}={state.get(key)!r}, this env has "
                                 f"{key}={getattr(self, key)!r}")
        episode = np.asarray(state["episode"], dtype=np.int64)
        actions = state.get("actions")
        if self.kind != "maniskill":
            if actions is None:
                actions = [torch.zeros(0, *self.action_shape)] * self.num_envs
            self.env.set_attr("pending_restore", [(int(k), np.asarray(a.cpu().numpy() if torch.is_tensor(a) else a))
                                                  for k, a in zip(episode, actions)])
            obs = _stack_obs(list(self.env.call("apply_restore")))
            return self._set_spec(to_obs_dict(obs, self.device))
        self._episode[:] = episode
        obs = self.reset()
        if self._actions is None or actions is None:  # GPU batch, or a state saved on the GPU
            return obs
        for a in actions[0]:  # the CPU ManiSkill batch holds one env
            res = self.step(a.unsqueeze(0).to(self.device))
            if bool((res.terminated | res.truncated).any()):
                raise RuntimeError("VecEnv.load_state_dict: a replayed action ended the episode; "
                                   "the state was saved by a different env configuration")
            obs = res.obs
        return obs

    # ------------------------------------------------------------------------------ step
    def env_action(self, action: torch.Tensor) -> torch.Tensor:
        """Policy action (N, *A) -> what the env is given: clipped to the Box bounds, or int64 indices."""
        if self.discrete:
            return action.long()
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def step(self, action: torch.Tensor) -> StepResult:
        """Step all envs with ``action`` (N, *A) on ``self.device`` (see ``env_action``)."""
        action = self.env_action(action)
        if self.kind == "maniskill":
            return self._step_maniskill(action)
        return self._step_gym(action)

    def _info_field(self, info: dict, key: str, dtype) -> torch.Tensor | None:
        if key not in info:
            return None
        return torch.as_tensor(info[key], device=self.device).to(dtype).reshape(self.num_envs)

    def _reset_done(self, done: torch.Tensor):
        """Seeded reset of the envs where ``done`` (one host sync, only on steps where an episode ended)."""
        env_idx = torch.nonzero(done).flatten()
        idx = env_idx.cpu().numpy()
        self._episode[idx] += 1
        if self.num_envs == 1:  # CPU sim: the plain seeded reset, exactly as reset() does it
            obs, _ = self.env.reset(seed=self._seeds(idx))
            return obs
        return self._partial_reset(env_idx, idx)

    def _partial_reset(self, env_idx: torch.Tensor, idx: np.ndarray):
        """Reset envs ``idx`` of a ManiSkill batch to their episodes' seeds; returns the batch's obs.

        ManiSkill seeds a seeded reset's torch draws with the FIRST env's seed for the whole batch,
        so seeded partial resets would repeat draws. Here each env's episode seed and numpy episode
        RNG (``_episode_seed``, ``_batched_episode_rng``, and ``_episode_rng``, env 0's) are set directly and torch is seeded from
        all the resetting envs' seeds (``batch_seed``); the reset itself is unseeded (``seed=None``
        keeps ManiSkill's main RNG and these episode RNGs). Best effort on GPU: batched torch draws
        still depend on which envs reset together.
        """
        from mani_skill.envs.utils.randomization.batched_rng import BatchedRNG

        base = self.env.base_env
        seeds = episode_seed(self.seed, self.purpose, idx, self._episode[idx])
        base._episode_seed[idx] = seeds
        base._batched_episode_rng[idx] = BatchedRNG.from_seeds(seeds, backend=base._batched_rng_backend)
        base._episode_rng = base._batched_episode_rng[0]  # as ManiSkill keeps it (older tasks draw from it)
        devices = [self.env.device] if torch.device(self.env.device).type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(batch_seed(seeds))
            obs, _ = self.env.reset(options=dict(env_idx=env_idx))
        return obs

    def _step_maniskill(self, action: torch.Tensor) -> StepResult:
        obs, reward, terminated, truncated, info = self.env.step(action.to(self.env.device))
        if self._actions is not None:
            for i in range(self.num_envs):  # CPU sim only (one env): the replay log of state_dict
                self._actions[i].append(action[i].detach().cpu().clone())
        obs_d = to_obs_dict(obs, self.device)
        terminated = torch.as_tensor(terminated, device=self.device).reshape(self.num_envs).bool()
        truncated = torch.as_tensor(truncated, device=self.device).reshape(self.num_envs).bool()
        done = terminated | truncated
        step_obs = obs_d
        if bool(done.any()):  # the same host sync ManiSkill's own auto-reset makes
            new = to_obs_dict(self._reset_done(done.to(self.env.device)), self.device)
            obs_d = {k: torch.where(done.view(-1, *[1] * (v.dim() - 1)), new[k], v) for k, v in step_obs.items()}
            if self._actions is not None:
                for i in np.flatnonzero(done.cpu().numpy()):
                    self._actions[i] = []
        return StepResult(
            obs=obs_d, final_obs=step_obs,
            reward=torch.as_tensor(reward, device=self.device).float().reshape(self.num_envs),
            terminated=terminated, truncated=truncated,
            success=self._info_field(info, "success", torch.bool),
            coverage=self._info_field(info, "coverage", torch.float32),
        )

    def _step_gym(self, action: torch.Tensor) -> StepResult:
        # CPU path: gymnasium steps the N envs itself (processes or a loop); numpy at this boundary.
        obs, reward, terminated, truncated, info = self.env.step(action.cpu().numpy())
        done = np.logical_or(terminated, truncated)
        final_obs = obs
        if done.any():
            final_obs = _replace_rows(obs, info["final_obs"], done)
        fields = {}
        for key in ("success", "coverage"):
            now = info.get(key)
            fin = info.get("final_info", {}).get(key)
            if now is None and fin is None:
                fields[key] = None
                continue
            now = np.zeros(self.num_envs) if now is None else np.asarray(now)
            fields[key] = np.where(done, fin, now) if fin is not None else now
        return StepResult(
            obs=to_obs_dict(obs, self.device), final_obs=to_obs_dict(final_obs, self.device),
            reward=torch.as_tensor(np.asarray(reward), device=self.device).float(),
            terminated=torch.as_tensor(np.asarray(terminated), device=self.device).bool(),
            truncated=torch.as_tensor(np.asarray(truncated), device=self.device).bool(),
            success=None if fields["success"] is None else torch.as_tensor(fields["success"], device=self.device).bool(),
            coverage=None if fields["coverage"] is None else torch.as_tensor(fields["coverage"], device=self.device).float(),
        )

    def episode_records(self) -> list[dict | None] | None:
        """Per env, the record of its last finished episode (room coverage), or None if the task has none."""
        if not self.has_episode_records:
            return None
        if self.kind == "maniskill":
            return list(self.env.unwrapped.last_episode_records())
        out: list[dict | None] = []
        for recs in self.env.call("last_episode_records"):
            out.extend(recs)
        return out

    def worker_pids(self) -> list[int]:
        """Process ids of the async workers (empty for the other kinds)."""
        return [p.pid for p in getattr(self.env, "processes", [])] if self.kind == "async" else []

    def close(self) -> None:
        self.env.close()


def _replace_rows(obs, final_list: np.ndarray, done: np.ndarray):
    """Copy of batched numpy ``obs`` with row i replaced by ``final_list[i]`` where ``done[i]``."""
    idx = np.flatnonzero(done)
    if isinstance(obs, dict):
        out = {k: v.copy() for k, v in obs.items()}
        for i in idx:
            for k in out:
                out[k][i] = final_list[i][k]
        return out
    out = obs.copy()
    for i in idx:
        out[i] = final_list[i]
    return out


def make_vec_env(cfg, purpose: str = "train", num_envs: int | None = None, device: str | None = None) -> VecEnv:
    """Build the ``VecEnv`` of a ``TrainConfig`` for ``purpose`` (``train`` or ``eval``).

    Eval envs use ``cfg.env_kwargs`` updated with ``cfg.eval_env_kwargs`` and their own episode
    seeds; ``ignore_terminations`` is set for the train envs of reward-free runs only.
    """
    if purpose not in PURPOSES:
        raise ValueError(f"unknown purpose {purpose!r}; valid values: {', '.join(PURPOSES)}")
    env_kwargs = dict(cfg.env_kwargs)
    if purpose == "eval":
        env_kwargs.update(getattr(cfg, "eval_env_kwargs", None) or {})
    return VecEnv(
        cfg.task, num_envs=cfg.num_envs if num_envs is None else num_envs, obs_mode=cfg.obs_mode,
        sim_backend=cfg.sim_backend, vector=cfg.vector, env_kwargs=env_kwargs, device=device or cfg.device,
        seed=cfg.seed, purpose=purpose, ignore_terminations=bool(cfg.reward_free) and purpose == "train",
    )
