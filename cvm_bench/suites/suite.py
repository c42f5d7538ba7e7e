"""Suite files: tasks x methods x seeds at one budget, in TOML.

A suite file::

    name = "quick"                        # required; also the default output folder name
    description = "..."                   # optional
    tasks = ["CVM-RoomCoverage-Easy-v1"]  # required, non-empty, distinct
    methods = ["ppo", "cvm", "rnd"]      # required: registered methods or variant labels
    seeds = [0, 1]                        # required, distinct ints
    steps = 40000                         # required: env steps per run (TrainConfig.total_steps)

    [defaults]                            # optional: TrainConfig fields for every run
    num_envs = 8

    [task_overrides."CVM-RoomCoverage-Easy-v1"]   # optional: per task
    env_kwargs = { max_episode_steps = 200 }

    [method_overrides."cvm-beta0.1"]      # optional: per methods entry
    method = "cvm"                        # a variant: base method (registry name) ...
    label = "CVM (beta = 0.1)"            # ... its name in tables (default: the entry)
    method_kwargs = { beta = 0.1 }        # other keys are TrainConfig fields

Precedence: defaults < task_overrides < method_overrides; the dict-valued
fields (``method_kwargs``, ``env_kwargs``) are merged key by key. ``task``,
``method``, ``seed`` and ``total_steps`` come from the suite itself and cannot
be overridden. Every error names the file and the offending key or value.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

TOP_KEYS = ("name", "description", "tasks", "methods", "seeds", "steps", "defaults",
            "task_overrides", "method_overrides")
REQUIRED_KEYS = ("name", "tasks", "methods", "seeds", "steps")
VARIANT_KEYS = ("method", "label")  # suite-only keys of a method_overrides table
SUITE_SET_FIELDS = ("task", "method", "seed", "total_steps")
MERGED_FIELDS = ("method_kwargs", "env_kwargs", "eval_env_kwargs")
# The TrainConfig fields the cross-team contract promises; the real dataclass is used when importable.
CONTRACT_FIELDS = ("task", "method", "seed", "total_steps", "num_envs", "reward_free", "ext_coef",
                   "int_coef", "method_kwargs", "env_kwargs", "eval_env_kwargs", "checkpoint_every", "eval_episodes")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=-]*$")


class SuiteError(ValueError):
    """A malformed suite file; the message names the file and the problem."""


def train_config_fields() -> tuple[str, ...]:
    """Field names of ``cvm_bench.agents.config.TrainConfig`` (the contract's list if it is not importable)."""
    try:
        from cvm_bench.agents.config import TrainConfig
    except ImportError:
        return CONTRACT_FIELDS
    return tuple(f.name for f in dataclasses.fields(TrainConfig))


def builtin_suites() -> list[str]:
    """Names of the suites shipped in ``cvm_bench/suites/builtin/``."""
    folder = resources.files("cvm_bench.suites") / "builtin"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve_suite_path(name_or_path: str | Path) -> Path:
    """A built-in suite name (``quick``, ``paper``, ...) or a path to a ``.toml`` file -> the file's path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SuiteError(f"suite file {p} does not exist (built-in suites: {', '.join(builtin_suites())})")
        return p
    builtin = resources.files("cvm_bench.suites") / "builtin" / f"{name_or_path}.toml"
    if not builtin.is_file():
        raise SuiteError(f"unknown suite {str(name_or_path)!r}: not a file and not a built-in suite "
                         f"(built-in suites: {', '.join(builtin_suites())})")
    return Path(str(builtin))


@dataclass(frozen=True)
class RunSpec:
    """One run of a suite: where it goes and the full TrainConfig it trains with."""

    run_id: str            # folder name: "{task}__{entry}__s{seed}"
    task: str
    entry: str             # the suite's methods entry (a registry name or a variant)
    label: str             # its name in tables
    seed: int
    config: dict[str, Any]  # TrainConfig fields (``TrainConfig.from_dict(config)``)

    @property
    def config_hash(self) -> str:
        """The trainer's hash of the run's config (``run_config_hash``): what its final.json records too."""
        return run_config_hash(self.config)


def run_config_hash(config: dict[str, Any]) -> str:
    """``TrainConfig.from_dict(config).config_hash()``: THE configuration hash of a run's config fields,
    the one ``bench.json`` and ``final.json`` both record. ValueError for a config that is no TrainConfig."""
    from cvm_bench.agents.config import TrainConfig

    return TrainConfig.from_dict(config).config_hash()


def same_run_request(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether two ``bench.json`` records ask for the same run: the same ``config_hash``, or (a record
    written before bench.json held the trainer's hash) the same suite config."""
    return old.get("config_hash") == new.get("config_hash") or old.get("config") == new.get("config")


@dataclass(frozen=True)
class Suite:
    """A parsed, validated suite file."""

    name: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    description: str = ""
    defaults: dict[str, Any] = field(default_factory=dict)
    task_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    method_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    path: str = ""

    def base_method(self, entry: str) -> str:
        """The registry name an entry trains with (the entry itself unless it is a variant)."""
        return self.method_overrides.get(entry, {}).get("method", entry)

    def label(self, entry: str) -> str:
        return self.method_overrides.get(entry, {}).get("label", entry)

    def runs(self) -> list[RunSpec]:
        """Every run, ordered seed-major (all tasks x methods for seed 0 first), so a partial suite is balanced."""
        out = []
        for seed in self.seeds:
            for task in self.tasks:
                for entry in self.methods:
                    cfg: dict[str, Any] = {}
                    for layer in (self.defaults, self.task_overrides.get(task, {}),
                                  {k: v for k, v in self.method_overrides.get(entry, {}).items()
                                   if k not in VARIANT_KEYS}):
                        for k, v in layer.items():
                            if k in MERGED_FIELDS:
                                cfg[k] = {**cfg.get(k, {}), **v}
                            else:
                                cfg[k] = v
                    cfg.update(task=task, method=self.base_method(entry), seed=seed, total_steps=self.steps)
                    out.append(RunSpec(run_id=f"{task}__{entry}__s{seed}", task=task, entry=entry,
                                       label=self.label(entry), seed=seed, config=cfg))
        return out

    def check_registries(self) -> None:
        """Raise SuiteError when a task id or base method is not registered (imports ``cvm_bench``)."""
        import gymnasium as gym

        from cvm_bench.agents.intrinsic import registry
        from cvm_bench.sim import TORCH_TASK_IDS

        # a task whose runs are all on the torch simulator needs no ManiSkill registry (nor its import)
        not_torch = {r.task for r in self.runs() if r.config.get("sim_backend") != "torch"}
        torch_only = set(self.tasks) - not_torch
        known_tasks = set(TORCH_TASK_IDS)
        if set(self.tasks) - torch_only:
            from cvm_bench.tasks import load_task_modules

            load_task_modules()  # ManiSkill's built-in ids and ours, with their real entry points
            known_tasks = set(gym.registry)
        for t in self.tasks:
            if t in torch_only and t not in known_tasks:
                raise SuiteError(f"suite {self.path or self.name}: task {t!r} runs on sim_backend \"torch\", which "
                                 f"runs the room-coverage tasks only: {', '.join(TORCH_TASK_IDS)}")
            if t not in known_tasks:
                cvm = sorted(k for k in known_tasks if k.startswith("CVM-"))
                raise SuiteError(f"suite {self.path or self.name}: unknown task {t!r} "
                                 f"(registered CVM tasks: {', '.join(cvm) or 'none'})")
        for entry in self.methods:
            try:
                registry.check_name(self.base_method(entry))
            except ValueError as e:
                raise SuiteError(f"suite {self.path or self.name}: methods entry {entry!r}: {e}") from None

    def origin(self, task: str, entry: str, key: str, inner: str | None = None) -> str:
        """Where a run's value of ``key`` (of ``key.inner`` for the merged dict fields) comes from:
        ``[method_overrides."E"]``, ``[task_overrides."T"]``, ``[defaults]`` (the last layer that sets
        it wins) or the suite's own keys."""
        layers = ((f'[method_overrides."{entry}"]', self.method_overrides.get(entry, {})),
                  (f'[task_overrides."{task}"]', self.task_overrides.get(task, {})), ("[defaults]", self.defaults))
        for name, table in layers:
            if key in table and (inner is None or key not in MERGED_FIELDS or inner in table[key]):
                return f"{name} {key}" + (f".{inner}" if inner is not None and key in MERGED_FIELDS else "")
        return {"task": "tasks", "method": "methods", "seed": "seeds", "total_steps": "steps"}.get(key, key)

    def validate(self) -> None:
        """Raise SuiteError unless every run's config is a valid TrainConfig whose ``method_kwargs``,
        ``env_kwargs`` and ``eval_env_kwargs`` the method and task accept (names and types).

        Builds each distinct (task, entry) config (imports torch and ManiSkill); the message names
        the file, the table and the key. ``cvm-bench run --dry-run`` runs it too.
        """
        from cvm_bench.agents.config import TrainConfig, check_kwargs
        from cvm_bench.training import check_method

        self.check_registries()
        seed0 = self.seeds[0]
        for spec in self.runs():
            if spec.seed != seed0:  # runs differ from the first seed's only in ``seed``
                continue
            try:
                cfg = TrainConfig.from_dict(spec.config)
                try:  # a method of the other regime (sac+bc online): the methods entry is what is wrong
                    check_method(cfg.method, cfg.regime)
                except ValueError as e:
                    raise SuiteError(f"suite file {self.path or self.name}: methods entry {spec.entry!r} "
                                     f"(run {spec.run_id}): {e}") from None
                check_kwargs(cfg)
                if cfg.regime == "offline":
                    from cvm_bench.training.trainer import check_regime_inputs

                    try:
                        check_regime_inputs(cfg)  # offline_kwargs (names, types)
                    except ValueError as e:
                        raise SuiteError(f"suite file {self.path or self.name}: "
                                         f"{self.origin(spec.task, spec.entry, 'offline_kwargs')} "
                                         f"(run {spec.run_id}): {e}") from None
            except SuiteError:
                raise
            except ValueError as e:
                m = re.search(r"TrainConfig\.(\w+)(?:\['([^']+)'\]|: \S+ takes no argument '([^']+)')?", str(e))
                where = self.origin(spec.task, spec.entry, m.group(1), m.group(2) or m.group(3)) if m else "config"
                raise SuiteError(f"suite file {self.path or self.name}: {where} (run {spec.run_id}): {e}") from None


def _err(src: str, msg: str) -> SuiteError:
    return SuiteError(f"suite file {src}: {msg}")


def _check_list(src: str, data: dict, key: str, typ: type) -> tuple:
    v = data[key]
    if not isinstance(v, list) or not v:
        raise _err(src, f"{key!r} must be a non-empty list, got {v!r}")
    for x in v:
        if not isinstance(x, typ) or isinstance(x, bool):
            raise _err(src, f"{key!r} entries must be {typ.__name__}s, got {x!r}")
    dup = sorted({x for x in v if v.count(x) > 1}, key=str)
    if dup:
        raise _err(src, f"{key!r} has duplicates: {dup}")
    return tuple(v)


def _check_fields(src: str, where: str, table: Any, fields: tuple[str, ...], extra: tuple[str, ...] = ()) -> dict:
    if not isinstance(table, dict):
        raise _err(src, f"{where} must be a table, got {table!r}")
    for k, v in table.items():
        if k in SUITE_SET_FIELDS and k not in extra:
            raise _err(src, f"{where}: {k!r} is set by the suite itself (tasks/methods/seeds/steps), "
                            f"not an override")
        if k not in fields and k not in extra:
            settable = sorted(set(fields) - set(SUITE_SET_FIELDS)) + list(extra)
            raise _err(src, f"{where}: unknown key {k!r} (valid keys: {', '.join(settable)})")
        if k in MERGED_FIELDS and not isinstance(v, dict):
            raise _err(src, f"{where}: {k!r} must be a table, got {v!r}")
    return dict(table)


def parse_suite(text: str, source: str = "<string>", fields: tuple[str, ...] | None = None) -> Suite:
    """Parse and validate suite TOML ``text``; ``source`` names it in errors. Raises SuiteError."""
    fields = train_config_fields() if fields is None else fields
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _err(source, f"not valid TOML: {e}") from None
    for k in data:
        if k not in TOP_KEYS:
            raise _err(source, f"unknown key {k!r} (valid keys: {', '.join(TOP_KEYS)})")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise _err(source, f"missing required key(s) {', '.join(map(repr, missing))}")
    name = data["name"]
    if not isinstance(name, str) or not _ID_RE.match(name):
        raise _err(source, f"'name' must be a simple identifier (letters, digits, . _ + = -), got {name!r}")
    tasks = _check_list(source, data, "tasks", str)
    methods = _check_list(source, data, "methods", str)
    seeds = _check_list(source, data, "seeds", int)
    for m in methods:
        if not _ID_RE.match(m) or "__" in m:
            raise _err(source, f"methods entry {m!r} must use only letters, digits and . _ + = - (no '__')")
    steps = data["steps"]
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise _err(source, f"'steps' must be a positive integer (env steps per run), got {steps!r}")
    defaults = _check_fields(source, "[defaults]", data.get("defaults", {}), fields)
    task_ov = data.get("task_overrides", {})
    if not isinstance(task_ov, dict):
        raise _err(source, f"'task_overrides' must be a table of tables, got {task_ov!r}")
    for t, table in task_ov.items():
        if t not in tasks:
            raise _err(source, f"[task_overrides.{t!r}] names a task not in 'tasks' ({', '.join(tasks)})")
        task_ov[t] = _check_fields(source, f"[task_overrides.{t!r}]", table, fields)
    method_ov = data.get("method_overrides", {})
    if not isinstance(method_ov, dict):
        raise _err(source, f"'method_overrides' must be a table of tables, got {method_ov!r}")
    for m, table in method_ov.items():
        if m not in methods:
            raise _err(source, f"[method_overrides.{m!r}] names an entry not in 'methods' ({', '.join(methods)})")
        method_ov[m] = _check_fields(source, f"[method_overrides.{m!r}]", table, fields, extra=VARIANT_KEYS)
        for k in VARIANT_KEYS:
            if k in table and not isinstance(table[k], str):
                raise _err(source, f"[method_overrides.{m!r}]: {k!r} must be a string, got {table[k]!r}")
    labels = [method_ov.get(m, {}).get("label", m) for m in methods]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise _err(source, f"two methods entries share the label(s) {dup}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise _err(source, f"'description' must be a string, got {desc!r}")
    return Suite(name=name, tasks=tasks, methods=methods, seeds=seeds, steps=steps, description=desc,
                 defaults=defaults, task_overrides=task_ov, method_overrides=method_ov, path=source)


def load_suite(name_or_path: str | Path, steps: int | None = None) -> Suite:
    """Load a built-in suite by name or a suite file by path; ``steps`` overrides its budget."""
    path = resolve_suite_path(name_or_path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SuiteError(f"suite file {path}: cannot read it ({e})") from None
    suite = parse_suite(text, source=str(path))
    if steps is not None:
        if steps < 1:
            raise SuiteError(f"--steps must be a positive integer, got {steps}")
        suite = dataclasses.replace(suite, steps=steps)
    return suite
