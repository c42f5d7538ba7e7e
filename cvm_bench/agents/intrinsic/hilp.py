"""``hilp``: Hilbert representations (Park, Frans, Levine & Eysenbach, ICML 2024, "Foundation Policies
with Hilbert Representations").

phi: S -> R^d is learned from goal-conditioned value learning with the value parametrised as a
Hilbert-space distance (paper eq. 4-5), fitted by IQL-style expectile regression with a pair of
value networks and their EMA targets (official ``GCIQLAgent`` value loss):

    V(s, g) = -|| phi(s) - phi(g) ||_2
    q_i   = r(s, g) + gamma * V_bar_i(s', g),  adv = r + gamma * min_i V_bar_i(s', g) - mean_i V_bar_i(s, g)
    L_i   = E[ |tau - 1(adv < 0)| * (q_i - V_i(s, g))^2 ]

with r = -1 (the goal is never the current state; V(g, g) = 0 holds by construction) and goals drawn
from the same trajectory's future with a geometric offset (p = 1 - gamma, clipped at the episode's
end within the rollout) with probability 0.625, else a random state of the batch (official
``p_trajgoal`` 0.625, ``p_randomgoal`` 0.375, ``p_currgoal`` 0). The skill reward is the directional
progress in the Hilbert space (paper eq. 8):

    b_t = (phi(s_{t+1}) - phi(s_t))^T z_t,   z uniform on the unit sphere of R^d.

Defaults follow the official code: d = 32 (``skill_dim``), expectile tau = 0.95, gamma = 0.99, target
EMA rate 0.005, lr 3e-4; phi of the reward is the first of the two value networks. HILP pretrains
offline; here phi trains online on each rollout. z is drawn per episode (``switch_steps`` adds a
fixed period).

Shapes: ``latent()`` -> (N, d); ``compute(batch)`` -> (T, N) float32, on the batch device.
"""

from __future__ import annotations

import copy
import math

import torch

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.intrinsic.base import (
    LatentSchedule,
    TrainedReward,
    check_positive,
    mask_after_end,
    require_latents,
)
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch


def _rows(obs: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    """Rows ``idx`` (M,) of every key of a flat observation dict."""
    return {k: v[idx] for k, v in obs.items()}


def episode_ends(dones: torch.Tensor) -> torch.Tensor:
    """(T, N) bool -> (T, N) int64: the last step index of the episode segment containing step t.

    Within a rollout an episode segment ends at the first t' >= t with dones[t'] (or at T - 1).
    """
    T = dones.shape[0]
    ends = torch.empty(dones.shape, dtype=torch.int64, device=dones.device)
    ends[T - 1] = T - 1
    for t in range(T - 2, -1, -1):  # time loop, batched over envs
        ends[t] = torch.where(dones[t], torch.full_like(ends[t], t), ends[t + 1])
    return ends


@register("hilp", description="Hilbert representations, HILP (Park et al., 2024)")
class HILP(TrainedReward):
    """Directional reward (phi(s') - phi(s))^T z, phi a Hilbert embedding of temporal distance."""

    episodic = True  # the skill z is drawn per episode

    def __init__(self, spec: EnvSpec, latent_dim: int = 32, hidden: int = 256, lr: float = 3e-4,
                 gamma: float = 0.99, expectile: float = 0.95, target_tau: float = 0.005,
                 p_trajgoal: float = 0.625, switch_steps: int | None = None, num_updates: int = 16,
                 batch_size: int = 256, seed: int | None = None):
        super().__init__(spec, seed=seed)
        check_positive(latent_dim=latent_dim, hidden=hidden, lr=lr, num_updates=num_updates, batch_size=batch_size)
        for name, v in {"gamma": gamma, "expectile": expectile, "target_tau": target_tau,
                        "p_trajgoal": p_trajgoal}.items():
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if gamma >= 1.0:
            raise ValueError(f"gamma must be < 1, got {gamma!r}")
        self.latent_dim = int(latent_dim)
        self.gamma, self.expectile, self.target_tau, self.p_trajgoal = gamma, expectile, target_tau, p_trajgoal
        self.num_updates, self.batch_size = num_updates, batch_size
        with self.init_rng():
            self.phi1 = make_phi(spec, latent_dim, hidden)
            self.phi2 = make_phi(spec, latent_dim, hidden)
        self.phi1_target = copy.deepcopy(self.phi1).requires_grad_(False)
        self.phi2_target = copy.deepcopy(self.phi2).requires_grad_(False)
        self.schedule = LatentSchedule(spec.num_envs, latent_dim, self.generator, self.device, dist="sphere",
                                       switch_steps=switch_steps)
        self.to(self.device)
        self.optimizer = torch.optim.Adam([*self.phi1.parameters(), *self.phi2.parameters()], lr=lr)

    def latent(self) -> torch.Tensor:
        return self.schedule.z.clone()

    def observe_step(self, dones: torch.Tensor) -> None:
        self.schedule.observe_step(dones)

    @staticmethod
    def value(phi, obs, goals) -> torch.Tensor:
        """V(s, g) = -||phi(s) - phi(g)||: (B,)."""
        return -((phi(obs) - phi(goals)).square().sum(-1) + 1e-6).sqrt()

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        z = require_latents(batch, self.latent_dim, "hilp")
        T, N = batch.rewards.shape
        delta = encode_chunked(self.phi1, batch.next_obs) - encode_chunked(self.phi1, flatten_time(batch.obs))
        return (delta.reshape(T, N, -1) * z).sum(-1)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M); z from ``batch.latents``, else one fresh schedule per trajectory (seeded, see base)."""
        return mask_after_end(self.compute(self.schedule.with_latents(batch, self.seed)), batch.dones)

    def sample_goals(self, ends: torch.Tensor, n: int):
        """n (s, s', g) triples for a rollout whose ``episode_ends`` are ``ends`` (T, N).

        Returns rows (n,) into the flat batch, trajectory-goal rows into flat next_obs (n,),
        random-goal rows into flat obs (n,) and the (n,) bool mask choosing the trajectory goal.
        """
        T, N = ends.shape
        g = self.generator
        rows = torch.randint(0, T * N, (n,), generator=g, device=self.device)
        t, env = rows // N, rows % N
        u = torch.rand(n, generator=g, device=self.device).clamp_min(1e-12)
        k = torch.floor(u.log() / math.log(self.gamma)).long()  # geometric offset, k >= 0
        goal_t = torch.minimum(t + k, ends[t, env])  # s_{t+1+k} = next_obs[t+k]
        traj_goal_rows = goal_t * N + env
        random_rows = torch.randint(0, T * N, (n,), generator=g, device=self.device)
        use_traj = torch.rand(n, generator=g, device=self.device) < self.p_trajgoal
        return rows, traj_goal_rows, random_rows, use_traj

    def loss(self, obs, next_obs, goals) -> torch.Tensor:
        """Expectile value loss of both value networks on (s, s', g) with r = -1."""
        with torch.no_grad():
            nv1 = self.value(self.phi1_target, next_obs, goals)
            nv2 = self.value(self.phi2_target, next_obs, goals)
            v_t = 0.5 * (self.value(self.phi1_target, obs, goals) + self.value(self.phi2_target, obs, goals))
            adv = -1.0 + self.gamma * torch.minimum(nv1, nv2) - v_t
            weight = torch.where(adv >= 0, self.expectile, 1.0 - self.expectile)
        l1 = weight * (-1.0 + self.gamma * nv1 - self.value(self.phi1, obs, goals)).square()
        l2 = weight * (-1.0 + self.gamma * nv2 - self.value(self.phi2, obs, goals)).square()
        return (l1 + l2).mean()

    def update(self, batch: RolloutBatch) -> None:
        obs, nxt = flatten_time(batch.obs), batch.next_obs
        ends = episode_ends(batch.dones)
        total = torch.zeros((), device=self.device)
        for _ in range(self.num_updates):
            rows, traj_rows, random_rows, use_traj = self.sample_goals(ends, self.batch_size)
            traj_goals, random_goals = nxt.rows(traj_rows), _rows(obs, random_rows)
            goals = {k: torch.where(use_traj.reshape(-1, *[1] * (v.dim() - 1)), v, random_goals[k])
                     for k, v in traj_goals.items()}
            loss = self.loss(_rows(obs, rows), nxt.rows(rows), goals)
            self.step(loss)
            total = total + loss.detach()
            with torch.no_grad():
                for online, target in ((self.phi1, self.phi1_target), (self.phi2, self.phi2_target)):
                    for p, tp in zip(online.parameters(), target.parameters()):
                        tp.lerp_(p, self.target_tau)
        self.record(hilp_value_loss=total / self.num_updates)
