"""The policy-mixture representation buffer (paper Eq. 6, App. C.6, Table 8).

Representation learning in CVM (and the "with PM" baselines) samples from a mixture of the
last K policy snapshots, not from the current rollout alone. C.6 asks for "uniform retention
of rollouts per snapshot", which this buffer implements literally: it holds exactly the last
K snapshots, each as a uniform random subsample (without replacement, from a seeded
generator) of ``capacity // K`` transitions of its rollout. Sampling picks a snapshot with
weight w_k (``"uniform"``: w_k = 1/K, Table 8) and then a uniform transition of it; with full
slots that is uniform sampling over the whole buffer.
"""

from __future__ import annotations

import torch
from torch import nn

from cvm_bench.agents import sampling
from cvm_bench.agents.types import EnvSpec, RolloutBatch

# Table 8: representation-buffer capacity per domain.
DEFAULT_CAPACITY = {"navigation": 100_000, "manipulation": 20_000}


def default_buffer_capacity(spec: EnvSpec) -> int:
    """Table 8 capacity keyed on ``spec.domain``: navigation 1e5, manipulation 2e4 transitions."""
    if spec.domain not in DEFAULT_CAPACITY:
        raise ValueError(f"unknown spec.domain {spec.domain!r}; valid: {sorted(DEFAULT_CAPACITY)}")
    return DEFAULT_CAPACITY[spec.domain]


def transition_bytes(spec: EnvSpec, obs_dtypes: dict[str, torch.dtype] | None = None) -> int:
    """Bytes one stored transition takes: obs + next_obs + action + reward (4) + done (1).

    ``obs_dtypes`` defaults to the env's: state float32, rgb uint8, depth int16.
    """
    dtypes = {"state": torch.float32, "rgb": torch.uint8, "depth": torch.int16, **(obs_dtypes or {})}
    obs = 0
    for k, shape in spec.obs_shapes.items():
        n = 1
        for s in shape:
            n *= s
        obs += n * dtypes[k].itemsize
    action = 8 if spec.num_actions is not None else 4 * spec.action_dim
    return 2 * obs + action + 4 + 1


class PolicyMixtureBuffer(nn.Module):
    """The last K policy snapshots, ``capacity // K`` transitions each (Eq. 6, App. C.6).

    ``add(batch)`` stores a uniform random subsample of ``min(capacity // K, T*N)`` of the
    batch's T*N transitions in a snapshot slot tagged ``batch.policy_version``. A newer
    version takes the slot of the oldest snapshot (so exactly the last K remain); the same
    version again refreshes its own slot with the new rollout. ``sample(n, generator)`` draws
    snapshot k with weight w_k (renormalised over the filled slots), then a uniform
    transition of that slot: w_k = 1/K for ``weights="uniform"`` (Table 8), rho**(k-1)
    normalised for ``weights="exp"`` (k = 1 the newest).

    Storage: one preallocated table of ``K * (capacity // K)`` rows on ``spec.device``, in
    the batch's dtypes (allocated at the first ``add``); ``rgb`` must be uint8 (it stays
    uint8 until the encoder). Memory: ``capacity * transition_bytes(spec)``, about
    ``2 * capacity * obs bytes``: navigation state (42 floats) at 1e5 transitions, 34 MB;
    one 128x128 rgb camera + 9-d state at 2e4, 1.97 GB; three 128x128 rgb cameras at 2e4,
    5.9 GB (lower ``capacity`` for big images on small GPUs).

    ``add`` and ``sample`` make no host sync. Everything (rows, slot tags, the subsampling
    generator) is restored by ``state_dict()`` / ``load_state_dict()``.
    """

    def __init__(self, capacity: int | None, spec: EnvSpec, K: int = 4, weights: str = "uniform",
                 rho: float = 0.5, seed: int = 0):
        super().__init__()
        capacity = default_buffer_capacity(spec) if capacity is None else int(capacity)
        if int(K) < 1:
            raise ValueError(f"PolicyMixtureBuffer: K must be >= 1, got {K}")
        if capacity < int(K):
            raise ValueError(f"PolicyMixtureBuffer: capacity must be >= K = {K}, got {capacity}")
        if weights not in ("uniform", "exp"):
            raise ValueError(f"PolicyMixtureBuffer: weights must be 'uniform' or 'exp', got {weights!r}")
        if weights == "exp" and not (0.0 < rho <= 1.0):
            raise ValueError(f"PolicyMixtureBuffer: rho must be in (0, 1], got {rho}")
        self.K = int(K)
        self.slot_size = capacity // self.K
        self.capacity = self.slot_size * self.K
        self.spec, self.weights, self.rho = spec, weights, float(rho)
        self.device = torch.device(spec.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        self._store: dict[str, torch.Tensor] | None = None
        self._slot_version = [-1] * self.K  # policy version held by each slot, -1 = empty
        self._slot_fill = [0] * self.K  # rows filled in each slot
        self._newest = -1

    # ---------------------------------------------------------------- bookkeeping
    @property
    def newest_version(self) -> int:
        """Policy version of the newest data added (-1 when empty)."""
        return self._newest

    def __len__(self) -> int:
        """Number of stored transitions (host-side bookkeeping, no sync)."""
        return sum(self._slot_fill)

    def versions(self) -> torch.Tensor:
        """(capacity,) int64 on the buffer device: the snapshot of each row, -1 for empty rows."""
        rows = torch.arange(self.slot_size, device=self.device)
        fill = torch.tensor(self._slot_fill, device=self.device)
        ver = torch.tensor(self._slot_version, device=self.device)
        return torch.where(rows[None] < fill[:, None], ver[:, None], -1).reshape(-1)

    def mixture_weights(self) -> torch.Tensor:
        """(K,) float32: w_1 (newest snapshot) ... w_K, summing to 1."""
        if self.weights == "uniform":
            w = torch.full((self.K,), 1.0 / self.K)
        else:
            w = self.rho ** torch.arange(self.K, dtype=torch.float64)
            w = (w / w.sum()).float()
        return w.to(self.device)

    def clear(self) -> None:
        """Forget all snapshots (the allocation is kept)."""
        self._slot_version = [-1] * self.K
        self._slot_fill = [0] * self.K
        self._newest = -1

    # ---------------------------------------------------------------- add / sample
    def add(self, batch: RolloutBatch) -> None:
        """Keep a uniform subsample of ``batch`` as snapshot ``batch.policy_version``.

        Raises ValueError when the version is negative or older than the newest stored one.
        """
        v = int(batch.policy_version)
        if v < 0:
            raise ValueError(f"PolicyMixtureBuffer.add: policy_version must be >= 0, got {v}")
        if v < self._newest:
            raise ValueError(
                f"PolicyMixtureBuffer.add: policy_version {v} is older than the newest stored version {self._newest}")
        if "rgb" in batch.obs and batch.obs["rgb"].dtype != torch.uint8:
            raise ValueError(f"PolicyMixtureBuffer.add: rgb must be uint8, got {batch.obs['rgb'].dtype}")
        t, n = batch.rewards.shape
        m = t * n
        rows = {f"obs.{k}": x.reshape(m, *x.shape[2:]) for k, x in batch.obs.items()}
        nxt = batch.next_obs  # gathered at the kept rows only (below): never a whole (T, N) copy
        rows["actions"] = batch.actions.reshape(m, *batch.actions.shape[2:])
        rows["rewards"] = batch.rewards.reshape(m)
        rows["dones"] = batch.dones.reshape(m)
        keys = sorted([*rows, *(f"next_obs.{k}" for k in nxt)])
        if self._store is None:
            shapes = {**{k: (x.shape[1:], x.dtype) for k, x in rows.items()},
                      **{f"next_obs.{k}": (x.shape[2:], x.dtype) for k, x in batch.obs.items()}}
            self._store = {k: torch.zeros((self.capacity, *shape), dtype=dtype, device=self.device)
                           for k, (shape, dtype) in shapes.items()}
        if keys != sorted(self._store):
            raise ValueError(
                f"PolicyMixtureBuffer.add: batch fields {keys} differ from the stored ones {sorted(self._store)}")
        if v == self._newest:
            slot = self._slot_version.index(v)
        else:  # the oldest snapshot's slot (an empty slot first)
            slot = min(range(self.K), key=lambda s: (self._slot_version[s] >= 0, self._slot_version[s]))
        keep = min(self.slot_size, m)
        idx = torch.randperm(m, generator=self.generator, device=self.device)[:keep]
        start = slot * self.slot_size
        for k, x in rows.items():
            self._store[k][start:start + keep] = x.to(self.device)[idx].to(self._store[k].dtype)
        for k, x in nxt.rows(idx.to(batch.device)).items():
            self._store[f"next_obs.{k}"][start:start + keep] = x.to(self.device).to(self._store[f"next_obs.{k}"].dtype)
        self._slot_version[slot], self._slot_fill[slot], self._newest = v, keep, v

    def sample(self, n: int, generator: torch.Generator | None = None) -> dict:
        """Draw ``n`` transitions (with replacement) from the mixture of the stored snapshots.

        Returns ``{"obs": {key: (n, *shape)}, "next_obs": {...}, "actions": (n, *action_shape),
        "rewards": (n,), "dones": (n,) bool, "version": (n,) int64}`` on the buffer device.
        ``generator`` (on the buffer device) decides the draw.
        """
        if self._store is None or self._newest < 0:
            raise ValueError("PolicyMixtureBuffer.sample: the buffer is empty; add a batch first")
        if n < 1:
            raise ValueError(f"PolicyMixtureBuffer.sample: n must be >= 1, got {n}")
        ver = torch.tensor(self._slot_version, device=self.device)
        fill = torch.tensor(self._slot_fill, device=self.device)
        age = (self._newest - ver).clamp(0, self.K - 1)  # 0 = the newest snapshot
        w = self.mixture_weights()[age] * (fill > 0).float()
        slot = sampling.with_replacement(w, n, generator)  # no host read on an accelerator
        u = torch.rand(n, generator=generator, device=self.device)
        row = slot * self.slot_size + (u * fill[slot]).long().clamp_max(fill[slot] - 1)
        out: dict = {"obs": {}, "next_obs": {}, "version": ver[slot]}
        for key, x in self._store.items():
            head, _, tail = key.partition(".")
            if tail:
                out[head][tail] = x[row]
            else:
                out[key] = x[row]
        return out

    # ---------------------------------------------------------------- state
    def get_extra_state(self) -> dict:
        return {"store": None if self._store is None else dict(self._store), "slot_version": list(self._slot_version),
                "slot_fill": list(self._slot_fill), "newest": self._newest, "generator": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        store = state["store"]
        # clone(): slots are written in place, so they must not alias the saved tensors.
        self._store = None if store is None else {k: v.to(self.device).clone() for k, v in store.items()}
        if self._store is not None and next(iter(self._store.values())).shape[0] != self.capacity:
            raise ValueError(f"PolicyMixtureBuffer: saved capacity {next(iter(self._store.values())).shape[0]} "
                             f"!= capacity {self.capacity}")
        self._slot_version = [int(x) for x in state["slot_version"]]
        self._slot_fill = [int(x) for x in state["slot_fill"]]
        self._newest = int(state["newest"])
        self.generator.set_state(state["generator"].cpu())
