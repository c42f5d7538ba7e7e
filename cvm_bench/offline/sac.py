"""Offline learners: discrete SAC+BC (navigation, paper Table 6) and tanh-Gaussian SAC+BC (Table 7).

Both learn from a fixed dataset (no env interaction) with two Q-functions and Polyak target
copies; the temperature alpha is tuned automatically towards the tables' target entropy::

    critic:  y = r + gamma (1 - terminated) V'(s'),  loss = sum_i (Q_i(s, a) - y)^2
             V'(s') = E_{a'~pi}[min_i Q'_i(s', a') - alpha log pi(a'|s')]
    actor:   E_{a~pi}[alpha log pi(a|s) - min_i Q_i(s, a)] / q_scale  +  lambda_BC * BC(s, a_data)
    alpha:   -log_alpha * (log pi + target_entropy)

Discrete: expectations are exact sums over the categorical's actions; BC is the
cross-entropy of the dataset action. Continuous: one reparameterised tanh-Gaussian sample;
BC is the negative log-likelihood of the dataset action (normalised to [-1, 1] by the policy's
action bounds) under the tanh-Gaussian, whose pull grows as the policy narrows around the data.
(A squared error on the squashed mean loses to the entropy term, whose tanh correction pulls every
mean towards the centre of the bounds: on CVM-Grasp-v1 that form reached 0% success (45% at lambda_BC = 10)
where the likelihood reaches 52-64%; see docs/protocol.md.) ``q_scale`` = mean |min Q| of the batch (detached) when
``q_normalize`` (TD3+BC's normalisation, which makes lambda_BC = 1 meaningful whatever the
reward scale; the paper states lambda_BC but not the Q scale), else 1.
``algo="bc"`` trains the same actor on the BC term only: the behaviour-cloning baseline.

Image observations go through ``networks.ObsEncoder`` (the online conv encoder); it is trained
by the critic loss and the actor reads its detached features (DrQ's convention; BC alone, with no critic, trains
it with the BC term; ``encoder_grad="critic+bc"`` adds the BC term's gradient to the critic's), and every minibatch's images
are randomly shifted by up to ``shift_pad`` (4) pixels (DrQ's augmentation, :func:`random_shift`). State
vectors are standardised with the dataset's mean and std (dims the dataset never varies are
zeroed, see ``_input_scale``). All tensors live on one device;
an update makes no host sync except the optional ``metrics`` read-out.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from cvm_bench.agents import sampling
from cvm_bench.agents.networks import IMAGE_ARCHS, IMAGE_KEYS, ObsEncoder
from cvm_bench.agents.types import EnvSpec, Obs

ALGOS = ("sac_bc", "bc")
BC_LOSSES = ("nll", "mse")
BC_LABELS = ("executed", "expert")
CHUNK_PADS = ("mask", "repeat")
ACTION_BOUNDS = ("data", "box")
ENCODER_GRADS = ("critic", "critic+bc", "bc")


@dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of the offline learner (defaults: Tables 6/7, which agree except ``hidden``)."""

    algo: str = "sac_bc"
    """``sac_bc`` (the paper's learner) or ``bc`` (behaviour cloning baseline: the BC term only)."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layers of the policy and Q MLPs: [256, 256] navigation, [256, 256, 256] manipulation."""
    batch_size: int = 256
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    """Target smoothing coefficient (target update interval 1)."""
    num_q: int = 2
    init_alpha: float = 0.2
    target_entropy: float | None = None
    """None: the tables' value, 0.98 log|A| (discrete) or -|A| (continuous)."""
    bc_weight: float = 1.0
    """lambda_BC."""
    bc_labels: str = "executed"
    """What the BC term imitates: ``executed``, the dataset's actions (what the paper's teleoperated datasets record),
    or ``expert``, the solver's actions before the collection noise (DART-style; the dataset's ``expert_actions``).
    The critic always learns from the executed actions."""
    bc_loss: str = "nll"
    """Continuous actions: ``nll``, the dataset action's negative log-likelihood under the tanh-Gaussian (the
    paper's SAC+BC), or ``mse``, the squared error of the deterministic action tanh(mu) to it in the normalised
    action box (TD3+BC's form). Discrete actions: the log-likelihood either way."""
    action_chunk: int = 1
    """Continuous actions: how many actions the actor predicts at once, a_t ... a_{t+K-1} (ACT's action chunking).
    The BC term fits all K to the dataset's next K actions of the same episode (steps past the episode's end:
    ``chunk_pad``) and averages over them; the SAC terms (critic, Q, entropy, alpha) use the first. At execution the
    action of a step is the temporal ensemble of every prediction made for it, weighted exp(chunk_decay * age) (the
    older ones weigh more, as in ACT). 1: the paper's SAC+BC. Not for discrete actions."""
    chunk_decay: float = 0.1
    """The temporal ensemble's weight exponent m (weight exp(m * age)); 0 averages the predictions evenly."""
    chunk_pad: str = "mask"
    """The chunk steps past an episode's end: ``mask`` (left out of the BC term, as ACT) or ``repeat`` (labelled with
    the episode's last action: hold)."""
    action_bounds: str = "data"
    """Continuous actions: the box the tanh policy squashes into. ``data``: the dataset's action range widened by
    10% each way, inside the env's Box (absolute joint targets span a small part of the joint range, and a
    squashing over the whole range makes a small normalised error a large one in radians); ``box``: the env's
    Box itself (where it is finite)."""
    q_normalize: bool = True
    """Divide the actor's Q term by mean |Q| of the batch (see the module docstring)."""
    shift_pad: int = 4
    """Image observations: DrQ's random shift, each image of a minibatch moved by up to ``shift_pad`` pixels each
    way (replicate padding), obs and next obs independently; 0 turns it off. State-only data: no effect (no draw)."""
    image_encoder: str = "nature"
    """Image observations: the image encoder's architecture (``networks.ImageEncoder``): ``nature`` (NatureCNN, the
    project's default) or ``spatial_softmax`` (keypoints: each of 32 feature maps' expected image position)."""
    encoder_grad: str = "critic"
    """SAC+BC on images: what trains the image encoder (and its proprio layer). ``critic``: the critic loss alone, the
    actor reading detached features (DrQ's convention, the paper's learner); ``critic+bc``: the BC term's gradient
    too: the critic's optimiser steps the encoder on critic loss + lambda_BC * BC (one Adam, so lambda_BC sets the
    balance), while the actor's own update, Q term included, still reads detached features; ``bc``: the BC term
    alone (lambda_BC * BC, the same optimiser), the critics reading detached features as the actor does (what BC
    alone does, with a critic on top). State-only observations (no encoder parameters): no effect. BC alone always
    trains it with the BC term."""
    policy_ema: float = 0.0
    """Decay of an exponential moving average of the actor's and the encoder's weights, updated after every gradient
    update (``ema = decay * ema + (1 - decay) * weights``); ``act`` and ``act_chunk`` (evaluation) read the average,
    training reads the live weights (as diffusion policy and other imitation learners evaluate). 0: no average, the
    live weights act (the paper's learner). In [0, 1)."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"SACConfig.algo={self.algo!r}; valid values: {', '.join(ALGOS)}")
        if self.bc_labels not in BC_LABELS:
            raise ValueError(f"SACConfig.bc_labels={self.bc_labels!r}; valid values: {', '.join(BC_LABELS)}")
        if self.bc_loss not in BC_LOSSES:
            raise ValueError(f"SACConfig.bc_loss={self.bc_loss!r}; valid values: {', '.join(BC_LOSSES)}")
        for name in ("batch_size", "num_q"):
            if getattr(self, name) < 1:
                raise ValueError(f"SACConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.shift_pad < 0:
            raise ValueError(f"SACConfig.shift_pad={self.shift_pad!r} must be >= 0")
        for name, valid in (("chunk_pad", CHUNK_PADS), ("action_bounds", ACTION_BOUNDS),
                            ("encoder_grad", ENCODER_GRADS), ("image_encoder", IMAGE_ARCHS)):
            if getattr(self, name) not in valid:
                raise ValueError(f"SACConfig.{name}={getattr(self, name)!r}; valid values: {', '.join(valid)}")
        if not 0.0 <= self.policy_ema < 1.0:
            raise ValueError(f"SACConfig.policy_ema={self.policy_ema!r} must be in [0, 1) (0: no average)")
        if self.action_chunk < 1:
            raise ValueError(f"SACConfig.action_chunk={self.action_chunk!r} must be >= 1 (1: no chunking)")
        if not self.chunk_decay >= 0.0 or self.chunk_decay * (self.action_chunk - 1) > 50.0:
            raise ValueError(f"SACConfig.chunk_decay={self.chunk_decay!r} must be >= 0, and chunk_decay * "
                             f"(action_chunk - 1) at most 50 (the ensemble's weights exp(chunk_decay * age) stay finite)")
        if not 0.0 < self.tau <= 1.0 or not 0.0 <= self.gamma <= 1.0 or self.init_alpha <= 0:
            raise ValueError(f"SACConfig: tau in (0, 1], gamma in [0, 1], init_alpha > 0; got {self}")

    @classmethod
    def preset(cls, domain: str, **overrides) -> SACConfig:
        """The table of ``domain`` (``navigation``: Table 6, ``manipulation``: Table 7) + overrides.

        Raises ValueError naming unknown override keys and listing the valid ones.
        """
        if domain not in PRESETS:
            raise ValueError(f"unknown domain {domain!r}; valid values: {', '.join(PRESETS)}")
        cls.check_overrides(overrides)
        if "hidden" in overrides:
            overrides["hidden"] = tuple(int(h) for h in overrides["hidden"])
        return cls(**{**PRESETS[domain], **overrides})

    @classmethod
    def check_overrides(cls, overrides: dict, where: str = "offline_kwargs", also: tuple[str, ...] = ()) -> None:
        """ValueError naming ``where``, the key and the valid ones for an unknown key, or a value whose type does
        not fit the field (``hidden``: a list of ints >= 1; numbers finite): before anything is built or collected.
        ``also``: the other keys ``where`` accepts (named with the valid ones)."""
        import math

        from cvm_bench.agents.config import check_value

        annotations = {f.name: f.type for f in fields(cls)}
        unknown = sorted(set(overrides) - set(annotations))
        if unknown:
            raise ValueError(f"unknown {where} key(s) {unknown}; valid keys: {', '.join([*annotations, *also])}")
        for k, v in overrides.items():
            if k == "hidden":
                if not isinstance(v, (list, tuple)) or not v or not all(
                        isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in v):
                    raise ValueError(f"{where}[{k!r}] must be a non-empty list of ints >= 1, got {v!r}")
                continue
            check_value(f"{where}[{k!r}]", v, annotations[k])
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{where}[{k!r}] must be finite, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {"navigation": dict(hidden=(256, 256)), "manipulation": dict(hidden=(256, 256, 256))}


def random_shift(x: torch.Tensor, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """DrQ's augmentation of (B, H, W, C) images (any dtype, uint8 stays uint8): each image padded by ``pad`` pixels
    on every side by replicating its border, then cropped back to H x W at a random offset in [0, 2 pad]^2 (one
    draw per image). Gathers rows and columns: no float copy, no host sync."""
    if pad <= 0:
        return x
    b, h, w = x.shape[:3]
    shift = torch.randint(0, 2 * pad + 1, (b, 2), device=x.device, generator=generator) - pad
    rows = (torch.arange(h, device=x.device)[None] + shift[:, :1]).clamp(0, h - 1)  # (B, H)
    cols = (torch.arange(w, device=x.device)[None] + shift[:, 1:]).clamp(0, w - 1)  # (B, W)
    return x[torch.arange(b, device=x.device)[:, None, None], rows[:, :, None], cols[:, None, :]]


def _input_scale(std: torch.Tensor, floor: float = 1e-2) -> torch.Tensor:
    """Divisor of each standardised state dim: its dataset std (at least ``floor``), or +inf (the input is
    always 0) where the dataset never varies it. A constant dim carries nothing to learn from, and
    dividing the first off-data jitter by a ~0 std (e.g. the idle arm's velocities) sends the policy
    far out of distribution at once."""
    std = std.float()
    return torch.where(std > 1e-6, std.clamp_min(floor), torch.full_like(std, math.inf)).clone()


@torch.no_grad()
def _move_towards(pairs, weight: float) -> None:
    """Every parameter of each ``(source, copy)`` module pair's copy moved ``weight`` of the way to the source's
    (``copy += weight * (source - copy)``): the Polyak targets and the policy's weight average."""
    for src, dst in pairs:
        for p, q in zip(src.parameters(), dst.parameters(), strict=True):
            q.lerp_(p, weight)


def _mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class SACBC(nn.Module):
    """Actor, twin critics (+ targets), encoder and temperature of one offline learner.

    spec: the dataset's EnvSpec (obs shapes, action shape / num_actions). action_low/high:
    (A,) Box bounds (continuous). state_mean/std: (D,) dataset statistics of ``state``.
    """

    def __init__(self, spec: EnvSpec, cfg: SACConfig, action_low=None, action_high=None,
                 state_mean: torch.Tensor | None = None, state_std: torch.Tensor | None = None):
        super().__init__()
        self.spec, self.cfg = spec, cfg
        self.discrete = spec.num_actions is not None
        A = spec.num_actions if self.discrete else spec.action_dim
        self.chunk = cfg.action_chunk
        if self.discrete and self.chunk > 1:
            raise ValueError(f"SACConfig.action_chunk={self.chunk} applies to continuous actions; this dataset's "
                             f"actions are discrete ({A} of them): use action_chunk=1")
        self.encoder = ObsEncoder(spec, image_arch=cfg.image_encoder)
        F_in = self.encoder.out_dim
        self.actor = _mlp(F_in, cfg.hidden, A if self.discrete else 2 * A * self.chunk)
        q_in = F_in if self.discrete else F_in + A
        q_out = A if self.discrete else 1
        self.critics = nn.ModuleList(_mlp(q_in, cfg.hidden, q_out) for _ in range(cfg.num_q))
        self.target_critics = nn.ModuleList(_mlp(q_in, cfg.hidden, q_out) for _ in range(cfg.num_q))
        self.target_critics.load_state_dict(self.critics.state_dict())
        self.target_encoder = ObsEncoder(spec, image_arch=cfg.image_encoder)
        self.target_encoder.load_state_dict(self.encoder.state_dict())
        for p in (*self.target_critics.parameters(), *self.target_encoder.parameters()):
            p.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = cfg.target_entropy if cfg.target_entropy is not None else (
            0.98 * math.log(A) if self.discrete else -float(A))
        D = spec.obs_shapes["state"][0] if "state" in spec.obs_shapes else 0
        self.register_buffer("state_mean", torch.zeros(D) if state_mean is None else state_mean.float().clone())
        self.register_buffer("state_std", torch.ones(D) if state_std is None else _input_scale(state_std))
        if not self.discrete:
            low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
            high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
            self.register_buffer("act_center", (high + low) / 2)
            self.register_buffer("act_half", ((high - low) / 2).clamp_min(1e-6))
        # BC alone has no critic to train the image encoder (DrQ's convention, below): the BC term trains it; with
        # encoder_grad "critic+bc" the critic's optimiser steps it on the critic loss + lambda_BC * BC, with "bc" on
        # lambda_BC * BC alone (the critics then read detached features)
        has_encoder = next(self.encoder.parameters(), None) is not None
        self._bc_trains_encoder = cfg.algo == "sac_bc" and cfg.encoder_grad in ("critic+bc", "bc") and has_encoder
        self._critic_trains_encoder = cfg.encoder_grad != "bc"
        # the evaluated policy: the live actor and encoder, or their weights' moving average (policy_ema)
        self.ema = nn.ModuleDict({"encoder": copy.deepcopy(self.encoder), "actor": copy.deepcopy(self.actor)}) \
            if cfg.policy_ema > 0 else None
        if self.ema is not None:
            self.ema.requires_grad_(False)
        actor_params = [*self.actor.parameters(), *(self.encoder.parameters() if cfg.algo == "bc" else ())]
        self.actor_opt = torch.optim.Adam(actor_params, lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam([*self.critics.parameters(), *self.encoder.parameters()], lr=cfg.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    # ------------------------------------------------------------------ networks
    def _norm(self, obs: Obs) -> Obs:
        if "state" not in obs:
            return obs
        return {**obs, "state": (obs["state"].float() - self.state_mean) / self.state_std}

    def features(self, obs: Obs, target: bool = False) -> torch.Tensor:
        """(B, F) encoder features of a (B, ...) observation dict."""
        return (self.target_encoder if target else self.encoder)(self._norm(obs))

    def _q(self, critics, feat: torch.Tensor, a_norm: torch.Tensor | None) -> torch.Tensor:
        """(num_q, B, A) for discrete, (num_q, B) for continuous (a_norm in [-1, 1])."""
        x = feat if self.discrete else torch.cat([feat, a_norm], dim=-1)
        q = torch.stack([c(x) for c in critics])
        return q if self.discrete else q.squeeze(-1)

    def _policy(self, feat: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False,
                actor: nn.Module | None = None):
        """Discrete: (probs, log_probs) (B, A). Continuous: (a_norm (B, A) in (-1, 1), log_prob (B,), mean,
        log_std), the last two of the pre-squash Gaussian (tanh(mean) is the deterministic action). ``actor``: the
        network to read (default the live actor; ``act`` passes the acting one)."""
        out = (self.actor if actor is None else actor)(feat)
        if self.discrete:
            logp = F.log_softmax(out, dim=-1)
            return logp.exp(), logp
        return self._gaussian(out, generator, deterministic)

    def _chunk_split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's (B, 2 K A) output as the (B, K, A) means and (B, K, A) log-stds of the K chunk steps (for
        K = 1 the same split as ``out.chunk(2, -1)``)."""
        b = out.shape[0]
        both = out.reshape(b, 2, self.chunk, -1)
        return both[:, 0], both[:, 1]

    def _gaussian(self, out: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False):
        """``_policy``'s continuous part from the actor's output: the first chunk step's tanh-Gaussian."""
        if self.chunk == 1:
            mean, log_std = out.chunk(2, dim=-1)
        else:
            means, log_stds = self._chunk_split(out)
            mean, log_std = means[:, 0], log_stds[:, 0]
        log_std = log_std.clamp(-5.0, 2.0)
        std = log_std.exp()
        eps = torch.zeros_like(mean) if deterministic else torch.randn(mean.shape, device=mean.device, generator=generator)
        u = mean + std * eps
        a = torch.tanh(u)
        # log N(u; mean, std) - sum log(1 - tanh(u)^2), the latter in a numerically stable form
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp, mean, log_std

    def to_norm(self, action: torch.Tensor) -> torch.Tensor:
        return ((action.float() - self.act_center) / self.act_half).clamp(-1.0, 1.0)

    @torch.no_grad()
    def act(self, obs: Obs, deterministic: bool = True, generator: torch.Generator | None = None) -> torch.Tensor:
        """Env actions for a (B, ...) obs dict: (B,) int64 (discrete) or (B, A) in the Box bounds (by the weights'
        average with ``policy_ema``)."""
        encoder, actor = self._acting()
        feat = encoder(self._norm(obs))
        if self.discrete:
            probs, _ = self._policy(feat, actor=actor)
            if deterministic:
                return probs.argmax(-1)
            return sampling.categorical(probs, generator)  # no host read on an accelerator
        a, _, mean, _ = self._policy(feat, generator, deterministic, actor=actor)
        return self.act_center + self.act_half * (torch.tanh(mean) if deterministic else a)

    def _acting(self) -> tuple[nn.Module, nn.Module]:
        """The (encoder, actor) that act: the weights' moving average with ``policy_ema``, else the live ones."""
        return (self.ema["encoder"], self.ema["actor"]) if self.ema is not None else (self.encoder, self.actor)

    @torch.no_grad()
    def act_chunk(self, obs: Obs, deterministic: bool = True, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, K, A) normalised actions (in [-1, 1]) of the K chunk steps: tanh of each step's mean; the first
        step's drawn from the policy instead unless ``deterministic`` (by the weights' average with ``policy_ema``)."""
        encoder, actor = self._acting()
        out = actor(encoder(self._norm(obs)))
        means, _ = self._chunk_split(out)
        chunk = torch.tanh(means)
        if not deterministic:
            a, _, _, _ = self._gaussian(out, generator)
            chunk = torch.cat([a.unsqueeze(1), chunk[:, 1:]], dim=1)
        return chunk

    def _bc_term(self, out: torch.Tensor, bc_act: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The BC term of the actor's output ``out``: the dataset action's cross-entropy (discrete); the chunk's
        (K > 1, ``_bc_chunk``); else the squared error of tanh(mean) (``mse``) or the negative log-likelihood under
        the tanh-Gaussian (its constant change-of-variables term dropped; clamped off +-1 so atanh stays finite)."""
        if self.discrete:
            return F.nll_loss(F.log_softmax(out, dim=-1), bc_act.long().reshape(-1))
        if self.chunk > 1:
            return self._bc_chunk(out, bc_act, mask)
        mu, log_std = out.chunk(2, dim=-1)
        return self._bc_single(mu, log_std.clamp(-5.0, 2.0), bc_act)

    def _bc_single(self, mu: torch.Tensor, log_std: torch.Tensor, bc_act: torch.Tensor) -> torch.Tensor:
        """One-step continuous BC term from the pre-squash mean and (clamped) log-std."""
        if self.cfg.bc_loss == "mse":
            return (torch.tanh(mu) - self.to_norm(bc_act)).pow(2).sum(-1).mean()
        u = torch.atanh(self.to_norm(bc_act).clamp(-1 + 1e-3, 1 - 1e-3))
        return (0.5 * ((u - mu) / log_std.exp()).pow(2) + log_std + 0.5 * math.log(2 * math.pi)).sum(-1).mean()

    def _bc_chunk(self, out: torch.Tensor, bc_act: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The BC term of a chunked actor: per step the dataset action's squared error or likelihood (as for
        K = 1), averaged over the valid steps of each sample's chunk, then over the batch."""
        if bc_act.dim() != 3 or bc_act.shape[1] != self.chunk:
            raise ValueError(f"action_chunk={self.chunk}: the batch's bc_actions must be (B, {self.chunk}, A), the "
                             f"next {self.chunk} dataset actions of each sample; got {tuple(bc_act.shape)}")
        means, log_stds = self._chunk_split(out)
        target = self.to_norm(bc_act)
        if self.cfg.bc_loss == "mse":
            per = (torch.tanh(means) - target).pow(2).sum(-1)
        else:
            log_stds = log_stds.clamp(-5.0, 2.0)
            u = torch.atanh(target.clamp(-1 + 1e-3, 1 - 1e-3))
            per = (0.5 * ((u - means) / log_stds.exp()).pow(2) + log_stds + 0.5 * math.log(2 * math.pi)).sum(-1)
        if mask is None:
            return per.mean()
        w = mask.float()
        return ((per * w).sum(1) / w.sum(1).clamp_min(1.0)).mean()

    # ------------------------------------------------------------------ update
    def update(self, batch: dict[str, torch.Tensor | Obs], generator: torch.Generator) -> dict[str, torch.Tensor]:
        """One gradient update on a minibatch: obs, next_obs (dicts of (B, ...)), actions, rewards (B,),
        terminated (B,) bool, and optionally bc_actions (the BC term's labels; default: actions). Returns
        detached 0-d loss tensors (no host sync)."""
        cfg = self.cfg
        obs, next_obs, act = batch["obs"], batch["next_obs"], batch["actions"]
        bc_act = batch.get("bc_actions", act)
        if cfg.shift_pad and any(k in IMAGE_KEYS for k in obs):  # DrQ: every image moved, obs and next obs apart
            obs = {k: random_shift(v, cfg.shift_pad, generator) if k in IMAGE_KEYS else v for k, v in obs.items()}
            next_obs = {k: random_shift(v, cfg.shift_pad, generator) if k in IMAGE_KEYS else v
                        for k, v in next_obs.items()}
        alpha = self.log_alpha.exp().detach()
        out: dict[str, torch.Tensor] = {}
        feat = self.features(obs)
        if cfg.algo == "sac_bc":
            with torch.no_grad():
                nfeat_pi = self.features(next_obs)
                nfeat_t = self.features(next_obs, target=True)
                if self.discrete:
                    nprobs, nlogp = self._policy(nfeat_pi)
                    qn = self._q(self.target_critics, nfeat_t, None).min(0).values
                    vn = (nprobs * (qn - alpha * nlogp)).sum(-1)
                else:
                    na, nlogp, _, _ = self._policy(nfeat_pi, generator)
                    vn = self._q(self.target_critics, nfeat_t, na).min(0).values - alpha * nlogp
                y = batch["rewards"] + cfg.gamma * (~batch["terminated"]).float() * vn
            cfeat = feat if self._critic_trains_encoder else feat.detach()
            if self.discrete:
                q = self._q(self.critics, cfeat, None).gather(-1, act.long().reshape(1, -1, 1).expand(cfg.num_q, -1, 1)).squeeze(-1)
            else:
                q = self._q(self.critics, cfeat, self.to_norm(act))
            critic_loss = (q - y.unsqueeze(0)).pow(2).mean(1).sum()
            loss = critic_loss
            if self._bc_trains_encoder:  # the encoder's step follows the critic loss + lambda_BC * BC ("critic+bc"),
                # or lambda_BC * BC alone ("bc"; one optimiser; the actor's gradients of this pass are cleared before
                # its own update)
                loss = loss + cfg.bc_weight * self._bc_term(self.actor(feat), bc_act, batch.get("bc_mask"))
            self.critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.critic_opt.step()
            out["offline/critic_loss"] = critic_loss.detach()
            out["offline/q_mean"] = q.detach().mean()
        afeat = feat if cfg.algo == "bc" else feat.detach()  # SAC+BC: the critic trains the encoder, not the actor
        out_a = self.actor(afeat)
        if self.discrete:  # the BC term from the same tensors as the SAC terms
            logp = F.log_softmax(out_a, dim=-1)
            probs = logp.exp()
            entropy = -(probs * logp).sum(-1)
            bc = F.nll_loss(logp, bc_act.long().reshape(-1))
        else:
            a, logp, mu, log_std = self._gaussian(out_a, generator)
            entropy = -logp
            bc = self._bc_chunk(out_a, bc_act, batch.get("bc_mask")) if self.chunk > 1 else self._bc_single(mu, log_std, bc_act)
        actor_loss = cfg.bc_weight * bc
        if cfg.algo == "sac_bc":
            if self.discrete:
                qpi = self._q(self.critics, afeat, None).min(0).values
                pi_term = (probs * (alpha * logp - qpi)).sum(-1)
                qmag = (probs * qpi).sum(-1).abs().mean().detach()
            else:
                qpi = self._q(self.critics, afeat, a).min(0).values
                pi_term = alpha * logp - qpi
                qmag = qpi.abs().mean().detach()
            scale = qmag.clamp_min(1e-3) if cfg.q_normalize else torch.ones((), device=afeat.device)
            actor_loss = actor_loss + pi_term.mean() / scale
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        if cfg.algo == "sac_bc":
            alpha_loss = -(self.log_alpha * (self.target_entropy - entropy.detach())).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            # target update interval 1
            _move_towards(((self.critics, self.target_critics), (self.encoder, self.target_encoder)), cfg.tau)
            out["offline/alpha"] = alpha
        if self.ema is not None:
            _move_towards(((self.encoder, self.ema["encoder"]), (self.actor, self.ema["actor"])), 1.0 - cfg.policy_ema)
        out["offline/actor_loss"] = actor_loss.detach()
        out["offline/bc_loss"] = bc.detach()
        out["offline/entropy"] = entropy.detach().mean()
        return out

    def optim_state(self) -> dict:
        return {k: getattr(self, k).state_dict() for k in ("actor_opt", "critic_opt", "alpha_opt")}

    def load_optim_state(self, state: dict) -> None:
        for k, v in state.items():
            getattr(self, k).load_state_dict(v)


class TemporalEnsemble:
    """ACT's temporal ensembling of a chunked actor over N envs: the action of a step is the weighted mean of every
    prediction made for it (by the chunks of the last K steps), weight exp(chunk_decay * age). Kept as running
    (N, K, A) sums, shifted by one step per call: no Python loop over envs, no host sync. Call ``episode_done(done)``
    after every env step with the (N,) bool of envs whose episode ended (the evaluator does): their predictions
    are dropped, so a new episode starts from its own first chunk."""

    def __init__(self, learner: SACBC, num_envs: int, deterministic: bool = True):
        dev = learner.log_alpha.device
        k, a = learner.chunk, learner.spec.action_dim
        self.learner, self.deterministic = learner, deterministic
        self.weights = torch.exp(learner.cfg.chunk_decay * torch.arange(k, device=dev, dtype=torch.float32))
        self.sums = torch.zeros(num_envs, k, a, device=dev)
        self.total = torch.zeros(num_envs, k, device=dev)

    def __call__(self, obs: Obs, generator: torch.Generator | None = None) -> torch.Tensor:
        """(N, A) env actions for a (N, ...) observation dict."""
        chunk = self.learner.act_chunk(obs, self.deterministic, generator)  # (N, K, A) normalised
        self.sums = self.sums + self.weights[None, :, None] * chunk
        self.total = self.total + self.weights[None]
        a = self.sums[:, 0] / self.total[:, :1]
        self.sums = torch.cat([self.sums[:, 1:], torch.zeros_like(self.sums[:, :1])], dim=1)
        self.total = torch.cat([self.total[:, 1:], torch.zeros_like(self.total[:, :1])], dim=1)
        return self.learner.act_center + self.learner.act_half * a

    def episode_done(self, done: torch.Tensor) -> None:
        keep = ~done.to(self.sums.device).reshape(-1, 1)
        self.sums = self.sums * keep.unsqueeze(-1)
        self.total = self.total * keep
