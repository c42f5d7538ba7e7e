"""The covariance-volume bonus of CVM (paper Sec. 3.2, Eq. 11/12, Prop. 3, App. C.6).

:class:`CVMBonus` holds one covariance of latent displacements per env (or one shared) and
scores each displacement by how much it grows the covariance's log-volume. ``cvm.py`` wraps
it with a learned encoder.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cvm_bench.devices import host_reads_free

_MODES = ("ema", "exact")
_SHARES = ("per_env", "shared")
# Numerical floor on the ridge, in units of dim * eps(dtype) * max_j Sigma_raw[j, j]: a diagonal
# shift that keeps the Cholesky factorization of a (rounded) PSD matrix from failing. Measured
# on rank-deficient float32 EMA accumulators: 0.5 * eps * max diag fails, 2 * dim * eps never
# did (d = 2 ... 64). It only exceeds the ridge when Sigma_raw is huge relative to it.
_FLOOR = 2.0


class CVMBonus(nn.Module):
    """Exact covariance-volume bonus of App. C.6, batched over envs.

    Semantics (``mode="ema"``, the paper's estimator)::

        Sigma_raw_0 = 0;      Sigma_{t} = Sigma_raw_{t} + ridge * I
        b_t = log(1 + u_t^T Sigma_{t-1}^{-1} u_t)                     (Eq. 12, before the update)
        Sigma_raw_t = (1 - beta) * Sigma_raw_{t-1} + beta * u_t u_t^T  (after the bonus)

    ``mode="exact"`` is the EMA-free estimator of Proposition 3: ``Sigma_raw_t =
    Sigma_raw_{t-1} + u_t u_t^T`` (so ``Sigma_t = ridge*I + sum u u^T``) and the bonuses
    telescope to ``log det Sigma_T - log det Sigma_0``.

    ``share="per_env"``: one Sigma per env (N independent streams). ``share="shared"``:
    one Sigma for all envs; a step's N displacements all use the same Sigma_{t-1} and
    are folded in as ONE averaged outer product, ``mean_i u_i u_i^T`` (in both modes).

    ``episodic=True`` (per_env only): ``scan`` resets env i's Sigma_raw to 0 after a step
    where ``dones[t, i]`` is true, so the next episode starts from ``ridge * I``.

    Numerics: ``u^T Sigma^{-1} u = ||L^{-1} u||^2`` with ``L = cholesky_ex(Sigma)`` and one
    triangular solve (no inverse, no host sync in the maths). Non-finite input: ``validate=True`` on the CPU
    rejects it (ONE host sync per ``bonus``/``scan`` call, a ValueError naming the envs, Sigma untouched); on any
    other device (and with ``validate="report"`` anywhere) it never reads the host: each env step with a
    non-finite u gets bonus 0 and leaves that env's Sigma unchanged, and is counted in the ``nonfinite_inputs``
    buffer (CVM's ``metrics()``, copied once per iteration). ``dtype`` is the accumulation and solve
    dtype (``torch.float64`` for extra accuracy); inputs are cast to it. The ridge used is
    ``max(ridge, 2 * dim * eps(dtype) * max_j Sigma_raw[j, j])``: equal to ``ridge``
    unless Sigma_raw is so large that ``ridge`` is below float rounding of it (float32,
    dim 32, ridge 1e-3: max diag of Sigma_raw above ~130; float64: above ~7e10), where a
    factorization could otherwise fail. This keeps the bonus finite for ``|u| = 1e6`` and
    over arbitrarily long streams; use ``dtype=torch.float64`` for ``mode="exact"`` over
    long streams, where Sigma grows without bound.

    State (buffers, round-tripped by ``state_dict``): ``sigma_raw`` (S, dim, dim) and
    ``steps`` (S,) int64 with S = N (per_env) or 1 (shared), on ``device``.
    """

    def __init__(
        self,
        dim: int,
        beta: float = 0.01,
        ridge: float = 1e-3,
        mode: str = "ema",
        share: str = "per_env",
        num_envs: int = 1,
        episodic: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        validate: bool | str = True,
    ):
        super().__init__()
        if mode not in _MODES:
            raise ValueError(f"CVMBonus: mode must be one of {_MODES}, got {mode!r}")
        if share not in _SHARES:
            raise ValueError(f"CVMBonus: share must be one of {_SHARES}, got {share!r}")
        if int(dim) < 1:
            raise ValueError(f"CVMBonus: dim must be >= 1, got {dim}")
        if int(num_envs) < 1:
            raise ValueError(f"CVMBonus: num_envs must be >= 1, got {num_envs}")
        if not (0.0 < beta <= 1.0):
            raise ValueError(f"CVMBonus: beta must be in (0, 1], got {beta}")
        if not (ridge > 0.0 and math.isfinite(ridge)):
            raise ValueError(f"CVMBonus: ridge must be a finite number > 0, got {ridge}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"CVMBonus: dtype must be torch.float32 or torch.float64, got {dtype}")
        if episodic and share == "shared":
            raise ValueError(
                "CVMBonus: episodic=True needs share='per_env' (a shared Sigma has no per-env episodes)"
            )
        self.dim = int(dim)
        self.beta = float(beta)
        self.ridge = float(ridge)
        self.mode = mode
        self.share = share
        self.num_envs = int(num_envs)
        self.episodic = bool(episodic)
        self.dtype = dtype
        if validate not in (True, False, "report"):
            raise ValueError(f"CVMBonus: validate must be True (raise on the CPU, report elsewhere), False or "
                             f"'report', got {validate!r}")
        self.validate = validate
        self._floor = _FLOOR * self.dim * torch.finfo(dtype).eps
        streams = self.num_envs if share == "per_env" else 1
        self.register_buffer(
            "sigma_raw", torch.zeros(streams, self.dim, self.dim, dtype=dtype, device=device)
        )
        self.register_buffer("steps", torch.zeros(streams, dtype=torch.long, device=device))
        # inputs (env steps) left out for a non-finite u on a non-CPU device (reported, never raised: no host sync)
        self.register_buffer("nonfinite_inputs", torch.zeros((), dtype=torch.long, device=device), persistent=False)
        self.register_buffer("_eye", torch.eye(self.dim, dtype=dtype, device=device), persistent=False)

    # ------------------------------------------------------------------ helpers
    @property
    def num_streams(self) -> int:
        """S: number of covariances (N per_env, 1 shared)."""
        return self.sigma_raw.shape[0]

    def covariance(self) -> torch.Tensor:
        """Sigma = Sigma_raw + ridge_eff * I, (S, dim, dim) in ``dtype``: the one the next bonus uses."""
        diag_max = self.sigma_raw.diagonal(dim1=-2, dim2=-1).amax(-1)
        ridge = torch.clamp_min(diag_max * self._floor, self.ridge)
        return self.sigma_raw + ridge[:, None, None] * self._eye

    def _cholesky(self) -> torch.Tensor:
        chol, _ = torch.linalg.cholesky_ex(self.covariance())
        return chol

    def logdet(self) -> torch.Tensor:
        """log det Sigma of the covariance the next bonus uses, (N,) per_env or (1,) shared, from Cholesky."""
        chol = self._cholesky()
        return 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)

    def logdet0(self) -> float:
        """log det Sigma_0 = dim * log(ridge) (Sigma_raw_0 = 0)."""
        return self.dim * math.log(self.ridge)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Reset Sigma_raw to 0 for envs where ``mask`` (N,) bool is true (all streams when None).

        With ``share="shared"`` only ``mask=None`` is meaningful; a mask resets the shared
        covariance where any env is masked.
        """
        if mask is None:
            self.sigma_raw.zero_()
            self.steps.zero_()
            return
        mask = mask.to(device=self.sigma_raw.device, dtype=torch.bool).reshape(-1)
        if mask.shape[0] != self.num_envs:
            raise ValueError(
                f"CVMBonus.reset: mask has {mask.shape[0]} entries, expected num_envs={self.num_envs}"
            )
        if self.share == "shared":
            mask = mask.any().reshape(1)
        keep = (~mask).to(self.dtype)
        self.sigma_raw.mul_(keep[:, None, None])
        self.steps.mul_((~mask).long())

    def _check(self, u: torch.Tensor, what: str) -> torch.Tensor:
        if u.shape[-1] != self.dim or u.shape[-2] != self.num_envs:
            raise ValueError(
                f"CVMBonus.{what}: expected (..., num_envs={self.num_envs}, dim={self.dim}), got {tuple(u.shape)}"
            )
        u = u.to(device=self.sigma_raw.device, dtype=self.dtype)
        self._keep = None
        if self.validate == "report" or (self.validate and not host_reads_free(u.device)):
            # on an accelerator a raise would read the host every call: a step with a non-finite u is left out
            # instead (bonus 0, Sigma of that env unchanged) and counted in ``nonfinite_inputs`` (metrics)
            finite = torch.isfinite(u).all(-1)  # (..., N)
            self.nonfinite_inputs.add_((~finite).sum())
            self._keep = finite
            return torch.where(finite.unsqueeze(-1), u, torch.zeros((), dtype=u.dtype, device=u.device))
        if self.validate:
            finite = torch.isfinite(u).all(-1)  # (..., N)
            if not bool(finite.all()):  # one host sync per call, not per env (the CPU)
                bad = (~finite).nonzero()
                envs = sorted(set(bad[:, -1].tolist()))
                where = "" if u.dim() == 2 else f" at steps {sorted(set(bad[:, 0].tolist()))}"
                raise ValueError(
                    f"CVMBonus.{what}: non-finite displacement u for env indices {envs}{where}; "
                    "the covariance was left unchanged"
                )
        return u

    def _step(self, u: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """Bonus against Sigma_{t-1}, then the update. u: (N, dim) in dtype -> (N,) in dtype. ``keep``: (N,) bool,
        the envs whose u was finite (an accelerator's validation): the others get bonus 0 and no update."""
        if keep is not None:
            before, steps_before = self.sigma_raw.clone(), self.steps.clone()
            b = self._step(u)
            k = keep if self.share == "per_env" else keep.all().reshape(1)
            self.sigma_raw.copy_(torch.where(k[:, None, None], self.sigma_raw, before))
            self.steps.copy_(torch.where(k, self.steps, steps_before))
            return torch.where(keep, b, torch.zeros((), dtype=b.dtype, device=b.device))
        chol = self._cholesky()  # (S, d, d)
        if self.share == "per_env":
            y = torch.linalg.solve_triangular(chol, u.unsqueeze(-1), upper=False).squeeze(-1)  # (N, d)
            b = torch.log1p(y.square().sum(-1))
            w = 1.0 - self.beta if self.mode == "ema" else 1.0
            a = self.beta if self.mode == "ema" else 1.0
            self.sigma_raw.baddbmm_(u.unsqueeze(-1), u.unsqueeze(-2), beta=w, alpha=a)
        else:
            y = torch.linalg.solve_triangular(chol[0], u.transpose(0, 1), upper=False)  # (d, N)
            b = torch.log1p(y.square().sum(0))
            outer = (u.transpose(0, 1) @ u) / u.shape[0]  # mean_i u_i u_i^T
            if self.mode == "ema":
                self.sigma_raw.mul_(1.0 - self.beta).add_(outer, alpha=self.beta)
            else:
                self.sigma_raw.add_(outer)
        self.steps.add_(1)
        return b

    # ------------------------------------------------------------------ public API
    @torch.no_grad()
    def bonus(self, u: torch.Tensor) -> torch.Tensor:
        """One step. u: (N, dim) on ``device`` -> b: (N,) in ``dtype``; then Sigma is updated.

        Raises ValueError naming the env indices when u has a non-finite entry (Sigma untouched).
        """
        if u.dim() != 2:
            raise ValueError(f"CVMBonus.bonus: u must be (N, dim), got shape {tuple(u.shape)}")
        u = self._check(u, "bonus")
        return self._step(u, self._keep)

    @torch.no_grad()
    def scan(self, U: torch.Tensor, dones: torch.Tensor | None = None) -> torch.Tensor:
        """T steps in order. U: (T, N, dim), dones: (T, N) bool or None -> (T, N) in ``dtype``.

        Identical to T calls of :meth:`bonus`; with ``episodic=True`` env i's Sigma_raw is
        reset after each step t where ``dones[t, i]``. All of U is validated before any
        update (one host sync per scan), so a non-finite entry leaves Sigma untouched.
        """
        if U.dim() != 3:
            raise ValueError(f"CVMBonus.scan: U must be (T, N, dim), got shape {tuple(U.shape)}")
        U = self._check(U, "scan")
        keep = self._keep
        reset_masks = None
        if self.episodic and dones is not None:
            if tuple(dones.shape) != tuple(U.shape[:2]):
                raise ValueError(
                    f"CVMBonus.scan: dones must be {tuple(U.shape[:2])}, got {tuple(dones.shape)}"
                )
            reset_masks = (~dones.to(device=self.sigma_raw.device, dtype=torch.bool)).to(self.dtype)
        out = torch.empty(U.shape[:2], dtype=self.dtype, device=self.sigma_raw.device)
        for t in range(U.shape[0]):
            out[t] = self._step(U[t], None if keep is None else keep[t])
            if reset_masks is not None:
                self.sigma_raw.mul_(reset_masks[t][:, None, None])
                self.steps.mul_(reset_masks[t].long())
        return out
