"""Vector environments for the PPO loop: one torch interface, one ``VecEnv`` subclass per kind.

``make_vec_env(cfg, purpose)`` (from a ``TrainConfig``) and ``build_vec_env(task, ...)`` pick
the class and return a ``VecEnv`` whose ``reset``/``step`` speak torch on one device, with
observations as dicts (``state``/``rgb``/``depth``, see ``cvm_bench.agents.types.EnvSpec``) and
flat actions. The contract every kind keeps is the ``VecEnv`` base class
(``cvm_bench.agents.vec_base``, with ``StepResult``; re-exported here). The kinds:

- ``ManiSkillBatchVecEnv`` (kind ``maniskill``): one ManiSkill batch: the GPU sim
  (``physx_cuda``), or the CPU sim with one env and ``vector="auto"``. Tensors stay on the env
  device.
- ``GymVecEnv`` (kinds ``async`` / ``sync``): CPU sim, gymnasium's ``AsyncVectorEnv`` (one
  spawned process per env) or ``SyncVectorEnv`` over ``CPUGymWrapper`` (numpy, converted to
  torch here), each env inside a ``SeededEpisodes`` worker wrapper (``cvm_bench.agents.env_worker``).
- ``sim_backend="torch"``: ``cvm_bench.agents.vec_torch.TorchVecEnv``, a batched torch
  simulator. The factory imports that module only then, and nothing on that path imports
  ManiSkill (no registry look-up before the dispatch).

Every kind auto-resets in the SAME step (gymnasium's ``SAME_STEP`` mode): where an episode ended
at step t, ``StepResult.obs`` is the first observation of the next episode and
``StepResult.final_obs`` the last observation of the finished one. Multi-agent ``Dict`` action
spaces are flattened to one Box (ManiSkill's ``FlattenActionSpaceWrapper``, inside the worker on
CPU); image observation modes use ``FlattenRGBDObservationWrapper``. ``StepResult.info`` holds
the task's declared episode metrics (``cvm_bench.metrics``; ``VecEnv.metrics``).

Seeding (see ``docs/protocol.md``): env i's k-th episode (k = 0, 1, ...) is reset with
``episode_seed(run_seed, purpose, i, k)``, auto-resets included; CPU workers own private
python/numpy/torch generators seeded from ``(run_seed, purpose, i)``. So on the CPU sim a run
is a pure function of its seed for any ``num_envs`` and vector mode, and ``sync`` and ``async``
give the same numbers. ``state_dict``/``load_state_dict`` save and rebuild the envs' current
episodes (CPU: bit-exact, by replaying the actions since each episode's seeded reset).
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import warnings

import gymnasium as gym
import numpy as np
import torch

from cvm_bench.agents.env_worker import PURPOSES, SeededEpisodes, make_cpu_env, wrap_maniskill
from cvm_bench.agents.types import Obs
from cvm_bench.agents.vec_base import StepResult, VecEnv, check_vec_args
from cvm_bench.devices import auto_uses_cuda
from cvm_bench.metrics import Metric, declared_metrics
from cvm_bench.seeding import batch_seed
from cvm_bench.seeding import host_episode_seed as episode_seed

__all__ = ["OBS_KEYS", "GymVecEnv", "ManiSkillBatchVecEnv", "SeededEpisodes", "StepResult", "VecEnv",
           "build_vec_env", "check_task", "episode_seed", "make_vec_env", "resolve_sim_backend", "task_metrics",
           "to_obs_dict"]

OBS_KEYS = ("state", "rgb", "depth")
# accepted sim_backend spellings -> the resolved backend ("auto" resolves by CUDA availability)
SIM_BACKENDS = {"cpu": "cpu", "physx_cpu": "cpu", "gpu": "physx_cuda", "cuda": "physx_cuda",
                "physx_cuda": "physx_cuda", "torch": "torch"}


def resolve_sim_backend(sim_backend: str) -> str:
    """``auto`` -> ``physx_cuda`` when CUDA is available, else ``cpu``; aliases normalised; ``torch`` as is."""
    if sim_backend == "auto":
        return "physx_cuda" if auto_uses_cuda() else "cpu"
    if sim_backend not in SIM_BACKENDS:
        raise ValueError(f"unknown sim_backend {sim_backend!r}; valid values: auto, {', '.join(SIM_BACKENDS)}")
    return SIM_BACKENDS[sim_backend]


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


def task_metrics(task: str) -> tuple[Metric, ...]:
    """The episode metrics a registered ManiSkill task declares (``EPISODE_METRICS`` of its class)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    check_task(task)
    return declared_metrics(REGISTERED_ENVS[task].cls)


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


def _metric_tensor(value, num_envs: int, device: torch.device) -> torch.Tensor:
    """An info value (tensor or array) -> (N,) on ``device``: bool kept, anything else float32."""
    t = torch.as_tensor(value, device=device).reshape(num_envs)
    return t if t.dtype == torch.bool else t.float()


# ---------------------------------------------------------------------------------- ManiSkill kinds
def _read_task(venv: VecEnv) -> None:
    """The attributes a ManiSkill kind takes from the task's registry entry (checks the task id)."""
    check_task(venv.task)
    from mani_skill.utils.registration import REGISTERED_ENVS

    task_cls = REGISTERED_ENVS[venv.task].cls
    venv.max_episode_steps = max_episode_steps_of(venv.task, venv.env_kwargs)
    venv.domain = str(getattr(task_cls, "domain", "manipulation"))
    venv.has_episode_records = hasattr(task_cls, "last_episode_records")
    venv.metrics = declared_metrics(task_cls)


@contextlib.contextmanager
def _named_build_errors(venv: VecEnv):
    """ManiSkill refuses a bad obs/reward/control mode with AssertionError or NotImplementedError
    (raised again in the parent by the async workers): one named error at this boundary."""
    try:
        yield
    except (AssertionError, NotImplementedError) as e:
        raise ValueError(f"task {venv.task!r} cannot be built with obs_mode={venv.obs_mode!r}, "
                         f"env_kwargs={venv.env_kwargs!r}: {e}") from None


class ManiSkillBatchVecEnv(VecEnv):
    """One ManiSkill batch (kind ``maniskill``): the GPU sim, or the CPU sim with one env.

    ``sim_backend``: ``physx_cuda`` or ``cpu`` (any spelling ``resolve_sim_backend`` takes).
    The batch's resets are ours, seeded per env (``_reset_done``); ManiSkill's vector wrapper
    only zeroes terminations. CPU sim: ``state_dict`` keeps the actions since the episode's reset
    (exact replay); GPU: best effort (see ``load_state_dict``).
    """

    kind = "maniskill"

    def __init__(self, task: str, num_envs: int = 1, obs_mode: str = "state", vector: str = "auto",
                 env_kwargs: dict | None = None, device: str = "auto", seed: int = 0, purpose: str = "train",
                 ignore_terminations: bool = False, sim_backend: str = "physx_cuda"):
        super().__init__(task, num_envs=num_envs, obs_mode=obs_mode, vector=vector, env_kwargs=env_kwargs,
                         device=device, seed=seed, purpose=purpose, ignore_terminations=ignore_terminations)
        self.sim_backend = resolve_sim_backend(sim_backend)
        if self.sim_backend not in ("cpu", "physx_cuda"):
            raise ValueError(f"ManiSkillBatchVecEnv runs ManiSkill's cpu or physx_cuda sim, not {self.sim_backend!r}")
        _read_task(self)
        from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

        with _named_build_errors(self):
            env = gym.make(task, num_envs=self.num_envs, obs_mode=obs_mode, sim_backend=self.sim_backend,
                           **self.env_kwargs)
            self.env = ManiSkillVectorEnv(wrap_maniskill(env, obs_mode), auto_reset=False,
                                          ignore_terminations=self.ignore_terminations)
        self._episode = np.zeros(self.num_envs, dtype=np.int64)  # k_i: the episode env i plays
        # CPU sim: actions since each episode's reset, for state_dict (GPU: not kept, see load_state_dict)
        self._actions: list[list[torch.Tensor]] | None = [[] for _ in range(self.num_envs)] \
            if self.sim_backend == "cpu" else None
        self._info_keys = tuple(dict.fromkeys(m.info_key for m in self.metrics))
        self.init_device(self.env.device)
        self.init_action_space(self.env.single_action_space)

    # ------------------------------------------------------------------------------ episodes
    def _seeds(self, env_idx: np.ndarray) -> list[int]:
        seeds = episode_seed(self.seed, self.purpose, env_idx, self._episode[env_idx])
        return [int(s) for s in np.atleast_1d(seeds)]

    def reset(self, seed: int | None = None) -> Obs:
        self._warn_seed(seed)
        obs, _ = self.env.reset(seed=self._seeds(np.arange(self.num_envs)))
        if self._actions is not None:
            self._actions = [[] for _ in range(self.num_envs)]
        return self.init_spec(to_obs_dict(obs, self.device))

    def reset_episode_counters(self) -> None:
        self._episode[:] = 0

    @property
    def episode_counters(self) -> np.ndarray:
        return self._episode.copy()

    def state_dict(self) -> dict:
        """Counters and, on the CPU sim, the actions since the episode started (CPU tensors)."""
        return {**self.state_header(), "episode": self._episode.tolist(),
                "actions": None if self._actions is None else [
                    torch.stack(a).cpu() if a else torch.zeros(0, *self.action_shape) for a in self._actions]}

    def load_state_dict(self, state: dict) -> Obs:
        """Restore the counters and restart every env's current episode k_i from its seeded reset.

        CPU sim: the saved actions are then replayed, so the continuation is bit-exact. GPU batch
        (best effort): the actions of an unfinished episode are not kept; GPU resets of a whole
        batch also draw torch randomness batch-wise.
        """
        self.check_state(state)
        self._episode[:] = np.asarray(state["episode"], dtype=np.int64)
        actions = state.get("actions")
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

    # ------------------------------------------------------------------------------ step
    def step_env(self, action: torch.Tensor) -> StepResult:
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
            info={k: _metric_tensor(info[k], self.num_envs, self.device) for k in self._info_keys if k in info},
        )

    def episode_records(self, env_ids=None) -> list[dict | None] | None:
        if not self.has_episode_records:
            return None
        return list(self.env.unwrapped.last_episode_records(env_ids))

    def close(self) -> None:
        self.env.close()


class GymVecEnv(VecEnv):
    """CPU sim, one ManiSkill env per gymnasium vector-env worker (kinds ``async`` / ``sync``).

    ``vector="sync"``: ``SyncVectorEnv`` (in this process); else ``AsyncVectorEnv`` (one spawned
    process per env). Each worker is a ``SeededEpisodes`` env (``cvm_bench.agents.env_worker``):
    seeded resets, private generators and the action log that ``state_dict`` replays.
    """

    def __init__(self, task: str, num_envs: int = 1, obs_mode: str = "state", vector: str = "auto",
                 env_kwargs: dict | None = None, device: str = "auto", seed: int = 0, purpose: str = "train",
                 ignore_terminations: bool = False):
        super().__init__(task, num_envs=num_envs, obs_mode=obs_mode, vector=vector, env_kwargs=env_kwargs,
                         device=device, seed=seed, purpose=purpose, ignore_terminations=ignore_terminations)
        self.kind = "sync" if vector == "sync" else "async"
        self.sim_backend = "cpu"
        _read_task(self)
        fns = [functools.partial(make_cpu_env, task, obs_mode, self.env_kwargs, self.seed, purpose, i,
                                 self.ignore_terminations, self.kind == "async") for i in range(self.num_envs)]
        mode = gym.vector.AutoresetMode.SAME_STEP  # gymnasium calls reset(): SeededEpisodes seeds it
        with _named_build_errors(self):
            if self.kind == "async":
                self.env = gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
            else:
                self.env = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
        self._info_keys = tuple(dict.fromkeys(m.info_key for m in self.metrics))
        self.init_device("cpu")
        self.init_action_space(self.env.single_action_space)

    def reset(self, seed: int | None = None) -> Obs:
        self._warn_seed(seed)
        obs, _ = self.env.reset()
        return self.init_spec(to_obs_dict(obs, self.device))

    def reset_episode_counters(self) -> None:
        self.env.call("set_episode", 0)

    @property
    def episode_counters(self) -> np.ndarray:
        return np.asarray(self.env.call("get_episode"), dtype=np.int64)

    def state_dict(self) -> dict:
        """Counters and, per env, the actions since its episode started (CPU tensors)."""
        replay = self.env.call("replay_state")
        return {**self.state_header(), "episode": [int(k) for k, _ in replay],
                "actions": [torch.as_tensor(a) for _, a in replay]}

    def load_state_dict(self, state: dict) -> Obs:
        """Each worker resets to its episode's seed and replays the saved actions: bit-exact."""
        self.check_state(state)
        episode = np.asarray(state["episode"], dtype=np.int64)
        actions = state.get("actions")
        if actions is None:
            actions = [torch.zeros(0, *self.action_shape)] * self.num_envs
        self.env.set_attr("pending_restore", [(int(k), np.asarray(a.cpu().numpy() if torch.is_tensor(a) else a))
                                              for k, a in zip(episode, actions)])
        obs = _stack_obs(list(self.env.call("apply_restore")))
        return self.init_spec(to_obs_dict(obs, self.device))

    def step_env(self, action: torch.Tensor) -> StepResult:
        # gymnasium steps the N envs itself (processes or a loop); numpy at this boundary
        obs, reward, terminated, truncated, info = self.env.step(action.cpu().numpy())
        done = np.logical_or(terminated, truncated)
        final_obs = obs
        if done.any():
            final_obs = _replace_rows(obs, info["final_obs"], done)
        final_info = info.get("final_info", {})
        metrics = {}
        for key in self._info_keys:
            # a finished env's value of this step is in final_info (info holds its reset's)
            now, fin = info.get(key), final_info.get(key)
            if now is None and fin is None:
                continue
            if fin is not None:
                now = np.where(done, fin, np.zeros_like(fin) if now is None else now)
            metrics[key] = _metric_tensor(np.asarray(now), self.num_envs, self.device)
        return StepResult(
            obs=to_obs_dict(obs, self.device), final_obs=to_obs_dict(final_obs, self.device),
            reward=torch.as_tensor(np.asarray(reward), device=self.device).float(),
            terminated=torch.as_tensor(np.asarray(terminated), device=self.device).bool(),
            truncated=torch.as_tensor(np.asarray(truncated), device=self.device).bool(),
            info=metrics,
        )

    def episode_records(self, env_ids=None) -> list[dict | None] | None:
        if not self.has_episode_records:
            return None
        out: list[dict | None] = []
        for recs in self.env.call("last_episode_records"):  # one env per worker
            out.extend(recs)
        return out if env_ids is None else [r if i in set(env_ids) else None for i, r in enumerate(out)]

    def worker_pids(self) -> list[int]:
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


# ---------------------------------------------------------------------------------- factory
def build_vec_env(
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
) -> VecEnv:
    """The ``VecEnv`` kind for ``sim_backend`` (resolved), ``num_envs`` and ``vector``, built.

    ``torch`` -> ``vec_torch.TorchVecEnv`` (imported here, and nothing before it touches
    ManiSkill); the CPU sim with N > 1 or an explicit ``vector`` -> ``GymVecEnv``; otherwise
    (the GPU sim, or one CPU env) -> ``ManiSkillBatchVecEnv``. The other arguments are the
    ``VecEnv`` ones, passed on by keyword.
    """
    backend = resolve_sim_backend(sim_backend)
    check_vec_args(obs_mode, vector, purpose, num_envs, seed)
    kwargs = dict(task=task, num_envs=num_envs, obs_mode=obs_mode, vector=vector, env_kwargs=env_kwargs,
                  device=device, seed=seed, purpose=purpose, ignore_terminations=ignore_terminations)
    if backend == "torch":
        from cvm_bench.agents import vec_torch

        return vec_torch.TorchVecEnv(**kwargs)
    if backend == "cpu" and (num_envs > 1 or vector != "auto"):
        return GymVecEnv(**kwargs)
    if backend != "cpu" and vector != "auto":
        warnings.warn(f"vector={vector!r} applies to the CPU sim only; {backend} runs one batch", stacklevel=2)
    return ManiSkillBatchVecEnv(**kwargs, sim_backend=backend)


def make_vec_env(cfg, purpose: str = "train", num_envs: int | None = None, device: str | None = None) -> VecEnv:
    """Build the ``VecEnv`` of a ``TrainConfig`` for ``purpose`` (``train`` or ``eval``).

    Eval envs use ``cfg.env_kwargs`` updated with ``cfg.eval_env_kwargs`` and their own episode
    seeds, and never end an episode on success (``ignore_terminations``, ManiSkill's evaluation
    convention): every evaluation episode runs the full horizon, so coverage is read over the same
    budget whatever the success (the paper's "fixed number of timesteps"), and success is
    ``success_once``. The train envs ignore terminations in reward-free runs only.
    """
    if purpose not in PURPOSES:
        raise ValueError(f"unknown purpose {purpose!r}; valid values: {', '.join(PURPOSES)}")
    env_kwargs = dict(cfg.env_kwargs)
    if purpose == "eval":
        env_kwargs.update(getattr(cfg, "eval_env_kwargs", None) or {})
    return build_vec_env(
        cfg.task, num_envs=cfg.num_envs if num_envs is None else num_envs, obs_mode=cfg.obs_mode,
        sim_backend=cfg.sim_backend, vector=cfg.vector, env_kwargs=env_kwargs, device=device or cfg.device,
        seed=cfg.seed, purpose=purpose, ignore_terminations=purpose == "eval" or bool(cfg.reward_free),
    )
