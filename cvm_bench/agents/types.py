"""The core's data types: what the trainers hand to every plug-in.

``EnvSpec`` describes one env batch; ``RolloutBatch`` is one time-major rollout
``(T, N, ...)`` on one device. The trainers (``agents/ppo.py``) and the intrinsic
rewards (``agents/intrinsic/``) both import them from here, so the core does not
depend on the plug-in package.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

import torch

Obs = dict[str, torch.Tensor]
Actor = Callable[[Obs, "torch.Generator | None"], torch.Tensor]
"""A policy as evaluation plays it: (obs of Ne envs, on their device; a generator or None) -> the (Ne, *A)
actions on that device. A trainer builds one for an evaluation (``Trainer.actor(num_envs, device)``). An actor that
keeps per-env state across steps (the temporal ensemble of an action-chunking learner) also has an
``episode_done(done)`` attribute, which the evaluator calls after every env step with the (Ne,) bool of the envs
whose episode ended there."""


@dataclass(frozen=True)
class EnvSpec:
    """What an intrinsic module needs to know about the environment batch.

    obs_shapes: per observation key, the shape of ONE env's observation, e.g.
        ``{"state": (42,)}`` or ``{"state": (29,), "rgb": (128, 128, 9)}``.
        Keys follow ManiSkill's ``FlattenRGBDObservationWrapper``: ``state``
        (float), ``rgb`` (uint8, H x W x 3*cameras), ``depth`` (H x W x cameras).
    action_shape: shape of one env's action; ``()`` for discrete actions.
    num_actions: number of discrete actions, or None for continuous actions.
    num_envs: N, the number of parallel envs.
    device: the batch device (where ``RolloutBatch`` tensors live).
    domain: ``"navigation"`` or ``"manipulation"``: the task family, which keys the
        defaults the paper sets per domain (e.g. the policy-mixture buffer capacity,
        Table 8). The env batch fills it from the task class's ``domain`` attribute.
    """

    obs_shapes: dict[str, tuple[int, ...]]
    action_shape: tuple[int, ...]
    num_actions: int | None
    num_envs: int
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    domain: str = "manipulation"

    @property
    def is_image(self) -> bool:
        return "rgb" in self.obs_shapes or "depth" in self.obs_shapes

    @property
    def action_dim(self) -> int:
        """Width of an action as a model input (one-hot width when discrete)."""
        if self.num_actions is not None:
            return self.num_actions
        n = 1
        for s in self.action_shape:
            n *= s
        return n


def _wide(x: torch.Tensor) -> torch.Tensor:
    """A contiguous (M, ...) tensor as an (M, W) view of the widest integer type that divides one row's bytes: the
    row copies and gathers of the rollout store run element by element, so 8-byte elements make them several times
    faster than 1-byte ones (uint8 images). The bits are untouched (``_narrow`` views them back)."""
    row = math.prod(x.shape[1:]) * x.element_size()
    flat = x.reshape(x.shape[0], math.prod(x.shape[1:]))  # a view: the store's tensors are contiguous (a write must reach them)
    for dt, size in ((torch.int64, 8), (torch.int32, 4), (torch.int16, 2)):
        if row and row % size == 0:
            return flat.view(dt)
    return flat.view(torch.uint8)


def _narrow(w: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``_wide``'s inverse: (M, W) -> (M, *like.shape[1:]) of like's dtype."""
    return w.view(like.dtype).reshape(w.shape[0], *like.shape[1:])


def final_capacity_default(num_steps: int, num_envs: int) -> int:
    """Final observations a trainer's rollout store holds before it grows: half its T x N transitions.

    The store knows only a host-side bound on its packed count (N more rows per step) and reads the count (one
    host read) when that bound reaches the room. With half the transitions' room, a rollout in which fewer than
    N episodes end reads it once or twice (half-way through, and maybe near the end), never per step, and the
    store grows only when more than T x N / 2 episodes end in one rollout. Observation memory: 1.5 (T x N)
    observations against 2 (T x N) for a second full copy."""
    return max(num_envs, math.ceil(num_steps * num_envs / 2))


class NextObs(Mapping):
    """s_{t+1} of a rollout's T x N transitions, flat row ``r = t * N + n``, stored once.

    Two layouts behind one interface:

    * compact (what a trainer allocates, ``NextObs.allocate``): the sequence ``seq`` (T+1, N, ...) of the
      observations the policy saw (``seq[:T]`` is the rollout's ``obs``, ``seq[T]`` the observation after the
      last step), plus the FINAL observations of the episodes that ended, packed into ``final`` (C, ...) in the
      order they ended, with ``final_row`` (T, N) int64 naming each one's row (-1 where the episode ran on).
      s_{t+1} is ``seq[t+1]`` where the episode ran on and ``final[final_row[t]]`` where it ended (``seq[t+1]``
      is then the reset observation). With the default room (``final_capacity_default``) that is 1.5 observations
      per transition against 2 for a second (T, N) copy.
    * dense (``NextObs.dense``): a (T, N, ...) dict, e.g. an offline dataset's next observations.

    Read it by rows without building the (T, N) copy: ``rows(idx)`` (an index tensor or a slice of flat rows),
    ``chunks(size)`` (consecutive row blocks) or ``networks.encode_chunked(net, next_obs)``. As a ``Mapping``
    (``next_obs[key]``, ``items()``), each value is the whole (T, N, ...) tensor of that key: a view in the dense
    layout, a fresh copy in the compact one (convenient for small batches and tests; a write into that copy
    does not reach the store: write through ``write``/``finish``, or hand a batch a ``NextObs.dense``).
    """

    def __init__(self, seq: Obs | None = None, final: Obs | None = None, final_row: torch.Tensor | None = None,
                 dense: Obs | None = None):
        if (dense is None) == (seq is None):
            raise ValueError("NextObs: give either dense (T, N, ...) tensors or seq/final/final_row")
        self._dense, self._seq, self._final, self._final_row = dense, seq, final, final_row
        ref = next(iter((dense if dense is not None else seq).values()))
        self.num_steps = ref.shape[0] - (0 if dense is not None else 1)
        self.num_envs = ref.shape[1]
        # packed-row bookkeeping of the compact layout (see ``write``)
        self._count = None if dense is not None else torch.zeros((), dtype=torch.int64, device=ref.device)
        self._bound = 0  # host-side upper bound on the rows packed so far in this rollout
        self.reads = 0  # host reads of the packed count in this rollout (diagnostics; see ``write``)
        self._spare, self._spare_at = None, -1  # the N spare rows' indices, for the capacity they were built at

    @classmethod
    def dense(cls, next_obs: Obs) -> NextObs:
        return cls(dense=dict(next_obs))

    @classmethod
    def allocate(cls, obs: Obs, capacity: int) -> NextObs:
        """The compact layout over ``obs`` (T+1, N, ...) zero-filled tensors, with room for ``capacity`` final
        observations (it grows on demand; see ``write``)."""
        T, N = next(iter(obs.values())).shape[:2]
        T -= 1
        dev = next(iter(obs.values())).device
        final = {k: torch.zeros((capacity + N, *v.shape[2:]), dtype=v.dtype, device=dev) for k, v in obs.items()}
        return cls(seq=obs, final=final, final_row=torch.full((T, N), -1, dtype=torch.int64, device=dev))

    # ---------------------------------------------------------------- the compact layout's writes
    @property
    def capacity(self) -> int:
        """Final observations the compact layout holds before it grows (0 for the dense layout)."""
        return 0 if self._final is None else next(iter(self._final.values())).shape[0] - self.num_envs

    def begin(self) -> None:
        """Start a rollout: forget the packed final observations (the allocation is kept)."""
        self._count.zero_()
        self._bound = 0
        self.reads = 0

    def write(self, t: int, obs: Obs, final_obs: Obs, done: torch.Tensor) -> None:
        """Step t: ``obs`` is s_t (N, ...), ``final_obs`` s_{t+1} of the transition (the final observation where
        ``done`` (N,) bool, else the next observation), packed on the device.

        Each done row takes the next packed row (a cumulative sum on the device); a row that ran on goes to its
        own spare row past the end (N of them: every index is written once, so the copy is deterministic on any
        device). Room is checked against a host-side bound (N more rows per step): only when the bound could pass
        the capacity is the packed count read (``_reserve``: one host read, and the store grows when it is really
        short; see ``final_capacity_default`` for how often that is).
        """
        n = done.shape[0]
        self._reserve(n)
        done = done.bool()
        ends = done.long()
        slot = self._count + torch.cumsum(ends, 0) - 1
        if self._spare_at != self.capacity:  # rebuilt only when the store grows
            self._spare, self._spare_at = self.capacity + torch.arange(n, device=done.device), self.capacity
        dest = torch.where(done, slot, self._spare)
        self._final_row[t] = torch.where(done, slot, torch.full_like(slot, -1))
        for k, v in obs.items():
            self._seq[k][t] = v
            fin = self._final[k]
            _wide(fin).index_copy_(0, dest, _wide(final_obs[k].to(fin.dtype).contiguous()))
        self._count += ends.sum()
        self._bound += n

    def finish(self, last_obs: Obs) -> None:
        """End of the rollout: ``last_obs`` (N, ...) is the observation after its last step (``seq[T]``)."""
        for k, v in last_obs.items():
            self._seq[k][self.num_steps] = v

    def _reserve(self, n: int) -> None:
        if self._bound + n <= self.capacity:
            return
        self._bound = int(self._count)  # the one host read: only when the bound reaches the capacity
        self.reads += 1
        if self._bound + n <= self.capacity:
            return
        T, N = self.num_steps, self.num_envs
        grown = min(self._bound + max(self.capacity, n), T * N)  # at least doubles; T x N always suffices
        for k, v in self._final.items():
            bigger = torch.zeros((grown + N, *v.shape[1:]), dtype=v.dtype, device=v.device)
            bigger[: self._bound] = v[: self._bound]
            self._final[k] = bigger

    # ---------------------------------------------------------------- reads
    @property
    def num_rows(self) -> int:
        return self.num_steps * self.num_envs

    def rows(self, idx: torch.Tensor | slice, keys=None) -> Obs:
        """s_{t+1} of flat rows ``idx`` (an int64 tensor (M,) or a slice): {key: (M, ...)} (``keys``: only these)."""
        if self._dense is not None:
            return {k: v.reshape(-1, *v.shape[2:])[idx] for k, v in self._dense.items() if keys is None or k in keys}
        if isinstance(idx, slice):
            start, stop, step = idx.indices(self.num_rows)
            idx = torch.arange(start, stop, step, device=self._final_row.device)
        fr = self._final_row.reshape(-1)[idx]
        ended, at = (fr >= 0)[:, None], fr.clamp_min(0)
        out = {}
        for k, v in self._seq.items():
            if keys is not None and k not in keys:
                continue
            seq = v.reshape(-1, *v.shape[2:])
            nxt = _wide(seq)[idx + self.num_envs]  # seq[t+1, n] is flat row r + N
            out[k] = _narrow(torch.where(ended, _wide(self._final[k])[at], nxt), seq)
        return out

    def chunks(self, size: int) -> Iterator[Obs]:
        """Consecutive blocks of at most ``size`` flat rows, in row order."""
        for i in range(0, self.num_rows, size):
            yield self.rows(slice(i, min(i + size, self.num_rows)))

    def flat(self) -> Obs:
        """Every row: {key: (T*N, ...)} (a view in the dense layout, a copy in the compact one)."""
        return {k: v.reshape(-1, *v.shape[2:]) for k, v in self.items()}

    @property
    def final_rows(self) -> torch.Tensor | None:
        """(T, N) int64: the packed row of each ended transition's final observation, -1 elsewhere (compact
        layout); None for the dense layout."""
        return self._final_row

    def nbytes(self) -> int:
        """Bytes this object holds beyond the rollout's ``obs`` (the packed finals and their index; the whole
        tensors in the dense layout)."""
        if self._dense is not None:
            return sum(v.numel() * v.element_size() for v in self._dense.values())
        seq_last = sum(v[0].numel() * v.element_size() for v in self._seq.values())  # seq[T]
        return (seq_last + sum(v.numel() * v.element_size() for v in self._final.values())
                + self._final_row.numel() * 8)

    # ---------------------------------------------------------------- Mapping: whole (T, N, ...) tensors
    def __getitem__(self, key: str) -> torch.Tensor:
        if self._dense is not None:
            return self._dense[key]
        out = self.rows(slice(0, self.num_rows), keys=(key,))[key]
        return out.reshape(self.num_steps, self.num_envs, *out.shape[1:])

    def __iter__(self):
        return iter(self._dense if self._dense is not None else self._seq)

    def __len__(self) -> int:
        return len(self._dense if self._dense is not None else self._seq)


@dataclass
class RolloutBatch:
    """One rollout of T steps from N envs.

    obs: observation s_t per key, (T, N, *shape) -- keys as in ``EnvSpec.obs_shapes``
        (``state`` float32, ``rgb``/``depth`` as the env gives them).
    next_obs: s_{t+1} of every transition, a ``NextObs`` (give a (T, N, *shape) dict and it is wrapped). Where
        an episode ended at step t this is the FINAL observation of that episode (not the reset observation),
        so ``(obs[t], next_obs[t])`` is always a real transition. A trainer's batch stores each observation
        once (``NextObs``'s compact layout): read it by rows (``next_obs.rows(idx)``, ``encode_chunked``).
    actions: a_t, (T, N, *action_shape); int64 (T, N) for discrete actions.
    rewards: extrinsic reward r_ext(s_t, a_t), (T, N) float32.
    terminated: (T, N) bool, the episode ended in a terminal state at step t.
    truncated: (T, N) bool, the episode was cut by the time limit at step t.
    latents: z the policy was conditioned on, (T, N, latent_dim), or None.
    logprobs: log pi(a_t | s_t, z_t) of the acting policy, (T, N) float32, or None.
    values: V(s_t) of the acting critic, (T, N, num_values) float32 (one column per value
        head: extrinsic, then intrinsic with two heads), or None.
    policy_version: index of the policy update that produced the acting policy
        (0 before the first update); the policy-mixture buffer tags data with it.
    """

    obs: Obs
    next_obs: NextObs
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    latents: torch.Tensor | None = None
    logprobs: torch.Tensor | None = None
    values: torch.Tensor | None = None
    policy_version: int = 0

    def __post_init__(self):
        if not isinstance(self.next_obs, NextObs):
            self.next_obs = NextObs.dense(self.next_obs)

    @classmethod
    def allocate(cls, num_steps: int, spec: EnvSpec, obs_dtypes: dict[str, torch.dtype],
                 latent_dim: int | None = None, num_values: int = 1,
                 final_capacity: int | None = None) -> RolloutBatch:
        """Zero-filled storage of T = ``num_steps`` steps for ``spec``'s batch, on ``spec.device``.

        A trainer allocates one batch per run and writes every step into it in place
        (``batch.next_obs.write(t, ...)`` stores s_t and the transition's s_{t+1}), so a rollout allocates
        nothing unless more episodes end in it than ``final_capacity`` final observations (default
        ``final_capacity_default(T, N)``); the store then grows once and keeps its size.
        ``obs_dtypes``: dtype per observation key (e.g. uint8 for ``rgb``).
        """
        T, N, dev = num_steps, spec.num_envs, spec.device
        seq = {k: torch.zeros((T + 1, N, *shape), dtype=obs_dtypes[k], device=dev)
               for k, shape in spec.obs_shapes.items()}
        cap = final_capacity_default(T, N) if final_capacity is None else int(final_capacity)
        next_obs = NextObs.allocate(seq, cap)
        obs = {k: v[:T] for k, v in seq.items()}
        if spec.num_actions is not None:
            actions = torch.zeros((T, N), dtype=torch.int64, device=dev)
        else:
            actions = torch.zeros((T, N, spec.action_dim), dtype=torch.float32, device=dev)  # policy output width
        return cls(
            obs=obs, next_obs=next_obs, actions=actions,
            rewards=torch.zeros((T, N), device=dev),
            terminated=torch.zeros((T, N), dtype=torch.bool, device=dev),
            truncated=torch.zeros((T, N), dtype=torch.bool, device=dev),
            latents=torch.zeros((T, N, latent_dim), device=dev) if latent_dim else None,
            logprobs=torch.zeros((T, N), device=dev),
            values=torch.zeros((T, N, num_values), device=dev),
        )

    @property
    def dones(self) -> torch.Tensor:
        """(T, N) bool: the episode ended at step t (terminated or truncated)."""
        return self.terminated | self.truncated

    @property
    def num_steps(self) -> int:
        return self.rewards.shape[0]

    @property
    def num_envs(self) -> int:
        return self.rewards.shape[1]

    @property
    def device(self) -> torch.device:
        return self.rewards.device

