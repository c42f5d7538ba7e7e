"""Read a collected dataset into device tensors: transitions, trajectory order, padded views.

``OfflineData`` keeps every observation once: ``frames[k]`` holds, trajectory after
trajectory, the T_j + 1 observations of trajectory j (the reset observation first), and
transition i reads ``frames[k][obs_index[i]]`` as s_t and ``frames[k][obs_index[i] + 1]``
as s_{t+1}. Transitions are numbered in trajectory order (trajectory 0's steps first).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cvm_bench.agents.types import EnvSpec, Obs, RolloutBatch
from cvm_bench.offline.datasets import CARD_NAME, H5_NAME, JSON_NAME
from cvm_bench.tasks import task_fact


@dataclass
class OfflineData:
    """A dataset on one device. L transitions, M trajectories.

    frames: per obs key (L + M, *shape) (uint8 images stay uint8, state float32).
    obs_index: (L,) int64 row of s_t in ``frames`` (s_{t+1} is the next row).
    actions: (L, A) float32, or (L,) int64 for discrete actions.
    rewards: (L,) float32. terminated, truncated, success: (L,) bool.
    traj_id: (L,) int64 trajectory of each transition; lengths: (M,) int64; starts: (M,) first transition.
    card, env_info: the dataset card and ManiSkill ``env_info`` (env_id, env_kwargs, max_episode_steps).
    """

    frames: dict[str, torch.Tensor]
    obs_index: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    success: torch.Tensor
    traj_id: torch.Tensor
    lengths: torch.Tensor
    starts: torch.Tensor
    card: dict
    env_info: dict
    discrete: bool

    @property
    def num_transitions(self) -> int:
        return int(self.obs_index.shape[0])

    @property
    def num_trajectories(self) -> int:
        return int(self.lengths.shape[0])

    def obs(self, idx: torch.Tensor, next_: bool = False) -> Obs:
        """Observation dict of transitions ``idx`` (B,): s_t, or s_{t+1} with ``next_``."""
        rows = self.obs_index[idx] + int(next_)
        return {k: v[rows] for k, v in self.frames.items()}

    def spec(self, num_envs: int, device: torch.device | str = "cpu") -> EnvSpec:
        """The EnvSpec of the dataset's observations and actions for a batch of ``num_envs`` columns."""
        obs_shapes = {k: tuple(v.shape[1:]) for k, v in self.frames.items()}
        domain = task_fact(self.card["task"], "domain")
        if self.discrete:
            n = int(self.card.get("num_actions") or int(self.actions.max()) + 1)
            return EnvSpec(obs_shapes, (), n, num_envs, torch.device(device), domain)
        return EnvSpec(obs_shapes, tuple(self.actions.shape[1:]), None, num_envs, torch.device(device), domain)

    def padded(self, traj: torch.Tensor | None = None) -> tuple[RolloutBatch, torch.Tensor]:
        """Trajectories ``traj`` (default all) as one time-major batch (T_max, M') and its valid mask.

        Column j is trajectory traj[j]; rows past its end repeat its last transition (mask False),
        with ``truncated`` set on its last real row so per-episode state ends there.
        """
        traj = torch.arange(self.num_trajectories, device=self.lengths.device) if traj is None else traj
        lengths, starts = self.lengths[traj], self.starts[traj]
        T = int(lengths.max())
        t = torch.arange(T, device=lengths.device).unsqueeze(1)
        mask = t < lengths.unsqueeze(0)
        idx = starts.unsqueeze(0) + torch.minimum(t, lengths.unsqueeze(0) - 1)  # (T, M')
        flat = idx.reshape(-1)
        shape = idx.shape

        def grid(x: torch.Tensor) -> torch.Tensor:
            return x[flat].reshape(*shape, *x.shape[1:])

        obs = {k: v.reshape(*shape, *v.shape[1:]) for k, v in self.obs(flat).items()}
        nxt = {k: v.reshape(*shape, *v.shape[1:]) for k, v in self.obs(flat, next_=True).items()}
        last = t == (lengths.unsqueeze(0) - 1)
        term = grid(self.terminated) & mask
        batch = RolloutBatch(obs=obs, next_obs=nxt, actions=grid(self.actions), rewards=grid(self.rewards) * mask,
                             terminated=term, truncated=(last & ~term) | ~mask)
        return batch, mask


def load(dataset_dir: str | Path, device: torch.device | str = "cpu") -> OfflineData:
    """Load ``trajectories.h5`` / ``.json`` / ``card.json`` of a dataset directory onto ``device``.

    Raises ValueError when the directory holds no complete dataset (run ``cvm-bench collect``).
    """
    import h5py

    d = Path(dataset_dir)
    missing = [n for n in (H5_NAME, JSON_NAME, CARD_NAME) if not (d / n).is_file()]
    if missing:
        raise ValueError(f"dataset directory {str(d)!r} lacks {', '.join(missing)}; "
                         f"create it with `cvm-bench collect TASK --out {d}`")
    card = json.loads((d / CARD_NAME).read_text())
    meta = json.loads((d / JSON_NAME).read_text())
    frames: dict[str, list[np.ndarray]] = {}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("actions", "rewards", "terminated", "truncated", "success")}
    lengths = []
    with h5py.File(d / H5_NAME, "r") as f:
        for ep in meta["episodes"]:
            g = f[f"traj_{ep['episode_id']}"]
            for k in g["obs"]:
                frames.setdefault(k, []).append(g["obs"][k][:])
            for k in cols:
                cols[k].append(g[k][:])
            lengths.append(int(g["actions"].shape[0]))
    dev = torch.device(device)
    lengths_t = torch.tensor(lengths, dtype=torch.int64)
    starts = torch.cumsum(lengths_t, 0) - lengths_t
    traj_id = torch.repeat_interleave(torch.arange(len(lengths)), lengths_t)
    # row of s_t: trajectory j's frames start at starts[j] + j (each trajectory has one extra frame)
    obs_index = torch.arange(int(lengths_t.sum())) + traj_id
    actions = np.concatenate(cols["actions"])
    discrete = np.issubdtype(actions.dtype, np.integer)
    actions_t = torch.from_numpy(actions.reshape(-1) if discrete else actions.astype(np.float32))
    card = {**card, "num_actions": card.get("num_actions")}
    return OfflineData(
        frames={k: torch.from_numpy(np.concatenate(v)).to(dev) for k, v in frames.items()},
        obs_index=obs_index.to(dev), actions=actions_t.to(dev),
        rewards=torch.from_numpy(np.concatenate(cols["rewards"]).astype(np.float32)).to(dev),
        terminated=torch.from_numpy(np.concatenate(cols["terminated"])).to(dev),
        truncated=torch.from_numpy(np.concatenate(cols["truncated"])).to(dev),
        success=torch.from_numpy(np.concatenate(cols["success"])).to(dev),
        traj_id=traj_id.to(dev), lengths=lengths_t.to(dev), starts=starts.to(dev),
        card=card, env_info=meta["env_info"], discrete=discrete,
    )
