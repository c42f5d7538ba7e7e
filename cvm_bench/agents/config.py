"""Training configuration: one frozen dataclass, every field documented, two presets.

``TrainConfig`` holds everything that decides a training run. Its hyperparameter
defaults are ManiSkill's PPO baseline settings for state-based manipulation
(``examples/baselines/ppo/ppo.py``: gamma 0.8, lambda 0.9, 8 epochs, 32 minibatches,
lr 3e-4, 3x256 tanh MLPs). ``TrainConfig.from_dict`` / ``TrainConfig.for_task``
start from the preset of the task instead (``preset="auto"``):

- ``"maniskill"``: the ManiSkill PPO baseline (manipulation and ManiSkill built-ins).
- ``"habitat"``: the paper's Table 5 (PPO settings used for embodied navigation):
  clip 0.2 with linear decay, 8 epochs, 32 minibatches, value coef 0.5, entropy 5e-5,
  lr 7e-5, Adam eps 1e-5, max grad norm 0.8, 128 rollout steps, gamma 0.99,
  GAE tau 0.95, hidden size 512. Used for the room-coverage tasks, evaluated with the
  sampling policy (``eval_deterministic=False``).

Explicit keys always override the preset; ``config.json`` stores the resolved values,
so ``TrainConfig.from_dict(asdict(cfg)) == cfg``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    # ManiSkill 3 PPO baseline (state observations); GPU runs use many more envs.
    "maniskill": dict(
        bootstrap_at_done="always", num_steps=50, gamma=0.8, gae_lambda=0.9, learning_rate=3e-4, adam_eps=1e-5, anneal_lr=False,
        update_epochs=8, num_minibatches=32, clip_coef=0.2, clip_decay=False, clip_vloss=False,
        ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, target_kl=0.1, norm_adv=True,
        hidden_dim=256, hidden_layers=3, init_logstd=-0.5,
    ),
    # The paper's Table 5 ("Common Hyperparameters for Habitat").
    "habitat": dict(
        bootstrap_at_done="truncated", num_steps=128, gamma=0.99, gae_lambda=0.95, learning_rate=7e-5, adam_eps=1e-5, anneal_lr=False,
        update_epochs=8, num_minibatches=32, clip_coef=0.2, clip_decay=True, clip_vloss=False,
        ent_coef=5e-5, vf_coef=0.5, max_grad_norm=0.8, target_kl=None, norm_adv=True,
        hidden_dim=512, hidden_layers=2, init_logstd=-0.5,
        # coverage is a property of the exploring (sampling) policy, not of its argmax
        eval_deterministic=False,
    ),
}


# The TrainConfig fields that change no number of a run: not hashed (so a resume may change them),
# and results may pool runs that differ in them (suites/results.BOOKKEEPING_FIELDS is built from
# these; tests/test_training.py holds the two together). torch_threads and vector are hashed:
# CPU reductions split over threads, and one ManiSkill env vs a vector of one, can round differently.
NOT_HASHED = ("checkpoint_every", "keep_checkpoints", "tensorboard")
# config.json's keys beside the TrainConfig fields (cvm_bench.training.run_metadata): no number either
RUN_METADATA = ("versions", "git_commit", "hardware")


def preset_for_task(task: str) -> str:
    """The preset a task uses with ``preset="auto"``: its class's ``PRESET`` (room coverage: habitat;
    manipulation and ManiSkill's tasks: maniskill; :func:`cvm_bench.tasks.task_fact`)."""
    from cvm_bench.tasks import task_fact

    return task_fact(task, "PRESET")


@dataclass(frozen=True)
class TrainConfig:
    """A training run. Every field is saved in ``config.json`` and hashed into ``config_hash``."""

    # --- what to train -------------------------------------------------------------
    task: str = "PushCube-v1"
    """Registered ManiSkill task id (``import cvm_bench`` registers the CVM-* tasks)."""
    method: str = "ppo"
    """Intrinsic reward name from ``cvm_bench.agents.intrinsic.names()``; ``ppo`` = plain PPO (method ``none``)."""
    seed: int = 0
    """Seeds torch, numpy, Python's random and the envs; same seed + CPU sim -> same run."""
    total_steps: int = 100_000
    """Environment steps of training (summed over envs); rounded up to whole iterations."""
    num_envs: int = 1
    """N parallel envs. GPU sim: one ManiSkill batch. CPU sim: N>1 uses gymnasium vector envs."""
    preset: str = "auto"
    """Hyperparameter preset the defaults came from: ``maniskill``, ``habitat`` or ``auto`` (by task)."""

    # --- rewards ---------------------------------------------------------------------
    reward_free: bool = False
    """The paper's unsupervised setting (Fig. 8/10): the task reward is not used (ext_coef = 0), every
    intrinsic module sees zero reward, and success never ends a training episode (only the time limit
    does); success is still logged as ``train/success_once`` (success during training)."""
    ext_coef: float = 1.0
    """Weight of the extrinsic reward in r = ext_coef * r_ext + int_coef * normalise(b)."""
    int_coef: float = 1.0
    """Weight of the normalised intrinsic bonus (ignored by plain PPO, whose bonus is 0)."""
    reward_scale: float = 1.0
    """Multiplies the extrinsic reward before the mix (ManiSkill's ``reward_scale``)."""
    normalize_bonus: bool = True
    """Divide the bonus by the running std of its discounted return (RND-style RewardNormalizer)."""
    separate_int_value: bool = False
    """Separate value heads for extrinsic and intrinsic returns; advantages are mixed with the coefs."""
    int_gamma: float = 0.99
    """Discount of the intrinsic return when ``separate_int_value`` is set."""
    method_kwargs: dict = field(default_factory=dict)
    """Keyword arguments for ``intrinsic.make(method, spec, **method_kwargs)``."""

    # --- regime ------------------------------------------------------------------------
    regime: str = "online"
    """``online`` (PPO, the agent collects its own data) or ``offline`` (SAC+BC on a fixed dataset,
    ``cvm_bench.offline``): then ``total_steps`` counts gradient updates, ``num_steps`` is the
    gradient updates per iteration (one metrics row each), and the env only evaluates."""
    dataset: str | None = None
    """Offline regime: the dataset directory written by ``cvm-bench collect`` (required there), or
    ``auto``: the cached solver dataset of (task, obs_mode, env_kwargs), collected on first use."""
    offline_kwargs: dict = field(default_factory=dict)
    """Offline regime: overrides of the SAC+BC preset (``cvm_bench.offline.sac.SACConfig``, e.g.
    ``algo="bc"``), of the bonus fit (``bonus_updates``) and, with ``dataset="auto"``, of the collected
    dataset (``dataset_episodes``: default the paper's count; ``dataset_noise``: solver action noise, 0)."""

    # --- environment -----------------------------------------------------------------
    env_kwargs: dict = field(default_factory=dict)
    """Extra keyword arguments for ``gym.make(task, ...)`` (e.g. reward_mode, control_mode)."""
    eval_env_kwargs: dict = field(default_factory=dict)
    """Keys of ``env_kwargs`` that differ for the evaluation envs (``env_kwargs`` updated with these)."""
    obs_mode: str = "state"
    """ManiSkill obs_mode: ``state``, ``rgb``, ``depth``, ``rgbd`` (images are flattened to rgb/depth keys);
    ``egocentric`` (``sim_backend="torch"`` only): the visual modes' vector part, no camera image."""
    sim_backend: str = "auto"
    """``auto`` (physx_cuda when CUDA is available, else cpu), ``cpu``, ``physx_cuda``/``gpu``, or ``torch``
    (the batched torch simulator, ``cvm_bench.agents.vec_torch``)."""
    vector: str = "auto"
    """CPU vectorisation: ``auto`` (one ManiSkill env if N=1, else async), ``async``, ``sync``."""
    device: str = "auto"
    """Torch device of networks and rollouts: ``auto`` = the env device (cuda with GPU sim)."""
    torch_threads: int = 0
    """CPU threads for torch; 0 = auto: 1 when the sim runs on CPU (small nets, and oversubscribed
    OpenMP threads on a shared CPU measured ~10x slower), torch's default otherwise."""

    # --- PPO (defaults: the ManiSkill preset) -----------------------------------------
    num_steps: int = 50
    """T, rollout length per env per iteration (the paper's ``U``: policy update every N*T env steps)."""
    gamma: float = 0.8
    """Discount factor."""
    gae_lambda: float = 0.9
    """GAE lambda (the paper's tau)."""
    bootstrap_at_done: str = "always"
    """Which episode ends bootstrap from V(final observation): ``truncated`` (time limits only;
    a termination is a true terminal state) or ``always`` (terminations too: ManiSkill's PPO
    default, where a success termination ends an episode that would otherwise keep paying the
    task's maximal dense reward)."""
    learning_rate: float = 3e-4
    """Adam learning rate (policy, value heads and image encoder)."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    anneal_lr: bool = False
    """Linearly anneal the learning rate to 0 over the run."""
    update_epochs: int = 8
    """PPO epochs per iteration."""
    num_minibatches: int = 32
    """Minibatches per epoch, capped so every minibatch holds at least ``min_minibatch_size`` samples."""
    min_minibatch_size: int = 32
    """Smallest minibatch (small CPU batches: N*T = 50 with 32 minibatches would train on single samples)."""
    clip_coef: float = 0.2
    """PPO ratio clip epsilon."""
    clip_decay: bool = False
    """Linearly decay clip_coef to 0 over the run (Table 5's "linear clip decay")."""
    clip_vloss: bool = False
    """Clip the value loss around the old values."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Gradient norm clip."""
    target_kl: float | None = 0.1
    """Stop the epoch loop early when the approximate KL exceeds this (None: never)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    hidden_dim: int = 256
    """Width of the actor/critic MLP layers."""
    hidden_layers: int = 3
    """Number of hidden layers of the actor and critic MLPs."""
    init_logstd: float = -0.5
    """Initial log std of the Gaussian policy (continuous actions)."""

    # --- evaluation, checkpoints, logging --------------------------------------------
    eval_episodes: int | None = None
    """Episodes per evaluation; 0 disables. None (automatic): proportionate to the run, evaluating
    costs at most as many env steps as training: n = min(10, total_steps // (E * horizon)) episodes
    at each of the E evaluations; when that is 0, one evaluation at the end with
    max(1, min(10, total_steps // horizon)) episodes. The cost is printed when training starts."""
    eval_every: int = 0
    """Iterations between evaluations; 0 = about 4 per run. The last iteration is always evaluated.
    Evaluation runs on its own envs and never changes what is trained."""
    eval_deterministic: bool = True
    """Evaluate the mean (continuous) / argmax (discrete) action instead of sampling."""
    checkpoint_every: int = 0
    """Iterations between checkpoints; 0 = about 4 per run. One is always written at the end.
    Not part of ``config_hash``: the cadence never changes what is trained, so resuming with another is fine."""
    keep_checkpoints: int = 2
    """How many newest checkpoint files to keep."""
    tensorboard: bool = True
    """Write TensorBoard event files under ``tb/``."""

    def __post_init__(self) -> None:
        check_field_types(self.to_dict())  # types first: the range checks below compare numbers
        # field -> (valid?, the valid range in words)
        checks = {
            "total_steps": (self.total_steps > 0, ">= 1"), "num_envs": (self.num_envs > 0, ">= 1"),
            "num_steps": (self.num_steps > 0, ">= 1"), "update_epochs": (self.update_epochs > 0, ">= 1"),
            "num_minibatches": (self.num_minibatches > 0, ">= 1"),
            "min_minibatch_size": (self.min_minibatch_size > 0, ">= 1"),
            "eval_episodes": (self.eval_episodes is None or self.eval_episodes >= 0, ">= 0, or null (automatic)"),
            "eval_every": (self.eval_every >= 0, ">= 0"), "checkpoint_every": (self.checkpoint_every >= 0, ">= 0"),
            "keep_checkpoints": (self.keep_checkpoints >= 1, ">= 1"), "torch_threads": (self.torch_threads >= 0, ">= 0"),
            "hidden_layers": (self.hidden_layers >= 1, ">= 1"),
            "gamma": (0.0 <= self.gamma <= 1.0, "in [0, 1]"), "gae_lambda": (0.0 <= self.gae_lambda <= 1.0, "in [0, 1]"),
            "int_gamma": (0.0 <= self.int_gamma <= 1.0, "in [0, 1]"),
        }
        for name, (ok, valid) in checks.items():
            if not ok:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r} is out of range; valid: {valid}")
        choices = {
            "preset": ("auto", *PRESETS), "obs_mode": ("state", "rgb", "depth", "rgbd", "egocentric"),
            "sim_backend": ("auto", "cpu", "physx_cpu", "gpu", "physx_cuda", "cuda", "torch"),
            "regime": ("online", "offline"),
            "vector": ("auto", "async", "sync"), "bootstrap_at_done": ("truncated", "always"),
        }
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r}; valid values: {', '.join(valid)}")
        if not isinstance(self.method_kwargs, dict) or not isinstance(self.env_kwargs, dict):
            raise ValueError("TrainConfig.method_kwargs and env_kwargs must be dicts")

        if self.regime == "offline" and not self.dataset:
            raise ValueError("TrainConfig.regime='offline' needs dataset=DIR (a directory written by `cvm-bench collect`)")
    # --- derived -----------------------------------------------------------------------
    @property
    def effective_ext_coef(self) -> float:
        """The extrinsic weight actually used: 0 in reward-free mode."""
        return 0.0 if self.reward_free else self.ext_coef

    @property
    def batch_size(self) -> int:
        """Transitions per iteration, N * T (offline regime: gradient updates per iteration, T)."""
        return self.num_steps if self.regime == "offline" else self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        """Iterations to reach total_steps (rounded up)."""
        return -(-self.total_steps // self.batch_size)

    @property
    def checkpoint_interval(self) -> int:
        """Iterations between checkpoint boundaries (``checkpoint_every`` or about 4 per run)."""
        if self.checkpoint_every > 0:
            return self.checkpoint_every
        return max(1, -(-self.num_iterations // 4))

    @property
    def eval_interval(self) -> int:
        """Iterations between evaluations (``eval_every`` or about 4 per run)."""
        if self.eval_every > 0:
            return self.eval_every
        return max(1, -(-self.num_iterations // 4))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def config_hash(self) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of the fields that decide the run's numbers.

        THE configuration hash: ``final.json``, checkpoints and a suite run's ``bench.json`` record it.
        Leaves out ``NOT_HASHED`` (checkpoint cadence and retention, TensorBoard: they change no number).
        """
        return canonical_hash({k: v for k, v in self.to_dict().items() if k not in NOT_HASHED})

    def differences(self, saved: dict[str, Any]) -> list[str]:
        """The hashed fields whose value in ``saved`` (a stored config: config.json, a checkpoint's) is not
        this config's, compared as canonical JSON (a missing field differs), sorted."""
        missing = object()
        return sorted(k for k, v in self.to_dict().items() if k not in NOT_HASHED and
                      (saved.get(k, missing) is missing or _canonical(saved[k]) != _canonical(v)))

    # --- construction ------------------------------------------------------------------
    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Build from a dict: the task's preset first (``preset`` key, default ``auto``), then ``d``.

        Raises ValueError naming unknown keys and listing the valid ones.
        """
        if not isinstance(d, dict):
            raise ValueError(f"a TrainConfig needs a dict of fields, got {type(d).__name__}")
        valid = cls.field_names()
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise ValueError(f"unknown TrainConfig key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(valid)}")
        check_field_types(d)
        task = d.get("task", cls.task)
        preset = d.get("preset", "auto")
        if preset == "auto":
            preset = preset_for_task(task)
        if preset not in PRESETS:
            raise ValueError(f"TrainConfig.preset={preset!r}; valid values: auto, {', '.join(PRESETS)}")
        return cls(**{**PRESETS[preset], **d, "preset": preset})

    @classmethod
    def for_task(cls, task: str, **overrides: Any) -> TrainConfig:
        """``from_dict({"task": task, **overrides})``."""
        return cls.from_dict({"task": task, **overrides})


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def canonical_hash(value: Any) -> str:
    """sha256 (first 16 hex digits) of ``value``'s canonical JSON (sorted keys; non-JSON values as ``str``)."""
    return hashlib.sha256(_canonical(value).encode()).hexdigest()[:16]


# --- validation (issue 15: every bad value a ValueError naming the key) -------------------------
_TYPE_NAMES: dict[str, tuple[type, ...]] = {
    "int": (int,), "float": (int, float), "bool": (bool,), "str": (str,), "dict": (dict,), "list": (list,),
    "tuple": (list, tuple), "None": (type(None),), "Any": (object,), "object": (object,),
}


def _accepted_types(annotation: Any) -> tuple[type, ...] | None:
    """Python types a value of ``annotation`` may have (a JSON value: int passes for float); None = not checkable."""
    if isinstance(annotation, str):
        out: list[type] = []
        for part in annotation.replace("Optional[", "").rstrip("]").split("|"):
            base = part.strip().split("[")[0].removeprefix("typing.")
            if base not in _TYPE_NAMES:
                return None
            out.extend(_TYPE_NAMES[base])
        return tuple(out)
    if isinstance(annotation, type):
        return _TYPE_NAMES.get(annotation.__name__, (annotation,))
    return None


def check_value(where: str, value: Any, annotation: Any) -> None:
    """Raise ValueError ``"{where} must be {annotation}, got {value!r}"`` when ``value`` does not fit."""
    types = _accepted_types(annotation)
    if types is None or object in types:
        return
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if isinstance(value, float) and float not in types and int in types:
        ok = False
    if not ok:
        want = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
        raise ValueError(f"{where} must be {want}, got {value!r} ({type(value).__name__})")


def check_field_types(values: dict[str, Any]) -> None:
    """Type-check TrainConfig field values (a dict of field name -> value) against the annotations."""
    annotations = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
    for name, value in values.items():
        if name in annotations:
            check_value(f"TrainConfig.{name}", value, annotations[name])


def _init_parameters(cls: type) -> tuple[dict[str, Any], bool]:
    """({name: annotation or default-derived type}, takes **kwargs) over ``cls.__init__`` and the bases it
    forwards ``**kwargs`` to (ManiSkill envs pass theirs to ``BaseEnv.__init__``)."""
    import inspect

    params: dict[str, Any] = {}
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        sig = inspect.signature(vars(klass)["__init__"])
        var_kw = False
        for p in list(sig.parameters.values())[1:]:
            if p.kind is p.VAR_KEYWORD:
                var_kw = True
            elif p.kind is not p.VAR_POSITIONAL and p.name not in params:
                ann = p.annotation if p.annotation is not p.empty else (
                    type(p.default) if p.default not in (p.empty, None) else None)
                params[p.name] = ann
        if not var_kw:
            return params, False
    return params, True


def check_kwargs(cfg: TrainConfig) -> None:
    """Check ``method_kwargs`` against the method class's ``__init__`` (names and types) and
    ``env_kwargs`` / ``eval_env_kwargs`` against the task's constructor (names), without building
    anything. Imports the method and task registries (torch, ManiSkill). Raises ValueError naming
    the key and listing the valid ones."""
    from cvm_bench.agents.intrinsic import registry

    cls = registry.method_class(cfg.method)
    params, var_kw = _init_parameters(cls)
    params.pop("spec", None)
    for k, v in cfg.method_kwargs.items():
        if k not in params:
            if var_kw:
                continue
            raise ValueError(f"TrainConfig.method_kwargs: {cfg.method!r} takes no argument {k!r}; "
                             f"valid: {', '.join(sorted(params)) or '(none)'}")
        check_value(f"TrainConfig.method_kwargs[{k!r}] of {cfg.method!r}", v, params[k])

    for field_name in ("env_kwargs", "eval_env_kwargs"):
        check_env_kwargs(cfg.task, cfg.sim_backend, getattr(cfg, field_name, {}) or {}, f"TrainConfig.{field_name}")


def check_env_kwargs(task: str, sim_backend: str, kwargs: dict[str, Any], where: str) -> None:
    """Check ``gym.make(task, **kwargs)``'s keyword names and types against the task's constructor (the torch
    simulator's class for ``sim_backend="torch"``), without building anything; ValueError naming ``where``, the
    key and the valid ones. A task outside ManiSkill's registry is left to the caller's task check."""
    if sim_backend == "torch":  # the torch simulator's class: no ManiSkill import
        from cvm_bench.sim import task_class

        env_params, _ = _init_parameters(task_class(task))
        env_var_kw = False  # its **unsupported only collects names to refuse
    else:
        from mani_skill.utils.registration import REGISTERED_ENVS

        from cvm_bench.tasks import load_task_modules

        load_task_modules()
        if task not in REGISTERED_ENVS:
            return  # a task outside ManiSkill's registry: the trainer's check_task names the valid ones
        env_params, env_var_kw = _init_parameters(REGISTERED_ENVS[task].cls)
    env_params.update({"max_episode_steps": int, "disable_env_checker": bool})  # gym.make's own keywords
    for k, v in kwargs.items():
        if k not in env_params:
            if env_var_kw:
                continue
            raise ValueError(f"{where}: {task} takes no argument {k!r}; valid: {', '.join(sorted(env_params))}")
        check_value(f"{where}[{k!r}] of {task}", v, env_params[k])
