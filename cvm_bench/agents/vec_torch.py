"""The ``VecEnv`` kind of the batched torch simulator (``sim_backend="torch"``; room coverage only).

One :class:`cvm_bench.sim.room_env.TorchRoomCoverageEnv` of N envs on one device (CPU or CUDA),
with its own masked auto-reset: no Python loop over envs, no host sync per step, no worker
processes. It keeps the ``VecEnv`` contract (:class:`cvm_bench.agents.envs.VecEnv`) as the
ManiSkill kinds do:

- env i's k-th episode has seed ``episode_seed(seed, purpose, i, k)`` (computed on the device),
  so the CPU vector envs and this kind play the same layouts, starts and goals per (seed, env, episode);
- varied layouts are redrawn every episode of every env, as each one-env CPU worker does
  (``reconfiguration_freq=1``; pass ``env_kwargs={"reconfiguration_freq": 0}`` to keep each env's
  first draw, ManiSkill's GPU-batch default);
- observations are flattened as ManiSkill's ``FlattenRGBDObservationWrapper`` does: ``state``
  (odometry, scan, goal detection; or the privileged state), ``depth`` int16 mm, ``rgb`` uint8;
- ``state_dict`` is a snapshot of the simulator (every tensor, the fog bit-packed), so a resumed
  run continues bit for bit.

Nothing here imports SAPIEN or ManiSkill.
"""

from __future__ import annotations

import numpy as np
import torch

from cvm_bench.agents.types import Obs
from cvm_bench.agents.vec_base import StepResult, VecEnv
from cvm_bench.metrics import declared_metrics

__all__ = ["TorchVecEnv"]


class TorchVecEnv(VecEnv):
    """N room-coverage envs on the batched torch simulator (kind ``torch``; see the module docstring).

    ``device``: where the simulator runs and every tensor lives (``auto``: CUDA when available,
    else the CPU). ``vector`` has no meaning here (one batch) and is ignored.
    """

    kind = "torch"

    def __init__(self, task: str, num_envs: int = 1, obs_mode: str = "state", vector: str = "auto",
                 env_kwargs: dict | None = None, device: str = "auto", seed: int = 0, purpose: str = "train",
                 ignore_terminations: bool = False):
        super().__init__(task=task, num_envs=num_envs, obs_mode=obs_mode, vector=vector, env_kwargs=env_kwargs,
                         device=device, seed=seed, purpose=purpose, ignore_terminations=ignore_terminations)
        from cvm_bench.sim import task_class
        from cvm_bench.sim.room_env import resolve_device

        cls = task_class(task)
        kwargs = dict(self.env_kwargs)
        varied = all(kwargs.get(k) is None for k in ("layout_seed", "floor_plan")) and (
            kwargs.get("layout_pool") is None or len(kwargs["layout_pool"]) > 1)
        if varied:
            kwargs.setdefault("reconfiguration_freq", 1)
        sim_device = resolve_device(device)
        self.env = cls(num_envs=self.num_envs, obs_mode=obs_mode, device=sim_device, auto_reset=True,
                       ignore_terminations=self.ignore_terminations, **kwargs)
        self.init_device(sim_device)
        self.init_action_space(self.env.single_action_space)
        self.max_episode_steps = self.env.max_episode_steps
        self.domain = cls.domain
        self.has_episode_records = True
        self.metrics = declared_metrics(cls)
        self._keys = tuple(dict.fromkeys(m.info_key for m in self.metrics))
        self._first = True
        from cvm_bench.sim.spaces import FlattenObservation

        self._flatten = FlattenObservation(self.env)

    # ------------------------------------------------------------------ observations
    def _flat(self, obs) -> Obs:
        """The env's observation -> {"state", "depth", "rgb"} tensors on ``device`` (ManiSkill's flattening)."""
        out = self._flatten.observation(obs)
        return {k: v.to(self.device) for k, v in out.items()} if isinstance(out, dict) else {"state": out.to(self.device)}

    # ------------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None) -> Obs:
        self._warn_seed(seed)
        counters = self.env.unwrapped.episode_counters if not self._first else torch.zeros(self.num_envs)
        obs, _ = self.env.reset(seed=self.seed, options=dict(purpose=self.purpose, episode=counters.long(),
                                                             reconfigure=self._first))
        self._first = False
        return self.init_spec(self._flat(obs))

    @property
    def episode_counters(self) -> np.ndarray:
        return self.env.episode_counters.cpu().numpy().astype(np.int64)

    def reset_episode_counters(self) -> None:
        self.env._ep_count = torch.zeros_like(self.env._ep_count)
        self._first = True  # the next reset() starts episodes 0 again, layouts included

    def state_dict(self) -> dict:
        state = self.state_header()
        state["episode"] = self.episode_counters.tolist()
        state["sim"] = self.env.get_state_dict()
        return state

    def load_state_dict(self, state: dict) -> Obs:
        """Restore the simulator snapshot of ``state_dict()``: the run continues bit for bit."""
        self.check_state(state)
        if "sim" not in state:
            raise ValueError("TorchVecEnv.load_state_dict: the state has no 'sim' snapshot (saved by another kind?)")
        self.env.set_state_dict(state["sim"])
        self._first = False
        return self.init_spec(self._flat(self.env._get_obs()))

    # ------------------------------------------------------------------ step
    def step_env(self, action: torch.Tensor) -> StepResult:
        obs, reward, terminated, truncated, info = self.env.step(action.to(self.env.device))
        final = info["final_info"]
        return StepResult(
            obs=self._flat(obs), final_obs=self._flat(info["final_observation"]),
            reward=reward.to(self.device).float(), terminated=terminated.to(self.device),
            truncated=truncated.to(self.device),
            info={k: (final[k].to(self.device) if final[k].dtype == torch.bool else final[k].to(self.device).float())
                  for k in self._keys if k in final},
        )

    def episode_records(self, env_ids=None) -> list[dict | None]:
        return self.env.last_episode_records(env_ids)

    def close(self) -> None:
        self.env.close()
