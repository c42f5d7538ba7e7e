"""Covariance Volume Maximization (paper Sec. 3.2, Algorithm 1, App. C.6) and its ablations.

The bonus maths is :class:`~cvm_bench.agents.intrinsic.covariance.CVMBonus`; the encoder
objectives are in ``encoders.py``; the policy-mixture buffer is ``mixture.py``.
"""

from __future__ import annotations

import torch
from torch import nn

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.intrinsic.base import LatentSchedule, TrainedReward, mask_after_end
from cvm_bench.agents.intrinsic.covariance import CVMBonus
from cvm_bench.agents.intrinsic.encoders import ENCODERS, DriftProbe
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked
from cvm_bench.agents.types import EnvSpec, RolloutBatch

_BONUSES = ("cvm", "ld", "ds")
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


# Table 8 values, listed by ``describe(name)``; every one can be overridden through ``make``.
_PAPER = {"beta": 0.01, "K": 4, "ridge": 1e-3, "latent_dim": 32}


@register("cvm", "Covariance Volume Maximization (policy-mixture behavioral encoder)", **_PAPER)
@register("cvm-exact", "CVM with the EMA-free covariance of Prop. 3", **_PAPER, mode="exact")
@register(
    "cvm-nopm", "CVM w/o policy mixture: encoder trained on the current rollout only", **_PAPER, mixture=False
)
@register("cvm-dyn", "CVM with a dynamics (inverse + forward model) encoder", **_PAPER, encoder="dynamics")
@register("cvm-tem", "CVM with a temporal-distance encoder", **_PAPER, encoder="temporal")
@register("cvm-ld", "CVM encoder, latent-displacement bonus ||dphi||", **_PAPER, bonus="ld")
@register("cvm-ds", "CVM encoder, directional-spanning bonus dphi^T z", **_PAPER, bonus="ds")
class CVM(TrainedReward):
    """The CVM intrinsic reward (Algorithm 1) and its ablations, one class with switches.

    Per iteration (see ``base.py``):

    - ``compute(batch)``: with the encoder frozen, ``dphi = phi(s') - phi(s)`` (T, N, n)
      for every transition, then the per-env covariance scan :class:`CVMBonus` in time
      order (the covariance carries over between rollouts). Returns the raw bonus (T, N)
      float32: ``log(1 + dphi^T Sigma_{t-1}^-1 dphi)`` (``bonus="cvm"``), ``||dphi||``
      (``"ld"``) or ``dphi^T z`` (``"ds"``, z = ``batch.latents``). The covariance is
      advanced for every variant, so ``logdet_growth`` is comparable across ablations.
    - ``update(batch)``: on the first call, a probe of ``probe_size`` transitions of this
      batch is captured with the rollout's encoder (representation drift, App. B); the
      batch joins the policy-mixture buffer as snapshot ``batch.policy_version`` (the last
      K snapshots, ``capacity // K`` transitions each; ``mixture=False`` keeps only this
      batch); ``num_updates`` encoder steps (default 16, as every baseline's encoder), each on
      2B mixture samples (Table 8). Returns None.

      Table 8's "one update per policy update" read as one encoder step per PPO iteration
      gave a 10M-step navigation run 153 encoder steps in all (512 envs x 128 steps per
      iteration), fewer than a fresh encoder needs to lift its variance floor (~200), while
      every baseline's encoder took 16 per iteration. Reading a "policy update" as one policy
      gradient step would be 256 per iteration (8 epochs x 32 minibatches), 16x every
      baseline's budget and about twice the training cost. The default gives CVM the
      baselines' budget (equal encoder compute: Table 4's overheads compare like with like);
      ``num_updates=1`` is the old reading, ``num_updates=256`` the per-gradient-step one.
    - ``metrics()``: ``logdet`` (mean log det Sigma), ``logdet_growth`` (mean of
      log det Sigma_t - log det Sigma_0), ``drift`` (and ``drift_normalized``, comparable across
      encoders of different latent scales: see ``DriftProbe``) and the encoder losses, 0-d tensors.
    - ``score_stream(batch)``: the same over M streams of consecutive trajectories, Sigma carried
      across them (the offline regime: the dataset in collection order).
    - ``score_trajectories(batch)``: the same bonus over M independent trajectories, each
      with its own fresh covariance ``ridge * I`` (the offline regime: Sigma runs along each
      trajectory); the rollout covariance is untouched.

    Encoder (``encoder=``): ``"behavioral"`` (default; App. C.6 TD regression against an
    EMA target, see :class:`~cvm_bench.agents.intrinsic.encoders.BehavioralEncoder`), the
    ``"dynamics"`` (``cvm-dyn``) or ``"temporal"`` (``cvm-tem``) objective. All of them
    train on the policy-mixture buffer; ``tau``, ``gamma``, ``var_floor`` and ``var_coef``
    apply to the behavioral encoder only.

    - The reward r in the behavioral target is the EXTRINSIC reward ``batch.rewards``
      (zero in reward-free runs), never the intrinsic bonus (which depends on phi).
    - Anti-collapse: with r = 0 the target's unique fixed point is phi = const (Eq. 7 is
      a gamma-contraction), so the objective carries a VICReg-style hinge
      ``var_coef * mean_j relu(var_floor - std_j(phi))``; it is zero once the metric
      spreads states by ``var_floor`` per latent dimension, so rewarded runs keep the
      C.6 objective. ``var_coef=0`` restores the bare C.6 loss.

    ``cvm-ds`` conditions the policy on z: ``latent_dim`` is set, ``latent()`` gives the
    current unit directions (N, n), resampled uniformly on the sphere for envs whose
    episode ended (``observe_step``). For every other variant ``latent_dim`` is None
    (the constructor argument ``latent_dim`` is the encoder width n).
    """

    def __init__(
        self,
        spec: EnvSpec,
        beta: float = 0.01,
        K: int = 4,
        ridge: float = 1e-3,
        latent_dim: int = 32,
        hidden: int = 256,
        mode: str = "ema",
        share: str = "per_env",
        episodic: bool = False,
        encoder: str = "behavioral",
        bonus: str = "cvm",
        mixture: bool = True,
        weights: str = "uniform",
        rho: float = 0.5,
        buffer_capacity: int | None = None,
        batch_size: int = 256,
        num_updates: int = 16,
        lr: float = 3e-4,
        tau: float = 0.005,
        gamma: float = 0.99,
        var_floor: float = 1.0,
        var_coef: float = 10.0,
        probe_size: int = 256,
        dtype: str = "float32",
        seed: int | None = None,
    ):
        if encoder not in ENCODERS:
            raise ValueError(f"cvm: encoder must be one of {sorted(ENCODERS)}, got {encoder!r}")
        if bonus not in _BONUSES:
            raise ValueError(f"cvm: bonus must be one of {_BONUSES}, got {bonus!r}")
        if dtype not in _DTYPES:
            raise ValueError(f"cvm: dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        if lr < 0:
            raise ValueError(f"cvm: encoder lr must be >= 0, got {lr}")
        if batch_size < 1:
            raise ValueError(f"cvm: encoder batch_size must be >= 1, got {batch_size}")
        if isinstance(num_updates, bool) or not isinstance(num_updates, int) or num_updates < 1:
            raise ValueError(f"cvm: num_updates (encoder steps per update) must be an int >= 1, got {num_updates!r}")
        super().__init__(spec, seed=seed, policy_mixture=True, buffer_capacity=buffer_capacity,
                         mixture_k=K if mixture else 1, mixture_weights=weights, mixture_rho=rho)
        self.phi_dim = int(latent_dim)
        self.bonus_kind = bonus
        self.encoder_kind = encoder
        self.mixture = bool(mixture)
        self.episodic = bool(episodic)
        self.batch_size = int(batch_size)
        self.num_updates = num_updates
        self.latent_dim = self.phi_dim if bonus == "ds" else None
        kwargs = {"latent_dim": self.phi_dim, "hidden": hidden}
        if encoder == "behavioral":
            kwargs.update(tau=tau, gamma=gamma, var_floor=var_floor, var_coef=var_coef)
        with self.init_rng():
            self.encoder = ENCODERS[encoder](spec, **kwargs)
        self.cov = CVMBonus(self.phi_dim, beta=beta, ridge=ridge, mode=mode, share=share, num_envs=spec.num_envs,
                            episodic=episodic, device=self.device, dtype=_DTYPES[dtype])
        self.probe = DriftProbe(probe_size)
        self.register_buffer("last_drift", torch.zeros((), device=self.device))
        if bonus == "ds":
            self.schedule = LatentSchedule(spec.num_envs, self.phi_dim, self.generator, self.device, dist="sphere")
        self.to(self.device)
        self.optimizer = torch.optim.Adam(self.encoder.trainable(), lr=float(lr))

    # ------------------------------------------------------------------ latents (cvm-ds)
    def latent(self) -> torch.Tensor | None:
        return self.schedule.z.clone() if self.bonus_kind == "ds" else None

    def observe_step(self, dones: torch.Tensor) -> None:
        if self.bonus_kind == "ds":
            self.schedule.observe_step(dones.to(self.device))

    # ------------------------------------------------------------------ bonus
    @property
    def phi(self) -> nn.Module:
        """The online encoder (frozen between updates): obs dict (B, *shape) -> (B, n)."""
        return self.encoder.phi

    def displacements(self, batch: RolloutBatch) -> torch.Tensor:
        """dphi = phi(s') - phi(s) for every transition: (T, N, n) float32 on the batch device, no grad."""
        t, n = batch.rewards.shape
        with torch.no_grad():
            z = encode_chunked(self.phi, flatten_time(batch.obs))
            zn = encode_chunked(self.phi, batch.next_obs)
        return (zn - z).reshape(t, n, self.phi_dim)

    def _variant(self, dphi: torch.Tensor, cvm: torch.Tensor, latents: torch.Tensor | None) -> torch.Tensor:
        """The bonus of ``bonus_kind`` from dphi (T, N, n) and the covariance bonus (T, N)."""
        if self.bonus_kind == "cvm":
            return cvm.float()
        if self.bonus_kind == "ld":
            return dphi.norm(dim=-1)
        if latents is None or tuple(latents.shape) != tuple(dphi.shape):
            got = None if latents is None else tuple(latents.shape)
            raise ValueError(f"cvm-ds: batch.latents must be (T, N, {self.phi_dim}) (the z of latent()), got {got}")
        return (dphi * latents.to(dphi.dtype)).sum(-1)

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        dphi = self.displacements(batch)
        cvm = self.cov.scan(dphi, batch.dones if self.episodic else None)
        return self._variant(dphi, cvm, batch.latents)

    def _fresh_scan(self, batch: RolloutBatch, dones: torch.Tensor | None, episodic: bool) -> torch.Tensor:
        """The bonus of ``batch``'s columns, each scanned from its own Sigma_0 = ridge * I (reset at ``dones`` when
        ``episodic``); the rollout covariance is untouched."""
        dphi = self.displacements(batch)
        fresh = CVMBonus(self.phi_dim, beta=self.cov.beta, ridge=self.cov.ridge, mode=self.cov.mode,
                         num_envs=dphi.shape[1], episodic=episodic, device=self.device, dtype=self.cov.dtype,
                         validate=self.cov.validate)
        latents = batch.latents
        if self.bonus_kind == "ds" and latents is None:
            latents = self.schedule.for_trajectories(batch.dones, self.seed)
        return self._variant(dphi, fresh.scan(dphi, dones), latents)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M) bonus of M trajectories, each scanned from its own Sigma_0 = ridge * I (see base)."""
        return mask_after_end(self._fresh_scan(batch, None, False), batch.dones)

    @torch.no_grad()
    def score_stream(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M) bonus of M streams of consecutive trajectories (the offline regime: a dataset in its
        collection order), each from its own Sigma_0 = ridge * I carried across its trajectories, as the
        rollout covariance is carried across episodes (restarted at ``batch.dones`` only when
        ``episodic``); the rollout covariance is untouched."""
        return self._fresh_scan(batch, batch.dones, self.episodic)

    # ------------------------------------------------------------------ training
    def logdet_growth(self) -> torch.Tensor:
        """Mean over streams of log det Sigma_t - log det Sigma_0 (paper Fig. 12), 0-d tensor."""
        return (self.cov.logdet().mean() - self.cov.logdet0()).float()

    def update(self, batch: RolloutBatch) -> None:
        if not self.probe.captured:
            self.probe.capture(flatten_time(batch.obs), batch.next_obs, self.phi,
                               generator=self.generator)
        data = self.training_data(batch)
        sums: dict[str, torch.Tensor] = {}
        for _ in range(self.num_updates):
            sample = data.sample(2 * self.batch_size, self.generator)
            loss, stats = self.encoder.loss(sample, self.generator)
            self.step(loss)
            self.encoder.after_step()
            for k, v in stats.items():
                sums[k] = sums.get(k, 0.0) + torch.as_tensor(v).detach().float()
        raw, normalized = self.probe.drifts(self.phi)
        self.last_drift.copy_(raw)
        self.record(drift_normalized=normalized)
        self.record(**{k: v / self.num_updates for k, v in sums.items()})  # the mean over the steps

    def metrics(self) -> dict[str, torch.Tensor]:
        logdet = self.cov.logdet().mean().float()
        return {**super().metrics(), "logdet": logdet, "logdet_growth": logdet - self.cov.logdet0(),
                "drift": self.last_drift.clone(),
                # env steps whose displacement was non-finite, left out (accelerators; the CPU raises instead)
                "nonfinite_inputs": self.cov.nonfinite_inputs.float()}
