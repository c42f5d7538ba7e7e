"""Vector environments for the PPO loop: one interface over ManiSkill's GPU batch and CPU envs.

``make_vec_env(...)`` returns a ``VecEnv`` whose ``reset``/``step`` speak torch on one
device, with observations as dicts (``state``/``rgb``/``depth``, see
``cvm_bench.agents.intrinsic.base.EnvSpec``) and flat actions:

- GPU sim (``physx_cuda``), or CPU sim with one env: ``ManiSkillVectorEnv`` over one
  ManiSkill batch (tensors stay on the env device; no host sync per step).
- CPU sim with N > 1: gymnasium's ``AsyncVectorEnv`` (one process per env) or
  ``SyncVectorEnv`` over ``CPUGymWrapper`` (numpy, converted to torch here).

Both auto-reset in the SAME step (gymnasium's ``SAME_STEP`` mode): where an episode
ended at step t, ``StepResult.obs`` is the first observation of the next episode and
``StepResult.final_obs`` the last observation of the finished one. Multi-agent
``Dict`` action spaces are flattened with ManiSkill's ``FlattenActionSpaceWrapper``;
image observation modes with ``FlattenRGBDObservationWrapper``.
"""

from __future__ import annotations

import difflib
import functools
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from cvm_bench.agents.types import EnvSpec

Obs = dict[str, torch.Tensor]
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

    return sorted(REGISTERED_ENVS)


def check_task(task: str) -> None:
    """Raise ValueError naming the valid tasks (CVM-* first) and the closest id when unknown."""
    valid = registered_tasks()
    if task in valid:
        return
    cvm = [t for t in valid if t.startswith("CVM-")]
    others = [t for t in valid if not t.startswith("CVM-")]
    close = difflib.get_close_matches(task, valid, n=1)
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


def _wrap_maniskill(env: gym.Env, obs_mode: str) -> gym.Env:
    from mani_skill.utils.wrappers.flatten import FlattenActionSpaceWrapper, FlattenRGBDObservationWrapper

    if obs_mode != "state":
        env = FlattenRGBDObservationWrapper(
            env, rgb=obs_mode in ("rgb", "rgbd"), depth=obs_mode in ("depth", "rgbd"), state=True
        )
    if isinstance(env.unwrapped.single_action_space, gym.spaces.Dict):
        env = FlattenActionSpaceWrapper(env)
    return env


def _make_cpu_env(task: str, obs_mode: str, env_kwargs: dict):
    """One CPU ManiSkill env behind CPUGymWrapper (module-level so spawned workers can pickle it)."""
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    env = gym.make(task, num_envs=1, obs_mode=obs_mode, sim_backend="cpu", **env_kwargs)
    return CPUGymWrapper(_wrap_maniskill(env, obs_mode))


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


class VecEnv:
    """Uniform torch interface over a batch of N envs (see module docstring).

    Attributes: num_envs, device, spec (EnvSpec), max_episode_steps, discrete,
    has_episode_records (the task offers ``last_episode_records()``).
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
    ):
        check_task(task)
        from mani_skill.utils.registration import REGISTERED_ENVS

        if obs_mode not in ("state", "rgb", "depth", "rgbd"):
            raise ValueError(f"unknown obs_mode {obs_mode!r}; valid values: state, rgb, depth, rgbd")
        if vector not in ("auto", "async", "sync"):
            raise ValueError(f"unknown vector mode {vector!r}; valid values: auto, async, sync")
        env_kwargs = dict(env_kwargs or {})
        self.task = task
        self.num_envs = num_envs
        self.sim_backend = resolve_sim_backend(sim_backend)
        self.max_episode_steps = max_episode_steps_of(task, env_kwargs)
        self.has_episode_records = hasattr(REGISTERED_ENVS[task].cls, "last_episode_records")
        if self.sim_backend == "cpu" and num_envs > 1:
            self.kind = "sync" if vector == "sync" else "async"
        else:
            self.kind = "maniskill"

        if self.kind == "maniskill":
            from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

            env = gym.make(
                task, num_envs=num_envs, obs_mode=obs_mode, sim_backend=self.sim_backend,
                **env_kwargs,
            )
            self.env = ManiSkillVectorEnv(_wrap_maniskill(env, obs_mode), auto_reset=True, ignore_terminations=False)
            env_device = torch.device(self.env.device)
            single_action_space = self.env.single_action_space
        else:
            fns = [functools.partial(_make_cpu_env, task, obs_mode, env_kwargs) for _ in range(num_envs)]
            mode = gym.vector.AutoresetMode.SAME_STEP
            if self.kind == "async":
                self.env = gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
            else:
                self.env = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
            env_device = torch.device("cpu")
            single_action_space = self.env.single_action_space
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
            raise ValueError(f"task {task!r}: unsupported action space {single_action_space}; need Box, Discrete or Dict of Box")
        self.spec: EnvSpec | None = None

    # ------------------------------------------------------------------------------
    def reset(self, seed: int) -> Obs:
        """Reset every env (env i seeded from ``seed``); returns obs (N, ...) and sets ``spec``."""
        obs, _ = self.env.reset(seed=seed)
        obs = to_obs_dict(obs, self.device)
        if self.spec is None:
            self.spec = EnvSpec(
                obs_shapes={k: tuple(v.shape[1:]) for k, v in obs.items()},
                action_shape=self.action_shape, num_actions=self.num_actions,
                num_envs=self.num_envs, device=self.device,
            )
        return obs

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

    def _step_maniskill(self, action: torch.Tensor) -> StepResult:
        obs, reward, terminated, truncated, info = self.env.step(action.to(self.env.device))
        step_info = info.get("final_info", info)  # the step's own info, before partial resets
        obs_d = to_obs_dict(obs, self.device)
        terminated = torch.as_tensor(terminated, device=self.device).reshape(self.num_envs).bool()
        truncated = torch.as_tensor(truncated, device=self.device).reshape(self.num_envs).bool()
        if "final_observation" in info:
            done = terminated | truncated
            final = to_obs_dict(info["final_observation"], self.device)
            final_obs = {k: torch.where(done.view(-1, *[1] * (v.dim() - 1)), final[k], v) for k, v in obs_d.items()}
        else:
            final_obs = obs_d
        return StepResult(
            obs=obs_d, final_obs=final_obs,
            reward=torch.as_tensor(reward, device=self.device).float().reshape(self.num_envs),
            terminated=terminated, truncated=truncated,
            success=self._info_field(step_info, "success", torch.bool),
            coverage=self._info_field(step_info, "coverage", torch.float32),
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


def make_vec_env(cfg, device: str | None = None) -> VecEnv:
    """Build the ``VecEnv`` of a ``TrainConfig``."""
    return VecEnv(
        cfg.task, num_envs=cfg.num_envs, obs_mode=cfg.obs_mode, sim_backend=cfg.sim_backend,
        vector=cfg.vector, env_kwargs=cfg.env_kwargs, device=device or cfg.device,
    )
