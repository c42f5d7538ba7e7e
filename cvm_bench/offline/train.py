"""The offline regime's trainer: SAC+BC (or BC) on a fixed dataset plus an intrinsic bonus.

``OfflineTrainer`` is one of the two trainers behind ``cvm_bench.training.Trainer`` (the other
is PPO, ``agents/ppo.py``): the run loop (``cvm_bench.training.train``, which builds it when
``cfg.regime == "offline"``) drives ``iterate``, evaluates ``actor(...)`` on the evaluation envs
and checkpoints ``state_dict``, so an offline run has the online run's directory layout,
``metrics.jsonl`` schema, checkpoints, exact ``--resume``, TensorBoard and evaluation. It builds
no env: the step axis (``env_steps``, TensorBoard, the progress bar) counts gradient updates.

The bonus, interleaved with the learner as in Algorithm 1 (every iteration; kept in the checkpoint)::

    module = intrinsic.make(cfg.method, spec)            # any registered method; ``sac+bc`` (= ``ppo``): no bonus
    each iteration k:
        this iteration's share of bonus_updates:         # the run's module updates, spread evenly over
            module.update(dataset)                       # its iterations (the first share before any scoring)
        b = module.score_stream(dataset)                 # the current module's bonus of every transition
        b_hat = b / std(R_b)                             # RND's running-return scaling, as online
        r = ext_coef * reward_scale * r_data + int_coef * b_hat   # the rewards of this iteration's minibatches

The bonus is re-scored for the whole dataset once per iteration, so the minibatches of an iteration
see the encoder of that iteration (a per-minibatch re-score cannot work for CVM, whose bonus depends
on the covariance of the trajectory so far). CVM's Sigma is carried across the trajectories in the
dataset's collection order (one stream, as online, where Sigma persists across episodes); a restart
per ~43-step demo made its bonus mostly a falling function of time. Methods with per-episode state
(E3B's episodic covariance, RIDE's counts, latent-conditioned methods) restart it per trajectory
(``score_trajectories``). The scaling is the online one (``RewardNormalizer``: the running std of the
bonus's discounted return along the stream, restarting at each trajectory's end), advanced once per
iteration.

``dataset`` above is the whole dataset as one time-major stream (L, 1), trajectory after
trajectory, with ``truncated``/``terminated`` at each trajectory's end. Latent-conditioned
methods (RLE, METRA, HILP) get one z per trajectory from ``LatentSchedule``-free Gaussian draws
of a generator seeded by the run seed. The learner's minibatches come from a generator
seeded by the run seed, so the same seed gives the same run on CPU.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import torch

from cvm_bench.agents import intrinsic as intrinsic_registry
from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.intrinsic import registry
from cvm_bench.agents.intrinsic.normalize import RewardNormalizer
from cvm_bench.agents.types import Actor, Obs, RolloutBatch
from cvm_bench.divergence import PREFIX as GUARD
from cvm_bench.divergence import health_scalars, nonfinite
from cvm_bench.offline import data as offline_data
from cvm_bench.offline.sac import SACBC, SACConfig, TemporalEnsemble
from cvm_bench.seeding import rng_state, seed_globals, set_rng_state

BONUS_UPDATES = 500  # module.update calls on the dataset over the run, spread evenly over its iterations
# (offline_kwargs["bonus_updates"])
# env_kwargs of the dataset that the evaluation env must share (the action / observation spaces)
_ENV_KEYS_IGNORED = ("obs_mode", "sim_backend", "device", "auto_reset")  # how it was collected, not the task


DATASET_KEYS = ("dataset_episodes", "dataset_noise", "dataset_only_successes", "bonus_updates")
"""offline_kwargs that are not SACConfig's."""


def check_offline_kwargs(offline_kwargs: dict) -> None:
    """ValueError naming the key, and the valid ones, for an ``offline_kwargs`` entry that is unknown or of the
    wrong type; checks everything :class:`OfflineTrainer` reads, without building or collecting anything."""
    from cvm_bench.offline.datasets import check_episodes, check_noise

    kwargs = dict(offline_kwargs)
    if "dataset_episodes" in kwargs:
        check_episodes(kwargs.pop("dataset_episodes"), "offline_kwargs['dataset_episodes']")
    if "dataset_noise" in kwargs:
        check_noise(kwargs.pop("dataset_noise"), "offline_kwargs['dataset_noise']")
    if "dataset_only_successes" in kwargs and not isinstance(kwargs.pop("dataset_only_successes"), bool):
        raise ValueError(f"offline_kwargs['dataset_only_successes'] must be true or false, got "
                         f"{offline_kwargs['dataset_only_successes']!r}")
    if "bonus_updates" in kwargs:
        n = kwargs.pop("bonus_updates")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"offline_kwargs['bonus_updates'] must be an int >= 0, got {n!r}")
    SACConfig.check_overrides(kwargs, also=DATASET_KEYS)


def offline_defaults(dataset_dir: str | Path) -> dict[str, Any]:
    """TrainConfig keys an offline run takes from its dataset: task, obs_mode, env_kwargs (control mode, ...)."""
    card_path = Path(dataset_dir) / offline_data.CARD_NAME
    if not card_path.is_file():
        raise ValueError(f"{str(dataset_dir)!r} is not a dataset directory (no {offline_data.CARD_NAME}); "
                         f"create one with `cvm-bench collect TASK --out DIR`")
    from cvm_bench.offline.data import _read_card_and_meta

    card, _ = _read_card_and_meta(Path(dataset_dir))  # CorruptFileError naming the file and field
    return _defaults_of(card)


def _defaults_of(card: dict) -> dict[str, Any]:
    env_kwargs = {k: v for k, v in card["env_kwargs"].items() if k not in _ENV_KEYS_IGNORED}
    return {"task": card["task"], "obs_mode": card["obs_mode"], "env_kwargs": env_kwargs}


def resolve_dataset(cfg: TrainConfig, episodes: int | None = None, noise: float = 0.0,
                    only_successes: bool = False) -> Path:
    """The dataset directory of ``cfg``: ``cfg.dataset``, or for ``dataset="auto"`` the cache entry of
    (task, obs_mode, action noise, env_kwargs), collected first (``episodes``: default the paper's count;
    ``noise``: the solver's action noise, see ``datasets.collect``) when absent.

    ``auto`` is what the suites use: datasets are built once per machine, then read from the cache.
    """
    from cvm_bench.offline.datasets import check_episodes, check_noise, collect, default_dataset_dir

    check_noise(noise, "offline_kwargs dataset_noise")
    if episodes is not None:
        check_episodes(episodes, "offline_kwargs dataset_episodes")
    if cfg.dataset != "auto":  # an explicit dataset: the two keys above only say how "auto" collects
        return Path(cfg.dataset)
    from cvm_bench.tasks.solutions import get_solver

    _, solver_kwargs = get_solver(cfg.task)
    extra = {k: v for k, v in cfg.env_kwargs.items() if solver_kwargs.get(k) != v}
    if cfg.sim_backend == "torch":  # collected on the simulator the run evaluates on (its obs modes too)
        extra["sim_backend"] = "torch"
    out = default_dataset_dir(cfg.task, cfg.obs_mode, noise, 0, extra, only_successes)
    if episodes is not None:
        out = out.with_name(out.name + f"__{int(episodes)}ep")
    collect(cfg.task, episodes=episodes, out_dir=out, obs_mode=cfg.obs_mode, action_noise=noise, env_kwargs=extra,
            progress=False, only_successes=only_successes)
    return out


def _check_matches(cfg: TrainConfig, card: dict, dataset_dir: Path) -> None:
    """ValueError unless the run's task, obs mode, env kwargs and scene version are those of the dataset whose
    (loaded, checked) ``card`` this is."""
    want = _defaults_of(card)
    bad = [f"{k} {getattr(cfg, k)!r} (dataset: {want[k]!r})" for k in ("task", "obs_mode") if getattr(cfg, k) != want[k]]
    bad += [f"env_kwargs[{k!r}] {cfg.env_kwargs.get(k)!r} (dataset: {v!r})" for k, v in want["env_kwargs"].items()
            if cfg.env_kwargs.get(k) != v]
    if bad:
        raise ValueError(f"the run's {'; '.join(bad)} differ from dataset {dataset_dir}; "
                         f"evaluation must use the dataset's env (leave these unset to take the dataset's)")
    from cvm_bench.offline.datasets import scene_version

    have = card["scene_version"]  # (1 for a card from before versions: the loader fills it in)
    if have != scene_version(cfg.task):
        raise ValueError(f"dataset {dataset_dir} was collected on scene version {have} of "
                         f"{cfg.task}, which is at version {scene_version(cfg.task)} now (its objects' physics "
                         f"changed): collect it again (`cvm-bench collect {cfg.task} ...`)")


def action_bounds(data: offline_data.OfflineData, margin: float = 0.1,
                  which: str = "data") -> tuple[torch.Tensor, torch.Tensor]:
    """(A,) low, high of the tanh policy (``SACConfig.action_bounds``). ``data``: the dataset's action range widened
    by ``margin`` of itself on each side (at least 1e-3 of the Box), inside the env's Box. ``box``: the env's Box,
    with the ``data`` bounds on any dim where the Box is infinite.

    Why ``data`` by default: absolute joint targets span a small part of the joint range, and a
    squashing over the whole range makes a small normalised error a large one in radians.
    """
    space = data.card["action_space"]
    box_low = torch.tensor(space["low"], dtype=torch.float32, device=data.actions.device)
    box_high = torch.tensor(space["high"], dtype=torch.float32, device=data.actions.device)
    amin, amax = data.actions.min(0).values, data.actions.max(0).values
    pad = torch.maximum(margin * (amax - amin), 1e-3 * (box_high - box_low))
    low, high = torch.maximum(box_low, amin - pad), torch.minimum(box_high, amax + pad)
    if which == "box":
        finite = torch.isfinite(box_low) & torch.isfinite(box_high)
        low, high = torch.where(finite, box_low, low), torch.where(finite, box_high, high)
    return low, high


class OfflineTrainer:
    """Learner, intrinsic module, dataset and counters of one offline run (see module docstring)."""

    def __init__(self, cfg: TrainConfig):
        if cfg.regime != "offline":
            raise ValueError(f"OfflineTrainer needs cfg.regime='offline', got {cfg.regime!r}")
        self.cfg = cfg
        self.device = torch.device("cpu" if cfg.device == "auto" else cfg.device)
        kwargs = dict(cfg.offline_kwargs)
        check_offline_kwargs(kwargs)  # before an "auto" dataset is collected
        self.dataset_dir = resolve_dataset(cfg, kwargs.pop("dataset_episodes", None),
                                           kwargs.pop("dataset_noise", 0.0), kwargs.pop("dataset_only_successes", False))
        self.data = offline_data.load(self.dataset_dir, self.device)
        _check_matches(cfg, self.data.card, self.dataset_dir)
        self.bonus_updates = int(kwargs.pop("bonus_updates", BONUS_UPDATES))  # checked by check_offline_kwargs
        spec = self.data.spec(1, self.device)
        self.sac_cfg = SACConfig.preset(spec.domain, **kwargs)
        if self.sac_cfg.bc_labels == "expert" and self.data.expert_actions is None:
            again = ("delete that cached dataset (dataset='auto' collects it again)" if cfg.dataset == "auto"
                     else "collect it again")
            raise ValueError(f"offline_kwargs bc_labels='expert' needs the solver's actions before the noise "
                             f"(expert_actions), and dataset {str(self.dataset_dir)!r} has none (collected before "
                             f"cvm-bench recorded them): {again}, or use bc_labels='executed'")
        seed_globals(cfg.seed)
        low = high = None
        if not self.data.discrete:
            low, high = action_bounds(self.data, which=self.sac_cfg.action_bounds)
        state = self.data.frames.get("state")
        mean = state.float().mean(0) if state is not None else None
        std = state.float().std(0) if state is not None else None
        self.learner = SACBC(spec, self.sac_cfg, low, high, mean, std).to(self.device)
        self._chunk_index = self._chunk_valid = None
        if self.sac_cfg.action_chunk > 1:  # each transition's next K transitions of its episode (SACConfig.action_chunk)
            d, k = self.data, self.sac_cfg.action_chunk
            end = (d.starts + d.lengths - 1)[d.traj_id]  # (L,) the last transition of each one's episode
            ahead = torch.arange(d.num_transitions, device=self.device).unsqueeze(1) + torch.arange(k, device=self.device)
            self._chunk_valid = ahead <= end.unsqueeze(1)
            if self.sac_cfg.chunk_pad == "repeat":  # past the end: the episode's last action, kept in the BC term
                self._chunk_valid = torch.ones_like(self._chunk_valid)
            self._chunk_index = torch.minimum(ahead, end.unsqueeze(1))
        self.intrinsic = intrinsic_registry.make(cfg.method, spec, **cfg.method_kwargs)
        self.no_bonus = registry.canonical(cfg.method) == registry.NO_BONUS  # plain SAC+BC
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(cfg.seed)
        self.bonus: torch.Tensor | None = None  # (L,) raw bonus of the current iteration
        self.scaled_bonus: torch.Tensor | None = None  # (L,) the same, scaled (what the rewards add)
        self.bonus_normalizer = RewardNormalizer(1, gamma=cfg.int_gamma, device=self.device)
        self.bonus_metrics: dict[str, float] = {}
        self.iteration = 0
        self.nonfinite: list[str] = []  # what the last iteration found not finite (cvm_bench/divergence.py)
        self.env_steps = 0  # gradient updates
        self.time_s = 0.0
        self.train_time_s = 0.0

    def check_eval_env(self, env_spec) -> None:
        """ValueError naming both unless the evaluation env's observations and actions (``env_spec``, an EnvSpec)
        have the dataset's shapes: a dataset collected before the task's observations changed would otherwise
        train to the end and fail at the first evaluation. The run loop calls it before training."""
        def shapes(spec) -> tuple[dict, tuple]:  # (the discrete action count is the card's, checked at loading)
            return {k: tuple(v) for k, v in spec.obs_shapes.items()}, tuple(spec.action_shape)

        have, want = shapes(self.data.spec(1, self.device)), shapes(env_spec)
        if have != want:
            raise ValueError(f"dataset {str(self.dataset_dir)!r} holds observations {have[0]} and actions of shape "
                             f"{have[1]}, but the evaluation env of {self.cfg.task} gives observations {want[0]} and "
                             f"actions of shape {want[1]} (collected by an older version of the task's "
                             f"observations?): collect the dataset again")

    # --- what the run loop reads -------------------------------------------------------------
    @property
    def max_episode_steps(self) -> int | None:
        """The dataset's episode time limit (the evaluation horizon unless ``eval_env_kwargs`` sets one)."""
        return self.data.env_info.get("max_episode_steps")

    @property
    def episode_metrics(self) -> None:
        """None: no env here (the run loop takes the evaluation envs' declarations)."""
        return None

    def actor(self, num_envs: int, device: torch.device | str) -> Actor:
        """The learner's policy for the evaluation envs (``cfg.eval_deterministic``; no latent). Observations
        on another device than the learner's (a GPU-sim eval env, a CPU learner) travel to it, and the
        actions back; the evaluation's generator then stays unused (a generator draws on its own device)."""
        learner, own, deterministic = self.learner, self.learner.log_alpha.device, self.cfg.eval_deterministic
        policy = (TemporalEnsemble(learner, num_envs, deterministic) if learner.chunk > 1
                  else lambda obs, generator: learner.act(obs, deterministic=deterministic, generator=generator))

        def act(obs: Obs, generator: torch.Generator | None) -> torch.Tensor:
            dev = next(iter(obs.values())).device
            if dev != own:
                obs = {k: v.to(own) for k, v in obs.items()}
                generator = None
            return policy(obs, generator).to(dev)

        if learner.chunk > 1:  # the ensemble's per-env state: the evaluator reports the episodes that ended
            act.episode_done = policy.episode_done
        return act

    # --- the bonus ---------------------------------------------------------------------------
    def _stream(self) -> RolloutBatch:
        """The whole dataset as one (L, 1) time-major stream in trajectory order."""
        d, L = self.data, self.data.num_transitions
        idx = torch.arange(L, device=self.device)
        last = torch.zeros(L, dtype=torch.bool, device=self.device)
        last[d.starts + d.lengths - 1] = True
        col = lambda x: x.reshape(L, 1, *x.shape[1:])  # noqa: E731
        return RolloutBatch(obs={k: col(v) for k, v in d.obs(idx).items()},
                            next_obs={k: col(v) for k, v in d.obs(idx, next_=True).items()},
                            actions=col(d.actions), rewards=col(self._module_rewards(d.rewards)),
                            terminated=col(d.terminated),
                            truncated=col(last & ~d.terminated), latents=self._latents(d.traj_id).unsqueeze(1)
                            if self.intrinsic.latent_dim else None)

    def _module_rewards(self, rewards: torch.Tensor) -> torch.Tensor:
        """The task rewards the intrinsic module sees: zeros in reward-free runs (as online), else ``rewards``."""
        return torch.zeros_like(rewards) if self.cfg.reward_free else rewards

    def _latents(self, traj: torch.Tensor) -> torch.Tensor:
        """One Gaussian z per trajectory, (len(traj), latent_dim), from a seeded generator."""
        g = torch.Generator(device=self.device)
        g.manual_seed(self.cfg.seed + 7)
        z = torch.randn(self.data.num_trajectories, self.intrinsic.latent_dim, generator=g, device=self.device)
        return z[traj]

    def module_updates(self, iteration: int) -> int:
        """The module updates of (0-based) ``iteration``: ``bonus_updates`` spread evenly over the run's iterations."""
        total, its = self.bonus_updates, max(1, self.cfg.num_iterations)
        return (iteration + 1) * total // its - iteration * total // its

    def score(self, stream: RolloutBatch) -> torch.Tensor:
        """The current module's raw bonus of every transition of the dataset stream: (L,) float32."""
        d = self.data
        if hasattr(self.intrinsic, "score_stream"):  # state carried across trajectories (CVM's Sigma)
            return self.intrinsic.score_stream(stream).float().reshape(-1)
        batch, mask = d.padded()  # per-trajectory state (episodic modules): each trajectory from a fresh start
        batch.rewards = self._module_rewards(batch.rewards)
        if self.intrinsic.latent_dim:
            z = self._latents(torch.arange(d.num_trajectories, device=self.device))
            batch.latents = z.unsqueeze(0).expand(mask.shape[0], -1, -1)
        scores = self.intrinsic.score_trajectories(batch).float()  # (T_max, M), zero past each trajectory's end
        t = torch.arange(mask.shape[0], device=self.device).unsqueeze(1)
        flat = (d.starts.unsqueeze(0) + t)[mask]  # transition index of every valid cell
        bonus = torch.zeros(d.num_transitions, device=self.device)
        bonus[flat] = scores[mask]
        return bonus

    def compute_bonus(self) -> torch.Tensor:
        """This iteration's module updates, then the current module's raw bonus of every transition: (L,) float32.
        Also sets ``scaled_bonus`` (advancing the running-return scaling once) and ``bonus_metrics``."""
        d = self.data
        if self.no_bonus:
            self.scaled_bonus = torch.zeros(d.num_transitions, device=self.device)
            return self.scaled_bonus.clone()
        stream = self._stream()
        t0 = time.perf_counter()
        for _ in range(self.module_updates(self.iteration)):
            self.intrinsic.update(stream)
        bonus = self.score(stream)
        if self.cfg.normalize_bonus:
            self.scaled_bonus = self.bonus_normalizer(bonus.reshape(-1, 1), dones=stream.dones)[:, 0]
        else:
            self.scaled_bonus = bonus.clone()
        self.bonus_metrics = {f"intrinsic/{k}": float(v) for k, v in self.intrinsic.metrics().items()}
        self.bonus_metrics["offline/bonus_fit_s"] = time.perf_counter() - t0
        return bonus

    def rewards(self) -> torch.Tensor:
        """(L,) training rewards: ext_coef * reward_scale * r_data + int_coef * the scaled bonus (``compute_bonus``)."""
        cfg = self.cfg
        r = cfg.effective_ext_coef * cfg.reward_scale * self.data.rewards
        if not self.no_bonus:
            r = r + cfg.int_coef * self.scaled_bonus
        return r

    # --- one iteration -------------------------------------------------------------------------
    def iterate(self) -> dict[str, Any]:
        """``cfg.num_steps`` gradient updates; returns the metrics row of this iteration."""
        t0 = time.perf_counter()
        if not self.no_bonus or self.bonus is None:  # the bonus of this iteration's module (plain: zeros, once)
            self.bonus = self.compute_bonus()
            self._rewards = self.rewards()
        d, B = self.data, self.sac_cfg.batch_size
        sums: dict[str, torch.Tensor] = {}
        labels = d.expert_actions if self.sac_cfg.bc_labels == "expert" else d.actions  # the BC term's
        for _ in range(self.cfg.num_steps):
            idx = torch.randint(0, d.num_transitions, (B,), device=self.device, generator=self.generator)
            mb = {"obs": d.obs(idx), "next_obs": d.obs(idx, next_=True), "actions": d.actions[idx],
                  "rewards": self._rewards[idx], "terminated": d.terminated[idx]}
            if self._chunk_index is not None:
                mb["bc_actions"] = labels[self._chunk_index[idx]]
                mb["bc_mask"] = self._chunk_valid[idx]
            elif self.sac_cfg.bc_labels == "expert":
                mb["bc_actions"] = labels[idx]
            for k, v in self.learner.update(mb, self.generator).items():
                sums[k] = sums.get(k, 0.0) + v
        dt = time.perf_counter() - t0
        self.train_time_s += dt
        self.iteration += 1
        self.env_steps += self.cfg.num_steps
        row: dict[str, Any] = {"iteration": self.iteration, "env_steps": self.env_steps,
                               "charts/SPS": self.cfg.num_steps / max(dt, 1e-9)}
        scalars = {**sums, "offline/bonus_mean": self.bonus.mean(), "offline/scaled_bonus_mean": self.scaled_bonus.mean(),
                   **health_scalars({"learner": self.learner}, {"bonus": self.bonus})}
        names = list(scalars)  # one host copy per iteration, the divergence guard's flags with it
        host = dict(zip(names, torch.stack([torch.as_tensor(scalars[k]).reshape(()).float() for k in names]).tolist()))
        for k in sums:
            host[k] /= self.cfg.num_steps
        self.nonfinite = nonfinite(host, [*sums, "offline/bonus_mean", "offline/scaled_bonus_mean"])
        for k, x in host.items():
            if not k.startswith(GUARD):
                row[k] = x if math.isfinite(x) else None
        row.update(self.bonus_metrics)
        return row

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything that decides the rest of the run (the configuration is the checkpoint's: the run loop's)."""
        return {
            "iteration": self.iteration, "env_steps": self.env_steps, "time_s": self.time_s,
            "train_time_s": self.train_time_s, "learner": self.learner.state_dict(),
            "optim": self.learner.optim_state(), "intrinsic": self.intrinsic.state_dict(),
            "bonus": self.bonus, "scaled_bonus": self.scaled_bonus, "rewards": getattr(self, "_rewards", None),
            "bonus_normalizer": self.bonus_normalizer.state_dict(), "bonus_metrics": dict(self.bonus_metrics),
            "rng": {**rng_state(portable=True), "generator": self.generator.get_state()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` (of a trainer of the same configuration: the run loop checks it)."""
        self.learner.load_state_dict(state["learner"])
        self.learner.load_optim_state(state["optim"])
        self.intrinsic.load_state_dict(state["intrinsic"])
        self.bonus = state["bonus"]
        if "scaled_bonus" not in state:
            raise ValueError("this offline checkpoint predates the interleaved bonus (no 'scaled_bonus'); "
                             "start the run again")
        self.scaled_bonus = state["scaled_bonus"]
        if state["rewards"] is not None:
            self._rewards = state["rewards"]
        self.bonus_normalizer.load_state_dict(state["bonus_normalizer"])
        self.bonus_metrics = dict(state["bonus_metrics"])
        for k in ("iteration", "env_steps"):
            setattr(self, k, int(state[k]))
        self.time_s, self.train_time_s = float(state["time_s"]), float(state["train_time_s"])
        set_rng_state(state["rng"])  # an older checkpoint holds torch's alone: the others stay as they are
        self.generator.set_state(state["rng"]["generator"])

    def close(self) -> None:
        return None
