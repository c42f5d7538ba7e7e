"""The ``VecEnv`` contract: the base class every kind of env batch subclasses, and ``StepResult``.

The kinds live in their own modules and subclass ``VecEnv`` from here: ``ManiSkillBatchVecEnv``
and ``GymVecEnv`` in ``cvm_bench.agents.envs`` (which also holds the factory, ``build_vec_env`` /
``make_vec_env``), ``TorchVecEnv`` in ``cvm_bench.agents.vec_torch``. Because the factory imports
the kinds, a kind imports this module, never the factory's: the import graph stays one-way. This
module imports neither ManiSkill nor SAPIEN.
"""

from __future__ import annotations

import abc
import warnings
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

from cvm_bench.agents.env_worker import PURPOSES
from cvm_bench.agents.types import EnvSpec, Obs
from cvm_bench.metrics import Metric

__all__ = ["OBS_MODES", "VECTOR_MODES", "StepResult", "VecEnv", "check_vec_args"]

OBS_MODES = ("state", "rgb", "depth", "rgbd", "egocentric")  # egocentric: the torch simulator's image-free mode
VECTOR_MODES = ("auto", "async", "sync")


@dataclass
class StepResult:
    """One vector step. All tensors (N, ...) on the VecEnv device.

    obs: observation to act on next (the reset observation where an episode ended).
    final_obs: s_{t+1} of the transition: equals ``obs`` except where done, where it is the
        final observation of the finished episode.
    reward: (N,) float32. terminated, truncated: (N,) bool.
    info: the declared metrics' ``info`` keys (``Metric.info_key`` of ``VecEnv.metrics``, e.g.
        ``success``, ``coverage``) -> (N,) tensor of this step, before any reset (where an episode
        ended: its last step's value); bool for flags, float32 otherwise. A key the env did not
        report this step is absent.
    """

    obs: Obs
    final_obs: Obs
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    info: dict[str, torch.Tensor] = field(default_factory=dict)


def check_vec_args(obs_mode, vector, purpose, num_envs, seed) -> None:
    """ValueError naming the bad constructor argument (shared by every kind and the factory)."""
    if obs_mode not in OBS_MODES:
        raise ValueError(f"unknown obs_mode {obs_mode!r}; valid values: {', '.join(OBS_MODES)}")
    if vector not in VECTOR_MODES:
        raise ValueError(f"unknown vector mode {vector!r}; valid values: {', '.join(VECTOR_MODES)}")
    if purpose not in PURPOSES:
        raise ValueError(f"unknown purpose {purpose!r}; valid values: {', '.join(PURPOSES)}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r}; must be an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed={seed!r}; must be an integer")


class VecEnv(abc.ABC):
    """N envs behind one torch interface: the contract every kind keeps.

    A kind subclasses this, calls ``super().__init__`` with the shared arguments, sets the
    attributes marked "kind" below (``init_device``, ``init_action_space``, plain assignment),
    and implements the abstract methods; ``cvm_bench.agents.envs.build_vec_env`` picks the kind.
    Every kind auto-resets in the same step (``StepResult``), seeds env i's k-th episode with
    ``episode_seed(seed, purpose, i, k)`` and reports the task's declared metrics.

    Args (every kind takes these, by keyword): task, num_envs, obs_mode (``state``/``rgb``/
    ``depth``/``rgbd``), vector (``auto``/``async``/``sync``: the CPU vectorisation; an explicit
    mode is honoured at any N on the CPU sim), env_kwargs (for the task's constructor, e.g.
    ``gym.make``), device (``auto``: the env's own device), seed (the run seed of the episode
    seeds), purpose (``train``/``eval``: separate episode streams), ignore_terminations
    (success/failure never end an episode, only the time limit does; the metrics are still
    reported).

    Attributes:
        num_envs, task, obs_mode, vector, env_kwargs, seed, purpose, ignore_terminations: as given.
        kind (class or instance attribute): ``maniskill``, ``async``, ``sync``, ...; stored in
            ``state_dict``.
        device (kind, through ``init_device``): where every tensor in and out lives.
        spec: ``EnvSpec``, None until the first ``reset``/``load_state_dict`` (``init_spec``).
        max_episode_steps (kind): the time limit, or None.
        discrete, action_shape, num_actions, action_low, action_high (kind, through
            ``init_action_space``): Discrete -> (True, (), n, None, None); Box -> (False, shape,
            None, low, high) with low/high float32 tensors on ``device``.
        domain (kind): ``navigation`` or ``manipulation`` (fills ``EnvSpec.domain``).
        has_episode_records (kind): whether ``episode_records()`` returns records.
        metrics (kind): the task's ``cvm_bench.metrics.Metric`` declarations; ``step`` reports
            their ``info_key`` values in ``StepResult.info``.

    Methods:
        reset() -> Obs: start episode k_i of every env i (``episode_seed(seed, purpose, i, k_i)``);
            obs (N, ...); sets ``spec``.
        step(action) -> StepResult: ``action`` (N, *A) on ``device``, clipped / cast by
            ``env_action``, then ``step_env``; auto-resets finished envs in the same step and
            advances their k_i.
        state_dict() -> dict (torch.save-able; ``state_header()`` keys plus ``episode`` (k_i per
            env) and what the kind needs) / load_state_dict(state) -> Obs: rebuild the current
            episodes; ValueError when the state is another env's (``check_state``).
        episode_counters -> (N,) int64 numpy array of k_i; reset_episode_counters(): k_i = 0.
        episode_records() -> per env the record of its last finished episode, or None.
        worker_pids() -> process ids of worker processes (none by default).
        close().
    """

    kind: str = ""
    metrics: tuple[Metric, ...] = ()

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        obs_mode: str = "state",
        vector: str = "auto",
        env_kwargs: dict | None = None,
        device: str = "auto",
        seed: int = 0,
        purpose: str = "train",
        ignore_terminations: bool = False,
    ):
        check_vec_args(obs_mode, vector, purpose, num_envs, seed)
        self.task, self.num_envs, self.obs_mode, self.vector = task, int(num_envs), obs_mode, vector
        self.env_kwargs = dict(env_kwargs or {})
        self.seed, self.purpose, self.ignore_terminations = int(seed), purpose, bool(ignore_terminations)
        self.requested_device = device
        self.spec: EnvSpec | None = None
        self.max_episode_steps: int | None = None
        self.domain = "manipulation"
        self.has_episode_records = False

    # ------------------------------------------------------------------------------ for the kinds
    def init_device(self, env_device: torch.device | str) -> None:
        """``device`` = the requested one, or ``env_device`` when it was ``auto``."""
        self.device = torch.device(env_device) if self.requested_device == "auto" else torch.device(self.requested_device)

    def init_action_space(self, space: gym.Space) -> None:
        """The action attributes from one env's space (after ``init_device``); ValueError (after
        ``close()``) for a space that is neither Discrete nor Box."""
        if isinstance(space, gym.spaces.Discrete):
            self.discrete = True
            self.action_shape: tuple[int, ...] = ()
            self.num_actions: int | None = int(space.n)
            self.action_low = self.action_high = None
        elif isinstance(space, gym.spaces.Box):
            self.discrete = False
            self.action_shape = tuple(space.shape)
            self.num_actions = None
            self.action_low = torch.as_tensor(space.low, device=self.device, dtype=torch.float32)
            self.action_high = torch.as_tensor(space.high, device=self.device, dtype=torch.float32)
        else:
            self.close()
            raise ValueError(f"task {self.task!r}: unsupported action space {space}; "
                             "the env must give a Box or Discrete space (Dict spaces of Boxes are flattened)")

    def init_spec(self, obs: Obs) -> Obs:
        """Set ``spec`` from the first batched observation (later calls keep it); returns ``obs``."""
        if self.spec is None:
            self.spec = EnvSpec(
                obs_shapes={k: tuple(v.shape[1:]) for k, v in obs.items()},
                action_shape=self.action_shape, num_actions=self.num_actions,
                num_envs=self.num_envs, device=self.device, domain=self.domain,
            )
        return obs

    def state_header(self) -> dict:
        """The identity keys of ``state_dict()``: task, num_envs, seed, purpose, kind."""
        return {"task": self.task, "num_envs": self.num_envs, "seed": self.seed, "purpose": self.purpose,
                "kind": self.kind}

    def check_state(self, state) -> None:
        """ValueError unless ``state`` is a ``state_dict()`` of an env with this task, N, seed and purpose."""
        name = type(self).__name__
        if not isinstance(state, dict) or "episode" not in state:
            raise ValueError(f"{name}.load_state_dict: expected the dict of VecEnv.state_dict(), got {type(state).__name__}")
        for key in ("task", "num_envs", "seed", "purpose"):
            if state.get(key) != getattr(self, key):
                raise ValueError(f"{name}.load_state_dict: state has {key}={state.get(key)!r}, this env has "
                                 f"{key}={getattr(self, key)!r}")

    # ------------------------------------------------------------------------------ the contract
    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> Obs:
        """Start episode k_i of every env i (the counters; 0 after construction): obs (N, ...).

        Sets ``spec``. Each env is reset with ``episode_seed(seed, purpose, i, k_i)``. ``seed`` is
        a deprecated, ignored argument (episode seeds come from the run seed and the counters).
        """

    @abc.abstractmethod
    def step_env(self, action: torch.Tensor) -> StepResult:
        """The kind's step of an ``env_action`` (N, *A) on ``device`` (see ``step``)."""

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """``state_header()``, ``episode`` (k_i per env) and what rebuilds the current episodes."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> Obs:
        """Rebuild every env's current episode from ``state_dict()``; returns the obs to act on next."""

    @property
    @abc.abstractmethod
    def episode_counters(self) -> np.ndarray:
        """(N,) int64 host array: k_i, the index of the episode env i plays now."""

    @abc.abstractmethod
    def reset_episode_counters(self) -> None:
        """Set every env's episode counter k_i to 0 (the next ``reset()`` replays episodes 0)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the envs (processes, sim)."""

    def env_action(self, action: torch.Tensor) -> torch.Tensor:
        """Policy action (N, *A) -> what the env is given: clipped to the Box bounds, or int64 indices."""
        if self.discrete:
            return action.long()
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def step(self, action: torch.Tensor) -> StepResult:
        """Step all envs with ``action`` (N, *A) on ``self.device`` (see ``env_action``)."""
        return self.step_env(self.env_action(action))

    def episode_records(self, env_ids=None) -> list[dict | None] | None:
        """Per env, the record of its last finished episode (room coverage), or None if the task has none;
        ``env_ids``: only those envs' records are built (the others are None)."""
        return None

    def worker_pids(self) -> list[int]:
        """Process ids of the kind's worker processes (none here)."""
        return []

    def _warn_seed(self, seed) -> None:
        if seed is not None:
            warnings.warn("VecEnv.reset(seed=...) is ignored: episode seeds come from the run seed and the "
                          "episode counters (see reset_episode_counters)", DeprecationWarning, stacklevel=3)
