"""Learned latent encoders phi(s) and their objectives (paper Sec. 3.1, App. C.6, App. B).

- :class:`InverseDynamics` / :class:`ForwardDynamics`: the dynamics heads of ICM-style
  objectives (RIDE, E3B, APT, ``cvm-dyn``).
- :class:`EncoderObjective` and its three subclasses, the encoders of CVM and its ablations:
  :class:`BehavioralEncoder` (C.6 TD regression against an EMA target, ``cvm``),
  :class:`DynamicsEncoder` (``cvm-dyn``) and :class:`TemporalDistanceEncoder` (``cvm-tem``).
  An objective owns ``phi`` (and its heads / target) and a loss; the optimiser and the
  RNG belong to the intrinsic reward that trains it (``base.TrainedReward``).
- :class:`DriftProbe` measures representation drift (Appendix B).

Observations are dicts as in ``EnvSpec.obs_shapes``; phi is ``networks.make_phi``.
Training samples are dicts ``{"obs": {key: (M, *shape)}, "next_obs": ..., "actions":
(M, *action_shape), "rewards": (M,), "dones": (M,)}`` as ``PolicyMixtureBuffer.sample`` and
``base.RolloutTable.sample`` return them.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from cvm_bench.agents.networks import encode_chunked, make_phi, mlp
from cvm_bench.agents.types import EnvSpec, NextObs, Obs


def action_input(actions: torch.Tensor, spec: EnvSpec) -> torch.Tensor:
    """Actions as a model input: (M, action_dim) float32 (one-hot for discrete actions)."""
    if spec.num_actions is not None:
        return F.one_hot(actions.long().reshape(-1), spec.num_actions).float()
    return actions.reshape(actions.shape[0], -1).float()


def _pair_distance(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """||a - b||_2 over the last dim, with a smooth floor so the gradient exists at a == b."""
    return torch.sqrt((a - b).square().sum(-1) + eps)


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """EMA of parameters: target <- (1 - tau) * target + tau * online."""
    with torch.no_grad():
        for pt, po in zip(target.parameters(), online.parameters(), strict=True):
            pt.lerp_(po, tau)


# ----------------------------------------------------------------------------- dynamics heads
class InverseDynamics(nn.Module):
    """g(phi(s), phi(s')) -> a. Loss: cross-entropy (discrete) or mean squared error (continuous)."""

    def __init__(self, latent_dim: int, spec: EnvSpec, hidden: int):
        super().__init__()
        self.spec = spec
        self.net = mlp(2 * latent_dim, hidden, spec.action_dim, 2, nn.ReLU)

    def loss(self, z: torch.Tensor, z_next: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        pred = self.net(torch.cat([z, z_next], dim=-1))
        if self.spec.num_actions is not None:
            return F.cross_entropy(pred, actions.long().reshape(-1))
        return F.mse_loss(pred, actions.reshape(actions.shape[0], -1).float())


class ForwardDynamics(nn.Module):
    """f(phi(s), a) -> phi(s'); loss: L2 error per row (squared when ``squared``), averaged."""

    def __init__(self, latent_dim: int, spec: EnvSpec, hidden: int, squared: bool = True):
        super().__init__()
        self.spec, self.squared = spec, squared
        self.net = mlp(latent_dim + spec.action_dim, hidden, latent_dim, 2, nn.ReLU)

    def forward(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, action_input(actions, self.spec)], dim=-1))

    def loss(self, z: torch.Tensor, z_next: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        sq = (self(z, actions) - z_next).square().sum(-1)
        return sq.mean() if self.squared else (sq + 1e-12).sqrt().mean()


# ----------------------------------------------------------------------------- CVM's objectives
class EncoderObjective(nn.Module):
    """An encoder ``phi`` and its training loss (no optimiser: the owning reward steps it).

    ``loss(sample, generator) -> (loss, {name: 0-d tensor})`` on one training sample (2B
    transitions for CVM, Table 8); ``after_step()`` runs after each optimiser step (target
    networks). ``trainable()`` lists the parameters the optimiser updates.
    """

    def __init__(self, spec: EnvSpec, latent_dim: int = 32, hidden: int = 256):
        super().__init__()
        self.spec = spec
        self.latent_dim = latent_dim
        self.phi = make_phi(spec, latent_dim=latent_dim, hidden=hidden)

    def trainable(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def loss(self, sample: dict, generator: torch.Generator | None = None):
        raise NotImplementedError

    def after_step(self) -> None:
        """Hook after the optimiser step (target networks)."""


class BehavioralEncoder(EncoderObjective):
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
        tau: float = 0.005,
        gamma: float = 0.99,
        huber_delta: float = 1.0,
        var_floor: float = 1.0,
        var_coef: float = 10.0,
    ):
        super().__init__(spec, latent_dim, hidden)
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

    def loss(self, sample: dict, generator: torch.Generator | None = None):
        rewards = sample["rewards"].float()
        m = rewards.shape[0] // 2 * 2
        if m < 2:
            raise ValueError(f"BehavioralEncoder.loss: need at least 2 transitions, got {rewards.shape[0]}")
        perm = torch.randperm(m, device=rewards.device, generator=generator)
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
        soft_update(self.phi_target, self.phi, self.tau)


class DynamicsEncoder(EncoderObjective):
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
        fwd_coef: float = 0.2,
    ):
        super().__init__(spec, latent_dim, hidden)
        a = spec.action_dim
        self.discrete = spec.num_actions is not None
        self.fwd_coef = float(fwd_coef)
        self.inverse = mlp(2 * latent_dim, hidden, a, 1, nn.ELU)
        self.forward_model = mlp(latent_dim + a, hidden, latent_dim, 1, nn.ELU)
        self.to(spec.device)

    def loss(self, sample: dict, generator: torch.Generator | None = None):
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


class TemporalDistanceEncoder(EncoderObjective):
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
        eps: float = 1e-3,
        init_lambda: float = 30.0,
    ):
        super().__init__(spec, latent_dim, hidden)
        self.eps = float(eps)
        self.log_lambda = nn.Parameter(torch.tensor(math.log(init_lambda), device=spec.device))

    def loss(self, sample: dict, generator: torch.Generator | None = None):
        z = self.phi(sample["obs"])
        zn = self.phi(sample["next_obs"])
        m = z.shape[0] // 2 * 2
        perm = torch.randperm(m, device=z.device, generator=generator)
        spread = _pair_distance(z[perm[: m // 2]], z[perm[m // 2 :]]).mean()
        c = torch.clamp_max(1.0 - (zn - z).square().sum(-1), self.eps).mean()
        lam = self.log_lambda.exp()
        total = -spread - lam.detach() * c + self.log_lambda * c.detach()
        return total, {"encoder_loss": total, "pair_distance": spread, "constraint": c, "lambda": lam}


ENCODERS: dict[str, type[EncoderObjective]] = {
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
    dphi_0_i||_2`` (exactly 0 while the encoder is unchanged). ``drifts(phi)`` returns it with the
    normalised drift ``mean_i ||dphi_now_i / s_now - dphi_0_i / s_0||_2``, where s is the RMS
    displacement length over the probe (``sqrt(mean_i ||dphi_i||^2)``): the change of the
    displacement field up to its scale, in units of a typical displacement (0 when the encoder
    only rescales, at most 2), so that encoders of different latent scales (Fig. 11's ablations)
    can be compared. Restored by ``state_dict``.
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
        self, obs: Obs, next_obs: Obs | NextObs, phi: nn.Module, generator: torch.Generator | None = None
    ) -> None:
        m = next(iter(obs.values())).shape[0]
        dev = next(iter(obs.values())).device
        idx = torch.randperm(m, device=dev, generator=generator)[: self.size]
        self._obs = {k: v[idx].clone() for k, v in obs.items()}
        self._next_obs = (next_obs.rows(idx) if isinstance(next_obs, NextObs)
                          else {k: v[idx].clone() for k, v in next_obs.items()})
        self._dphi = self._dphi_of(phi, self._obs, self._next_obs)

    def drift(self, phi: nn.Module) -> torch.Tensor:
        """0-d float32 tensor; raises ValueError before ``capture``."""
        return self.drifts(phi)[0]

    def drifts(self, phi: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        """(drift, normalised drift), 0-d float32 tensors (see the class); raises ValueError before ``capture``."""
        if self._dphi is None:
            raise ValueError("DriftProbe.drift: no probe captured yet; call capture() first")
        now, then = self._dphi_of(phi, self._obs, self._next_obs), self._dphi
        tiny = torch.finfo(now.dtype).tiny

        def rms(d: torch.Tensor) -> torch.Tensor:
            return d.square().sum(-1).mean().sqrt().clamp_min(tiny)

        raw = (now - then).norm(dim=-1).mean()
        return raw, (now / rms(now) - then / rms(then)).norm(dim=-1).mean()

    def get_extra_state(self) -> dict:
        return {"obs": self._obs, "next_obs": self._next_obs, "dphi": self._dphi}

    def set_extra_state(self, state: dict) -> None:
        self._obs, self._next_obs, self._dphi = state["obs"], state["next_obs"], state["dphi"]
