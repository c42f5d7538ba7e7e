"""State encoders and the policy-mixture representation buffer (paper Sec. 3.1, App. C.6).

Used by CVM and by the baselines that need a learned latent ``phi(s)``:

- :func:`make_phi` builds the encoder network for an :class:`EnvSpec` (MLP for
  state, CNN for rgb/depth, fused with the state MLP when both exist).
- :class:`PolicyMixtureBuffer` keeps the transitions of the last K policy
  snapshots and samples them with the mixture weights of Eq. (6).
- :class:`BehavioralEncoder` trains ``phi`` with the C.6 bisimulation-style
  TD regression against an EMA target encoder (plus the anti-collapse floor).
- :class:`DynamicsEncoder` (inverse + forward model) and
  :class:`TemporalDistanceEncoder` are the encoders of the ablations
  ``cvm-dyn`` and ``cvm-tem``.
- :class:`DriftProbe` measures representation drift (Appendix B).

Observations are dicts as in ``EnvSpec.obs_shapes``: ``state`` float (B, D),
``rgb`` uint8 (B, H, W, 3*cams), ``depth`` (B, H, W, cams) (ManiSkill gives
int16 millimetres; float depth is taken as metres).
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from cvm_bench.agents.types import EnvSpec
from cvm_bench.agents.types import Obs, RolloutBatch

__all__ = [
    "ENCODERS",
    "BehavioralEncoder",
    "DriftProbe",
    "DynamicsEncoder",
    "EncoderTrainer",
    "PhiNet",
    "TemporalDistanceEncoder",
    "PolicyMixtureBuffer",
    "default_buffer_capacity",
    "encode_chunked",
    "make_phi",
]

_IMAGE_KEYS = ("rgb", "depth")


# --------------------------------------------------------------------------- encoders


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, out)
    )


class PhiNet(nn.Module):
    """``phi``: obs dict -> latent (B, latent_dim) float32 on the parameters' device.

    Inputs may carry any leading batch shape: ``obs[k]`` of shape (*lead, *obs_shapes[k])
    gives (*lead, latent_dim). Keys of the observation not in ``obs_keys`` are ignored.

    Image branch (when the spec has ``rgb`` and/or ``depth``): the cameras' channels are
    concatenated (rgb uint8 -> [0, 1]; depth -> metres d -> d / (1 + d) in [0, 1)), then a
    Nature-CNN (8x8/4, 4x4/2, 3x3/1) and a linear layer to ``hidden``. State branch: a
    linear layer + ELU to ``hidden``. The branches are concatenated and an MLP maps to
    ``latent_dim``. State-only specs use a plain 3-layer MLP.
    """

    def __init__(self, spec: EnvSpec, latent_dim: int = 32, hidden: int = 256):
        super().__init__()
        if latent_dim < 1 or hidden < 1:
            raise ValueError(
                f"latent_dim and hidden must be >= 1, got latent_dim={latent_dim}, hidden={hidden}"
            )
        known = {"state", *_IMAGE_KEYS}
        unknown = sorted(set(spec.obs_shapes) - known)
        if unknown:
            raise ValueError(f"make_phi: unsupported observation keys {unknown}; supported: {sorted(known)}")
        if not spec.obs_shapes:
            raise ValueError(
                "make_phi: spec.obs_shapes is empty; need at least one of 'state', 'rgb', 'depth'"
            )
        self.obs_shapes = {k: tuple(v) for k, v in spec.obs_shapes.items()}
        self.latent_dim = latent_dim
        self.image_keys = [k for k in _IMAGE_KEYS if k in self.obs_shapes]
        self.has_state = "state" in self.obs_shapes
        if self.has_state and len(self.obs_shapes["state"]) != 1:
            raise ValueError(f"make_phi: 'state' must be 1-D per env, got shape {self.obs_shapes['state']}")
        if not self.image_keys:
            self.state_net = _mlp(self.obs_shapes["state"][0], hidden, latent_dim)
            self.cnn = None
            return
        hw = None
        channels = 0
        for k in self.image_keys:
            shape = self.obs_shapes[k]
            if len(shape) != 3:
                raise ValueError(f"make_phi: {k!r} must be (H, W, C) per env, got {shape}")
            if hw is not None and shape[:2] != hw:
                raise ValueError(f"make_phi: rgb and depth must share H, W; got {hw} and {shape[:2]}")
            hw = shape[:2]
            channels += shape[2]
        if min(hw) < 36:
            raise ValueError(f"make_phi: images must be at least 36x36 for the CNN, got {hw}")
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, channels, *hw)).shape[1]
        self.cnn_proj = nn.Sequential(nn.Linear(flat, hidden), nn.ReLU())
        fused = hidden
        if self.has_state:
            self.state_proj = nn.Sequential(nn.Linear(self.obs_shapes["state"][0], hidden), nn.ELU())
            fused += hidden
        self.head = nn.Sequential(nn.Linear(fused, hidden), nn.ELU(), nn.Linear(hidden, latent_dim))

    def _lead(self, obs: Obs) -> tuple[int, ...]:
        for k, shape in self.obs_shapes.items():
            if k not in obs:
                raise ValueError(f"phi: observation key {k!r} missing; got keys {sorted(obs)}")
            x = obs[k]
            if tuple(x.shape[x.dim() - len(shape) :]) != shape:
                raise ValueError(f"phi: obs[{k!r}] has shape {tuple(x.shape)}, expected (*batch, {shape})")
            return tuple(x.shape[: x.dim() - len(shape)])
        raise AssertionError("unreachable")

    def forward(self, obs: Obs) -> torch.Tensor:
        lead = self._lead(obs)
        flat = {k: obs[k].reshape(-1, *self.obs_shapes[k]) for k in self.obs_shapes}
        if self.cnn is None:
            out = self.state_net(flat["state"].float())
            return out.reshape(*lead, self.latent_dim)
        planes = []
        for k in self.image_keys:
            x = flat[k]
            if k == "rgb":
                x = x.float() / 255.0
            else:
                x = x.float() / 1000.0 if not x.is_floating_point() else x.float()
                x = x.clamp_min(0.0)
                x = x / (1.0 + x)
            planes.append(x)
        img = torch.cat(planes, dim=-1).permute(0, 3, 1, 2)
        feats = [self.cnn_proj(self.cnn(img))]
        if self.has_state:
            feats.append(self.state_proj(flat["state"].float()))
        out = self.head(torch.cat(feats, dim=-1))
        return out.reshape(*lead, self.latent_dim)


def make_phi(spec: EnvSpec, latent_dim: int = 32, hidden: int = 256) -> nn.Module:
    """Encoder ``phi`` for ``spec``: obs dict of (B, *shape) -> (B, latent_dim) float32.

    The module is created on ``spec.device``. See :class:`PhiNet` for the architecture.
    """
    return PhiNet(spec, latent_dim=latent_dim, hidden=hidden).to(spec.device)


def action_input(actions: torch.Tensor, spec: EnvSpec) -> torch.Tensor:
    """Actions as a model input: (M, action_dim) float32 (one-hot for discrete actions)."""
    if spec.num_actions is not None:
        return F.one_hot(actions.long().reshape(-1), spec.num_actions).float()
    return actions.reshape(actions.shape[0], -1).float()


def encode_chunked(phi: nn.Module, obs: Obs, chunk: int = 8192) -> torch.Tensor:
    """``phi(obs)`` for obs of shape (M, *shape) in chunks of ``chunk`` rows -> (M, latent_dim).

    Bounds the activation memory of image encoders on large rollouts (T * N rows).
    """
    m = next(iter(obs.values())).shape[0]
    if m <= chunk:
        return phi(obs)
    return torch.cat([phi({k: v[i : i + chunk] for k, v in obs.items()}) for i in range(0, m, chunk)], dim=0)


# --------------------------------------------------------------------------- buffer


def default_buffer_capacity(spec: EnvSpec) -> int:
    """Table 8 capacity: 1e5 transitions (navigation, state) or 2e4 (manipulation, images)."""
    return 20_000 if spec.is_image else 100_000


class PolicyMixtureBuffer(nn.Module):
    """Representation buffer of the last K policy snapshots (paper Eq. 6, App. C.6).

    Every transition is tagged with ``batch.policy_version`` (the policy-update index of
    the snapshot that collected it). After an ``add`` whose version is v, data of
    snapshots ``<= v - K`` is evicted, so only the snapshots v-K+1 .. v remain.
    ``sample`` draws from the explicit mixture of Eq. (6): snapshot k (k = 1 the newest
    retained, ..., K) with weight w_k, renormalised over the snapshots that hold data,
    then a uniform transition of that snapshot. ``weights="uniform"``: w_k = 1/K (Table 8);
    ``weights="exp"``: w_k proportional to rho**(k-1).

    Storage is a ring of ``capacity`` rows on ``spec.device`` (allocated at the first add
    with the batch dtypes; uint8 images stay uint8). When full, the oldest rows (which
    belong to the oldest snapshots, as versions never decrease) are overwritten.
    Everything is restored by ``state_dict()`` / ``load_state_dict()``. ``add`` and
    ``sample`` make no host sync. Memory: ``capacity * 2 * obs bytes`` (obs and next_obs);
    e.g. 2e4 rows of one 128x128 RGB camera take 2 GB, so lower ``capacity`` for big images.
    """

    def __init__(
        self, capacity: int | None, spec: EnvSpec, K: int = 4, weights: str = "uniform", rho: float = 0.5
    ):
        super().__init__()
        if capacity is None:
            capacity = default_buffer_capacity(spec)
        if int(capacity) < 1:
            raise ValueError(f"PolicyMixtureBuffer: capacity must be >= 1, got {capacity}")
        if int(K) < 1:
            raise ValueError(f"PolicyMixtureBuffer: K must be >= 1, got {K}")
        if weights not in ("uniform", "exp"):
            raise ValueError(f"PolicyMixtureBuffer: weights must be 'uniform' or 'exp', got {weights!r}")
        if weights == "exp" and not (0.0 < rho <= 1.0):
            raise ValueError(f"PolicyMixtureBuffer: rho must be in (0, 1], got {rho}")
        self.capacity = int(capacity)
        self.spec = spec
        self.K = int(K)
        self.weights = weights
        self.rho = float(rho)
        self.device = torch.device(spec.device)
        self._store: dict[str, torch.Tensor] | None = None
        self._ptr = 0  # next row to write
        self._size = 0  # rows written and not yet overwritten (evicted rows still count)
        self._newest = -1  # newest policy version added

    # ---------------------------------------------------------------- bookkeeping
    def mixture_weights(self) -> torch.Tensor:
        """(K,) float32 on the buffer device: w_1 (newest snapshot) ... w_K, summing to 1."""
        if self.weights == "uniform":
            w = torch.full((self.K,), 1.0 / self.K)
        else:
            w = self.rho ** torch.arange(self.K, dtype=torch.float64)
            w = (w / w.sum()).float()
        return w.to(self.device)

    @property
    def newest_version(self) -> int:
        """Policy version of the newest data added (-1 when empty)."""
        return self._newest

    def __len__(self) -> int:
        """Number of retained (not evicted) transitions. Host sync: for tests and logging."""
        if self._store is None:
            return 0
        return int((self._store["version"] >= 0).sum())

    def versions(self) -> torch.Tensor:
        """(capacity,) int64: snapshot of each row, -1 for empty / evicted rows."""
        if self._store is None:
            return torch.full((self.capacity,), -1, dtype=torch.long, device=self.device)
        return self._store["version"]

    def clear(self) -> None:
        """Forget all data (the rows are marked empty; the allocation is kept)."""
        if self._store is not None:
            self._store["version"].fill_(-1)
        self._ptr = 0
        self._size = 0
        self._newest = -1

    def _allocate(self, rows: dict[str, torch.Tensor]) -> None:
        self._store = {
            k: torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=self.device)
            for k, v in rows.items()
        }
        self._store["version"] = torch.full((self.capacity,), -1, dtype=torch.long, device=self.device)

    def add(self, batch: RolloutBatch) -> None:
        """Store the T*N transitions of ``batch`` tagged with ``batch.policy_version``; evict old snapshots.

        Raises ValueError when the version is lower than one already stored (snapshots only move forward).
        """
        v = int(batch.policy_version)
        if v < 0:
            raise ValueError(f"PolicyMixtureBuffer.add: policy_version must be >= 0, got {v}")
        if v < self._newest:
            raise ValueError(
                f"PolicyMixtureBuffer.add: policy_version {v} is older than the newest stored version {self._newest}"
            )
        t, n = batch.rewards.shape
        m = t * n
        rows = {f"obs.{k}": x.reshape(m, *x.shape[2:]) for k, x in batch.obs.items()}
        rows.update({f"next_obs.{k}": x.reshape(m, *x.shape[2:]) for k, x in batch.next_obs.items()})
        rows["actions"] = batch.actions.reshape(m, *batch.actions.shape[2:])
        rows["rewards"] = batch.rewards.reshape(m)
        rows["dones"] = batch.dones.reshape(m)
        if self._store is None:
            self._allocate(rows)
        missing = sorted(set(self._store) - {"version"} - set(rows))
        if missing or sorted(rows) != sorted(k for k in self._store if k != "version"):
            raise ValueError(
                f"PolicyMixtureBuffer.add: batch fields {sorted(rows)} differ from the stored ones "
                f"{sorted(k for k in self._store if k != 'version')}"
            )
        if m > self.capacity:  # only the newest `capacity` rows fit
            rows = {k: x[m - self.capacity :] for k, x in rows.items()}
            m = self.capacity
        idx = (torch.arange(m, device=self.device) + self._ptr) % self.capacity
        for k, x in rows.items():
            self._store[k][idx] = x.to(self.device, self._store[k].dtype)
        self._store["version"][idx] = v
        self._ptr = (self._ptr + m) % self.capacity
        self._size = min(self.capacity, self._size + m)
        self._newest = v
        # Keep only snapshots v-K+1 .. v (the last K policy snapshots).
        stale = (self._store["version"] >= 0) & (self._store["version"] <= v - self.K)
        self._store["version"].masked_fill_(stale, -1)

    def row_probabilities(self) -> torch.Tensor:
        """(capacity,) float32: probability of each row under the Eq. (6) mixture (0 for empty rows)."""
        ver = self.versions()
        k = self._newest - ver  # 0 = newest snapshot
        valid = (ver >= 0) & (k < self.K)
        kc = k.clamp(0, self.K - 1)
        # scatter_add, not bincount(kc[valid]): boolean indexing would sync with the host.
        counts = torch.zeros(self.K, device=self.device).scatter_add_(0, kc, valid.float())
        w = self.mixture_weights() * (counts > 0).float()
        w = w / w.sum().clamp_min(1e-30)
        p = w[kc] / counts[kc].clamp_min(1.0)
        return torch.where(valid, p, torch.zeros_like(p))

    def sample(self, n: int, generator: torch.Generator | None = None) -> dict:
        """Draw ``n`` transitions (with replacement) from the mixture of the retained snapshots.

        Returns ``{"obs": {key: (n, *shape)}, "next_obs": {...}, "actions": (n, *action_shape),
        "rewards": (n,), "dones": (n,) bool, "version": (n,) int64}`` on the buffer device.
        ``generator`` must live on the buffer device.
        """
        if self._store is None or self._newest < 0:
            raise ValueError("PolicyMixtureBuffer.sample: the buffer is empty; add a batch first")
        if n < 1:
            raise ValueError(f"PolicyMixtureBuffer.sample: n must be >= 1, got {n}")
        idx = torch.multinomial(self.row_probabilities(), n, replacement=True, generator=generator)
        out: dict = {"obs": {}, "next_obs": {}}
        for key, x in self._store.items():
            if key.startswith("obs."):
                out["obs"][key[4:]] = x[idx]
            elif key.startswith("next_obs."):
                out["next_obs"][key[9:]] = x[idx]
            else:
                out[key] = x[idx]
        return out

    # ---------------------------------------------------------------- state
    def get_extra_state(self) -> dict:
        return {
            "store": None if self._store is None else dict(self._store),
            "ptr": self._ptr,
            "size": self._size,
            "newest": self._newest,
        }

    def set_extra_state(self, state: dict) -> None:
        store = state["store"]
        # clone(): the ring is written in place, so it must not alias the saved tensors.
        self._store = None if store is None else {k: v.to(self.device).clone() for k, v in store.items()}
        if self._store is not None and self._store["version"].shape[0] != self.capacity:
            raise ValueError(
                f"PolicyMixtureBuffer: saved capacity {self._store['version'].shape[0]} != capacity {self.capacity}"
            )
        self._ptr = int(state["ptr"])
        self._size = int(state["size"])
        self._newest = int(state["newest"])


# --------------------------------------------------------------------------- trainers


def _pair_distance(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """||a - b||_2 over the last dim, with a smooth floor so the gradient exists at a == b."""
    return torch.sqrt((a - b).square().sum(-1) + eps)


def _soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for pt, po in zip(target.parameters(), online.parameters(), strict=True):
            pt.lerp_(po, tau)


class EncoderTrainer(nn.Module):
    """Base of the encoder objectives: owns ``phi`` (online), its Adam optimiser and one update step.

    ``update(buffer, generator)`` samples ``2 * batch_size`` transitions from the
    representation buffer and takes ONE optimiser step (Table 8: one encoder update per
    policy update). Subclasses implement ``loss(sample) -> (loss, {name: 0-d tensor})``.
    The optimiser state travels in ``state_dict`` (extra state).
    """

    def __init__(
        self, spec: EnvSpec, latent_dim: int = 32, hidden: int = 256, lr: float = 3e-4, batch_size: int = 256
    ):
        super().__init__()
        if lr < 0:
            raise ValueError(f"encoder lr must be >= 0, got {lr}")
        if batch_size < 1:
            raise ValueError(f"encoder batch_size must be >= 1, got {batch_size}")
        self.spec = spec
        self.latent_dim = latent_dim
        self.batch_size = int(batch_size)
        self.lr = float(lr)
        self.phi = make_phi(spec, latent_dim=latent_dim, hidden=hidden)
        self._optimizer: torch.optim.Optimizer | None = None

    def _trainable(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        if self._optimizer is None:  # built lazily so subclasses can add heads first
            self._optimizer = torch.optim.Adam(self._trainable(), lr=self.lr)
        return self._optimizer

    def loss(self, sample: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def after_step(self) -> None:
        """Hook after the optimiser step (target networks, dual variables)."""

    def update(
        self, buffer: PolicyMixtureBuffer, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """One optimiser step on 2B transitions sampled from ``buffer``. Returns 0-d tensors (no sync)."""
        sample = buffer.sample(2 * self.batch_size, generator=generator)
        return self.step(sample, generator)

    def step(self, sample: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One optimiser step on a given sample dict (as returned by ``PolicyMixtureBuffer.sample``)."""
        self._generator = generator
        loss, stats = self.loss(sample)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.after_step()
        return {k: v.detach() for k, v in stats.items()}

    def _perm(self, m: int, device: torch.device) -> torch.Tensor:
        gen = getattr(self, "_generator", None)
        return torch.randperm(m, device=device, generator=gen)

    def get_extra_state(self) -> dict:
        # Deep copy: optimiser state tensors would otherwise be shared with a module loading them.
        return {"optimizer": None if self._optimizer is None else copy.deepcopy(self._optimizer.state_dict())}

    def set_extra_state(self, state: dict) -> None:
        if state.get("optimizer") is not None:
            self.optimizer.load_state_dict(state["optimizer"])


class BehavioralEncoder(EncoderTrainer):
    """Policy-mixture behavioral encoder, the TD fixed-point regression of App. C.6.

    From 2B transitions sampled from the mixture buffer, a random permutation forms B
    pairs (i, ~i) and::

        d_i = ||phi(s_i) - phi(s~_i)||                                   (online, gradient)
        y_i = |r_i - r~_i| + gamma * ||phibar(s'_i) - phibar(s~'_i)||    (EMA target, no gradient)
        L_metric = mean Huber_delta(d_i, y_i)                           (delta = 1)

    ``phibar`` is an EMA copy of ``phi`` (``tau = 0.005`` per update, Table 8).

    **Which reward r enters the target**: the extrinsic task reward of the transition,
    ``RolloutBatch.rewards`` as stored in the buffer (unscaled; zero in reward-free runs).
    Not the intrinsic bonus: the bonus is a function of ``phi`` itself, so putting it in
    the target would let the encoder shape its own reward, and the ablations that change
    only the bonus (``cvm-ld``, ``cvm-ds``) would then also change the encoder.

    **Anti-collapse** (reward-free runs): with r = 0 the operator of Eq. (7) is a
    gamma-contraction whose unique fixed point is d = 0, i.e. phi = const, and CVM's
    displacements (and bonus) would vanish. No sampling scheme changes that, so the
    objective gets a VICReg-style variance floor (Bardes et al., 2022) on the 2B encoded
    states::

        L_var = mean_j relu(var_floor - std_j(phi(s)))      (std over the batch, per latent dim j)
        L = L_metric + var_coef * L_var

    The hinge is zero whenever the behavioural metric already spreads states by more than
    ``var_floor`` per dimension (rewarded tasks: distances are ~|r - r~| / (1 - gamma)),
    so it leaves the C.6 objective untouched there and only removes the degenerate
    solution; it also keeps each latent dimension's displacement variance well above the
    covariance ridge (1e-3), so Sigma of dphi stays full-rank. ``var_coef = 10`` lifts a
    freshly initialised encoder (std ~0.1) to the floor within ~200 updates at lr 3e-4;
    ``var_coef = 0`` gives the bare C.6 loss (which collapses when r = 0: see the tests).
    """

    def __init__(
        self,
        spec: EnvSpec,
        latent_dim: int = 32,
        hidden: int = 256,
        lr: float = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        huber_delta: float = 1.0,
        var_floor: float = 1.0,
        var_coef: float = 10.0,
    ):
        super().__init__(spec, latent_dim, hidden, lr, batch_size)
        if not (0.0 < tau <= 1.0):
            raise ValueError(f"BehavioralEncoder: tau must be in (0, 1], got {tau}")
        if not (0.0 <= gamma < 1.0):
            raise ValueError(f"BehavioralEncoder: gamma must be in [0, 1), got {gamma}")
        if var_floor < 0 or var_coef < 0:
            raise ValueError(
                f"BehavioralEncoder: var_floor, var_coef must be >= 0, got {var_floor}, {var_coef}"
            )
        self.tau = float(tau)
        self.gamma = float(gamma)
        self.huber_delta = float(huber_delta)
        self.var_floor = float(var_floor)
        self.var_coef = float(var_coef)
        self.phi_target = copy.deepcopy(self.phi)
        self.phi_target.requires_grad_(False)

    def loss(self, sample: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        rewards = sample["rewards"].float()
        m = rewards.shape[0] // 2 * 2
        if m < 2:
            raise ValueError(f"BehavioralEncoder.loss: need at least 2 transitions, got {rewards.shape[0]}")
        perm = self._perm(m, rewards.device)
        i, j = perm[: m // 2], perm[m // 2 :]
        z = self.phi({k: v[:m] for k, v in sample["obs"].items()})  # (2B, n)
        d = _pair_distance(z[i], z[j])
        with torch.no_grad():
            zn = self.phi_target({k: v[:m] for k, v in sample["next_obs"].items()})
            y = (rewards[i] - rewards[j]).abs() + self.gamma * _pair_distance(zn[i], zn[j])
        metric = F.huber_loss(d, y, delta=self.huber_delta)
        std = torch.sqrt(z.var(dim=0) + 1e-6)
        var = F.relu(self.var_floor - std).mean()
        total = metric + self.var_coef * var
        return total, {
            "encoder_loss": total,
            "metric_loss": metric,
            "var_loss": var,
            "latent_std": std.mean(),
            "target_distance": y.mean(),
        }

    def after_step(self) -> None:
        _soft_update(self.phi_target, self.phi, self.tau)


class DynamicsEncoder(EncoderTrainer):
    """``cvm-dyn`` encoder: inverse + forward dynamics (ICM / RIDE style).

    Inverse model g(phi(s), phi(s')) predicts a (cross-entropy for discrete actions, MSE
    for continuous); forward model f(phi(s), a) predicts phi(s') (MSE against a detached
    target, so the forward loss cannot collapse phi). L = L_inv + fwd_coef * L_fwd.
    """

    def __init__(
        self,
        spec: EnvSpec,
        latent_dim: int = 32,
        hidden: int = 256,
        lr: float = 3e-4,
        batch_size: int = 256,
        fwd_coef: float = 0.2,
    ):
        super().__init__(spec, latent_dim, hidden, lr, batch_size)
        a = spec.action_dim
        self.discrete = spec.num_actions is not None
        self.fwd_coef = float(fwd_coef)
        self.inverse = nn.Sequential(nn.Linear(2 * latent_dim, hidden), nn.ELU(), nn.Linear(hidden, a))
        self.forward_model = nn.Sequential(
            nn.Linear(latent_dim + a, hidden), nn.ELU(), nn.Linear(hidden, latent_dim)
        )
        self.to(spec.device)

    def loss(self, sample: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        z = self.phi(sample["obs"])
        zn = self.phi(sample["next_obs"])
        a = action_input(sample["actions"], self.spec)
        logits = self.inverse(torch.cat([z, zn], dim=-1))
        if self.discrete:
            inv = F.cross_entropy(logits, sample["actions"].long().reshape(-1))
        else:
            inv = F.mse_loss(logits, a)
        fwd = F.mse_loss(self.forward_model(torch.cat([z, a], dim=-1)), zn.detach())
        total = inv + self.fwd_coef * fwd
        return total, {"encoder_loss": total, "inverse_loss": inv, "forward_loss": fwd}


class TemporalDistanceEncoder(EncoderTrainer):
    """``cvm-tem`` encoder: a temporal-distance metric (METRA-style constraint, no skills).

    Maximises the latent distance of random state pairs subject to the temporal
    constraint ``||phi(s') - phi(s)||^2 <= 1`` on every transition, so latent distances
    lower-bound temporal distances. Dual ascent on ``lambda = exp(log_lambda)`` with slack
    ``eps``::

        c = min(eps, 1 - ||phi(s') - phi(s)||^2)
        L_phi = -mean ||phi(s_i) - phi(s~_i)|| - lambda * mean c
        L_lambda = log_lambda * mean c  (detached c)
    """

    def __init__(
        self,
        spec: EnvSpec,
        latent_dim: int = 32,
        hidden: int = 256,
        lr: float = 3e-4,
        batch_size: int = 256,
        eps: float = 1e-3,
        init_lambda: float = 30.0,
    ):
        super().__init__(spec, latent_dim, hidden, lr, batch_size)
        self.eps = float(eps)
        self.log_lambda = nn.Parameter(torch.tensor(math.log(init_lambda), device=spec.device))

    def loss(self, sample: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        z = self.phi(sample["obs"])
        zn = self.phi(sample["next_obs"])
        m = z.shape[0] // 2 * 2
        perm = self._perm(m, z.device)
        spread = _pair_distance(z[perm[: m // 2]], z[perm[m // 2 :]]).mean()
        c = torch.clamp_max(1.0 - (zn - z).square().sum(-1), self.eps).mean()
        lam = self.log_lambda.exp()
        total = -spread - lam.detach() * c + self.log_lambda * c.detach()
        return total, {"encoder_loss": total, "pair_distance": spread, "constraint": c, "lambda": lam}


ENCODERS: dict[str, type[EncoderTrainer]] = {
    "behavioral": BehavioralEncoder,
    "dynamics": DynamicsEncoder,
    "temporal": TemporalDistanceEncoder,
}


# --------------------------------------------------------------------------- drift


class DriftProbe(nn.Module):
    """Representation drift (Appendix B) on a fixed probe set of transitions.

    ``capture(obs, next_obs, phi)`` stores up to ``size`` transitions (obs dicts of
    (M, *shape)) and their displacements ``dphi_0 = phi(s') - phi(s)`` under the encoder
    of capture time; ``drift(phi)`` returns the 0-d tensor ``mean_i ||dphi_now_i -
    dphi_0_i||_2`` (exactly 0 while the encoder is unchanged). Restored by ``state_dict``.
    """

    def __init__(self, size: int = 256):
        super().__init__()
        if size < 1:
            raise ValueError(f"DriftProbe: size must be >= 1, got {size}")
        self.size = int(size)
        self._obs: Obs | None = None
        self._next_obs: Obs | None = None
        self._dphi: torch.Tensor | None = None

    @property
    def captured(self) -> bool:
        return self._dphi is not None

    @staticmethod
    def _dphi_of(phi: nn.Module, obs: Obs, next_obs: Obs) -> torch.Tensor:
        with torch.no_grad():
            return encode_chunked(phi, next_obs) - encode_chunked(phi, obs)

    def capture(
        self, obs: Obs, next_obs: Obs, phi: nn.Module, generator: torch.Generator | None = None
    ) -> None:
        m = next(iter(obs.values())).shape[0]
        dev = next(iter(obs.values())).device
        idx = torch.randperm(m, device=dev, generator=generator)[: self.size]
        self._obs = {k: v[idx].clone() for k, v in obs.items()}
        self._next_obs = {k: v[idx].clone() for k, v in next_obs.items()}
        self._dphi = self._dphi_of(phi, self._obs, self._next_obs)

    def drift(self, phi: nn.Module) -> torch.Tensor:
        """0-d float32 tensor; raises ValueError before ``capture``."""
        if self._dphi is None:
            raise ValueError("DriftProbe.drift: no probe captured yet; call capture() first")
        now = self._dphi_of(phi, self._obs, self._next_obs)
        return (now - self._dphi).norm(dim=-1).mean()

    def get_extra_state(self) -> dict:
        return {"obs": self._obs, "next_obs": self._next_obs, "dphi": self._dphi}

    def set_extra_state(self, state: dict) -> None:
        self._obs, self._next_obs, self._dphi = state["obs"], state["next_obs"], state["dphi"]
