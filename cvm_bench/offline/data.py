"""Read a collected dataset into device tensors: transitions, trajectory order, padded views.

``OfflineData`` keeps every observation once: ``frames[k]`` holds, trajectory after
trajectory, the T_j + 1 observations of trajectory j (the reset observation first), and
transition i reads ``frames[k][obs_index[i]]`` as s_t and ``frames[k][obs_index[i] + 1]``
as s_{t+1}. Transitions are numbered in trajectory order (trajectory 0's steps first).
"""

from __future__ import annotations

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
    expert_actions: like ``actions``, the solver's actions before the collection's noise (DART-style labels), or
        None for a dataset that lacks them (collected before they were recorded).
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
    expert_actions: torch.Tensor | None = None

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


# the observation keys a dataset of each obs mode must hold (FlattenRGBDObservationWrapper's layout)
_OBS_KEYS = {"state": ("state",), "rgb": ("rgb",), "depth": ("depth",), "rgbd": ("rgb", "depth"),
             "egocentric": ("state",)}  # the torch simulator's vector-only mode (odometry, scan, goal detection)
_ARRAYS = ("actions", "rewards", "terminated", "truncated", "success")  # (T, ...) rows per trajectory
_CARD_FIELDS = {"task": str, "obs_mode": str, "episodes": int, "transitions": int, "action_space": dict,
                "env_kwargs": dict}


def _read_card_and_meta(d: Path) -> tuple[dict, dict]:
    """card.json and trajectories.json, parsed and checked against each other (CorruptFileError naming the file
    and the field)."""
    from cvm_bench.errors import CorruptFileError, read_json

    card_path, json_path = d / CARD_NAME, d / JSON_NAME
    card = read_json(card_path, "a dataset card (an object)")
    for field, kind in _CARD_FIELDS.items():
        if field not in card:
            raise CorruptFileError(card_path, f"has no {field!r} field")
        if not isinstance(card[field], kind) or isinstance(card[field], bool):
            raise CorruptFileError(card_path, f"field {field!r} is {card[field]!r}, expected a {kind.__name__}")
    if card["obs_mode"] not in _OBS_KEYS:
        raise CorruptFileError(card_path, f"field 'obs_mode' is {card['obs_mode']!r}; valid values: "
                                          f"{', '.join(_OBS_KEYS)}")
    for field in ("scene_version", "solver_version"):  # absent: collected before they had versions, the first
        version = card.setdefault(field, 1)
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise CorruptFileError(card_path, f"field {field!r} is {version!r}, expected an int >= 1")
    meta = read_json(json_path, "ManiSkill trajectory metadata (an object with env_info and episodes)")
    env_info, episodes = meta.get("env_info"), meta.get("episodes")
    if not isinstance(env_info, dict) or "env_id" not in env_info:
        raise CorruptFileError(json_path, "has no env_info.env_id")
    if not isinstance(episodes, list):
        raise CorruptFileError(json_path, f"field 'episodes' is {type(episodes).__name__}, expected a list")
    if not episodes:
        raise CorruptFileError(json_path, "lists no episodes")
    if env_info["env_id"] != card["task"]:
        raise CorruptFileError(json_path, f"env_info.env_id is {env_info['env_id']!r} but {CARD_NAME} says task "
                                          f"{card['task']!r}: the files belong to different datasets")
    if len(episodes) != card["episodes"]:
        raise CorruptFileError(json_path, f"lists {len(episodes)} episodes but {CARD_NAME} says {card['episodes']}")
    for i, ep in enumerate(episodes):
        if not isinstance(ep, dict) or isinstance(ep.get("episode_id"), bool) or not isinstance(ep.get("episode_id"), int):
            raise CorruptFileError(json_path, f"episodes[{i}] has no integer episode_id")
    mode = card["env_kwargs"].get("control_mode")
    for i, ep in enumerate(episodes):
        if ep.get("control_mode", mode) != mode:
            raise CorruptFileError(json_path, f"episodes[{i}] control_mode is {ep.get('control_mode')!r} but "
                                              f"{CARD_NAME} says {mode!r}")
    return card, meta


def _read_trajectories(d: Path, card: dict, meta: dict) -> tuple[dict[str, list], dict[str, list], list[int]]:
    """Every trajectory of trajectories.h5 (the ones trajectories.json lists), checked: the groups and arrays are
    there, obs holds T + 1 rows and the others T, the obs keys and shapes agree across trajectories and with the
    card's obs mode, actions match the card's action space, the counts match the card."""
    import h5py

    from cvm_bench.errors import CorruptFileError

    h5_path = d / H5_NAME
    space = card["action_space"]
    try:
        f = h5py.File(h5_path, "r")
    except OSError as e:  # h5py: truncated, garbage, not HDF5
        raise CorruptFileError(h5_path, f"not a readable HDF5 file ({e})") from None
    frames: dict[str, list[np.ndarray]] = {}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in _ARRAYS}
    lengths: list[int] = []
    shapes: dict[str, tuple] = {}
    try:
        with f:
            for ep in meta["episodes"]:
                name = f"traj_{ep['episode_id']}"
                where = f"{name} (listed in {JSON_NAME})"
                if name not in f or not isinstance(f[name], h5py.Group):
                    raise CorruptFileError(h5_path, f"has no group {where}")
                g = f[name]
                for k in ("obs", *_ARRAYS):
                    if k not in g:
                        raise CorruptFileError(h5_path, f"{name} has no {k!r} array")
                if not isinstance(g["obs"], h5py.Group) or not len(g["obs"]):
                    raise CorruptFileError(h5_path, f"{name}/obs holds no observation arrays")
                T = int(g["actions"].shape[0]) if g["actions"].shape else 0
                if T < 1:
                    raise CorruptFileError(h5_path, f"{name} holds no actions")
                for k in _ARRAYS[1:]:
                    if not g[k].shape or g[k].shape[0] != T:
                        raise CorruptFileError(h5_path, f"{name}/{k} has {g[k].shape[:1] or 'no'} rows, expected "
                                                        f"{T} (one per action)")
                keys = sorted(g["obs"])
                if not shapes:
                    need = [k for k in _OBS_KEYS[card["obs_mode"]] if k not in keys]
                    if need:
                        raise CorruptFileError(h5_path, f"{name}/obs has keys {keys}, but obs_mode "
                                                        f"{card['obs_mode']!r} ({CARD_NAME}) needs {need}")
                    shapes = {k: tuple(g["obs"][k].shape[1:]) for k in keys}
                elif keys != sorted(shapes):
                    raise CorruptFileError(h5_path, f"{name}/obs has keys {keys}, the first trajectory {sorted(shapes)}")
                for k in keys:
                    arr = g["obs"][k]
                    if arr.shape[0] != T + 1:
                        raise CorruptFileError(h5_path, f"{name}/obs/{k} has {arr.shape[0]} rows, expected {T + 1} "
                                                        f"(actions + 1: the reset observation first)")
                    if tuple(arr.shape[1:]) != shapes[k]:
                        raise CorruptFileError(h5_path, f"{name}/obs/{k} rows have shape {tuple(arr.shape[1:])}, "
                                                        f"the first trajectory's {shapes[k]}")
                    frames.setdefault(k, []).append(arr[:])
                    if np.issubdtype(frames[k][-1].dtype, np.floating) and not np.isfinite(frames[k][-1]).all():
                        raise CorruptFileError(h5_path, f"{name}/obs/{k} holds non-finite values")
                for k in _ARRAYS:
                    cols[k].append(g[k][:])
                if not np.isfinite(cols["rewards"][-1].astype(np.float64)).all():
                    raise CorruptFileError(h5_path, f"{name}/rewards hold non-finite values")
                _check_actions(h5_path, name, cols["actions"][-1], space)
                if "expert_actions" in g:  # the solver's actions before the noise (newer datasets)
                    expert = g["expert_actions"][:]
                    if expert.shape != cols["actions"][-1].shape:
                        raise CorruptFileError(h5_path, f"{name}/expert_actions has shape {expert.shape}, its actions "
                                                        f"{cols['actions'][-1].shape}")
                    _check_actions(h5_path, name, expert, space)
                    cols.setdefault("expert_actions", []).append(expert)
                if ep.get("elapsed_steps", T) != T:
                    raise CorruptFileError(d / JSON_NAME, f"{name}: elapsed_steps is {ep['elapsed_steps']} but "
                                                          f"{H5_NAME} holds {T} actions")
                lengths.append(T)
    except CorruptFileError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:  # h5py reading a damaged dataset
        raise CorruptFileError(h5_path, f"cannot be read ({type(e).__name__}: {e})") from None
    if sum(lengths) != card["transitions"]:
        raise CorruptFileError(d / CARD_NAME, f"says {card['transitions']} transitions but {H5_NAME} holds "
                                              f"{sum(lengths)}")
    return frames, cols, lengths


def _check_actions(h5_path: Path, name: str, actions: np.ndarray, space: dict) -> None:
    from cvm_bench.errors import CorruptFileError

    if "num_actions" in space:
        n = int(space["num_actions"])
        if not np.issubdtype(actions.dtype, np.integer):
            raise CorruptFileError(h5_path, f"{name}/actions are {actions.dtype}, expected integers (Discrete({n}))")
        if actions.size and (actions.min() < 0 or actions.max() >= n):
            raise CorruptFileError(h5_path, f"{name}/actions hold values outside [0, {n})")
        return
    dim = len(space.get("low", ()))
    if actions.ndim != 2 or actions.shape[1] != dim:
        raise CorruptFileError(h5_path, f"{name}/actions have shape {actions.shape}, expected (T, {dim}) "
                                        f"(the card's action space)")
    if not np.isfinite(actions).all():
        raise CorruptFileError(h5_path, f"{name}/actions hold non-finite values")


def load(dataset_dir: str | Path, device: torch.device | str = "cpu") -> OfflineData:
    """Load ``trajectories.h5`` / ``.json`` / ``card.json`` of a dataset directory onto ``device``.

    Raises ValueError when the directory holds no complete dataset (run ``cvm-bench collect``), and
    ``CorruptFileError`` (exit 1 on the command line) naming the file and what is wrong when the files are
    damaged, incomplete or at odds with each other (see :func:`_read_card_and_meta`, :func:`_read_trajectories`).
    """
    d = Path(dataset_dir)
    missing = [n for n in (H5_NAME, JSON_NAME, CARD_NAME) if not (d / n).is_file()]
    if missing:
        raise ValueError(f"dataset directory {str(d)!r} lacks {', '.join(missing)}; "
                         f"create it with `cvm-bench collect TASK --out {d}`")
    card, meta = _read_card_and_meta(d)
    frames, cols, lengths = _read_trajectories(d, card, meta)
    dev = torch.device(device)
    lengths_t = torch.tensor(lengths, dtype=torch.int64)
    starts = torch.cumsum(lengths_t, 0) - lengths_t
    traj_id = torch.repeat_interleave(torch.arange(len(lengths)), lengths_t)
    # row of s_t: trajectory j's frames start at starts[j] + j (each trajectory has one extra frame)
    obs_index = torch.arange(int(lengths_t.sum())) + traj_id
    actions = np.concatenate(cols["actions"])
    discrete = np.issubdtype(actions.dtype, np.integer)
    actions_t = torch.from_numpy(actions.reshape(-1) if discrete else actions.astype(np.float32))
    expert_t = None  # only when every trajectory has them (a dataset collected before they were recorded has none)
    if len(cols.get("expert_actions", [])) == len(lengths):
        expert = np.concatenate(cols["expert_actions"])
        expert_t = torch.from_numpy(expert.reshape(-1) if discrete else expert.astype(np.float32)).to(dev)
    card = {**card, "num_actions": card.get("num_actions")}
    return OfflineData(
        frames={k: torch.from_numpy(np.concatenate(v)).to(dev) for k, v in frames.items()},
        obs_index=obs_index.to(dev), actions=actions_t.to(dev),
        rewards=torch.from_numpy(np.concatenate(cols["rewards"]).astype(np.float32)).to(dev),
        terminated=torch.from_numpy(np.concatenate(cols["terminated"]).astype(bool)).to(dev),
        truncated=torch.from_numpy(np.concatenate(cols["truncated"]).astype(bool)).to(dev),
        success=torch.from_numpy(np.concatenate(cols["success"]).astype(bool)).to(dev),
        traj_id=traj_id.to(dev), lengths=lengths_t.to(dev), starts=starts.to(dev),
        card=card, env_info=meta["env_info"], discrete=discrete, expert_actions=expert_t,
    )
