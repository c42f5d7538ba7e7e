"""Run records (one training-run directory each) and their aggregation over seeds.

A run directory is what ``cvm_bench.training.train`` writes (``config.json``,
``metrics.jsonl``, ``final.json`` last, ...), plus ``bench.json`` when the
benchmark runner made it: ``{"suite", "entry", "label", "run_id", "config",
"config_hash"}``. A run is *finished* when ``final.json`` exists.

``load_runs(root)`` finds every run directory under ``root``; a record that
cannot be read becomes a ``RecordError`` naming the file and the problem, and
the other records still load; a corrupt ``metrics.jsonl`` line is a warning
naming the file and the line (the run keeps its final.json numbers). ``pool(records)`` groups finished runs by
(suite, regime, task, label) and refuses (``PoolingError``) to pool runs whose
budgets or configs differ, naming the field and the runs.

Metrics: a record's ``metrics`` are the task's declarations (``cvm_bench.metrics.Metric``) that
final.json holds under ``"metrics"`` (``LEGACY_METRICS`` for records written before it), and
``RunRecord.metric(name)`` is the final evaluation's value (``eval/<name>``; an older record's
summary key, e.g. ``success_rate``, when it lacks that key).
"""

from __future__ import annotations

import gzip
import json
import math
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvm_bench import io
from cvm_bench.agents.config import NOT_HASHED, RUN_METADATA
from cvm_bench.metrics import SUCCESS_METRICS, Metric, as_metrics

FINAL_REQUIRED = {"task": str, "method": str, "seed": int, "total_steps": int}
FINAL_NUMBERS = ("success_rate", "sps")  # required keys, a number or null (no evaluation / no timing)
FINAL_OPTIONAL_NUMBERS = ("env_steps", "success_at_end", "coverage", "return", "wall_time_s",
                          "intrinsic/logdet_growth", "intrinsic/drift", "intrinsic/drift_normalized")
# final.json keys renamed when the trainer started copying every ``intrinsic/*`` metric as-is:
# old records' top-level names are read as the new ones.
FINAL_RENAMED = {"logdet_growth": "intrinsic/logdet_growth", "drift": "intrinsic/drift"}
# config.json keys pooled runs may differ in: the seed (what pooling averages over), the fields that
# change no number (the trainer's NOT_HASHED: one list) and the run's metadata (versions, commit, hardware).
BOOKKEEPING_FIELDS = frozenset({"seed", *NOT_HASHED, *RUN_METADATA})
# Fields every method of one task column must share: the budget and the task configuration.
TASK_FIELDS = ("total_steps", "env_kwargs", "eval_env_kwargs", "num_envs", "eval_episodes", "reward_free", "regime")
ADHOC_SUITE = "(runs)"
PRIVILEGED_OBS_MODES = ("state", "state_dict")
LEGACY_METRICS: tuple[Metric, ...] = (
    *SUCCESS_METRICS, Metric("coverage", "final", True, "map revealed by the episode's end"))
"""The metrics of a final.json written before the records declared them (coverage: room coverage only)."""
SUMMARY_KEYS = {"success_once": "success_rate"}
"""final.json's summary key of a metric, read for a record without the metric's ``eval/<name>`` key
(other metrics: the key named like the metric, e.g. ``coverage``)."""


class RecordError(ValueError):
    """A run record that cannot be used; ``str()`` names the file and the problem."""

    def __init__(self, path: Path | str, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class PoolingError(ValueError):
    """Runs that must not be averaged together (different budgets or configs)."""


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (``cvm_bench.io``), creating its directory."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=str))


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as e:
        raise RecordError(path, f"cannot read it ({e.strerror})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise RecordError(path, f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None


def read_curves(path: str | Path) -> dict[str, list[float]]:
    """``metrics.jsonl`` -> {key: values} aligned on rows (NaN where a row lacks the key).

    A truncated LAST line (a run killed mid-write) is ignored; a corrupt line
    elsewhere raises RecordError naming the line.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise RecordError(path, f"cannot read it ({e.strerror})") from None
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not an object")
        except ValueError as e:
            if i == len(lines) - 1:
                break
            raise RecordError(path, f"line {i + 1} is not a JSON object ({e})") from None
        rows.append(row)
    keys: list[str] = []
    for row in rows:
        keys.extend(k for k in row if k not in keys)
    out: dict[str, list[float]] = {}
    for k in keys:
        vals = []
        for row in rows:
            v = row.get(k)
            vals.append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan)
        out[k] = vals
    return out


@dataclass
class RunRecord:
    """One run directory. ``final`` is None for an unfinished run."""

    path: Path
    config: dict[str, Any]
    final: dict[str, Any] | None
    bench: dict[str, Any] | None = None
    embedded: dict[str, Any] | None = None  # a results bundle's run: its curves and usage, held in memory

    @property
    def task(self) -> str:
        return self.config["task"]

    @property
    def method(self) -> str:
        return self.config["method"]

    @property
    def seed(self) -> int:
        return self.config["seed"]

    @property
    def label(self) -> str:
        """The method's name in tables: the suite's label for it, else the registry name."""
        return (self.bench or {}).get("label") or self.method

    @property
    def suite(self) -> str:
        return (self.bench or {}).get("suite") or ADHOC_SUITE

    @property
    def reward_free(self) -> bool:
        return bool(self.config.get("reward_free", False))

    @property
    def regime(self) -> str:
        """``online`` (PPO) or ``offline`` (SAC+BC on a dataset); runs older than the field are online."""
        return str(self.config.get("regime") or "online")

    @property
    def finished(self) -> bool:
        return self.final is not None

    @property
    def privileged(self) -> bool:
        """Trained on privileged observations: ``state`` / ``state_dict`` hold object poses, the target's one-hot,
        the rover's pose and the goal, which the paper's agents never see (its protocol: egocentric sensing). Every
        config.json the trainer writes names its obs mode; a record without one is not marked."""
        return self.config.get("obs_mode") in PRIVILEGED_OBS_MODES

    @property
    def simulator(self) -> str:
        """Which simulator the run trained on: ``torch`` (the batched torch simulator), ``ManiSkill GPU``,
        ``ManiSkill CPU`` or ``ManiSkill`` (``sim_backend="auto"``: whichever this machine had)."""
        backend = str(self.config.get("sim_backend") or "auto").split(":")[0]
        return {"torch": "torch", "cpu": "ManiSkill CPU", "physx_cpu": "ManiSkill CPU", "gpu": "ManiSkill GPU",
                "cuda": "ManiSkill GPU", "physx_cuda": "ManiSkill GPU"}.get(backend, "ManiSkill")

    def train_config(self) -> dict[str, Any]:
        """The config minus bookkeeping keys (versions, git commit, hardware, ...)."""
        return {k: v for k, v in self.config.items() if k not in ("versions", "git_commit", "hardware")}

    def steps_per_cpu_s(self) -> float | None:
        """Env steps per CPU second of training (runner's ``usage.json``); None without it."""
        try:
            u = self.embedded["usage"] if self.embedded is not None else json.loads((self.path / "usage.json").read_text())
            return float(u["env_steps"]) / float(u["cpu_s"]) if u["cpu_s"] > 0 else None
        except (OSError, ValueError, KeyError, TypeError):
            return None

    @property
    def metrics(self) -> tuple[Metric, ...]:
        """The task's metric declarations as final.json records them (``LEGACY_METRICS`` when it does not)."""
        declared = (self.final or {}).get("metrics")
        return LEGACY_METRICS if declared is None else as_metrics(declared, where=str(self.path / "final.json"))

    def metric(self, name: str) -> float | None:
        """The final evaluation's value of metric ``name`` (see the module docstring); None without one."""
        final = self.final or {}
        key = f"eval/{name}"
        v = final[key] if key in final else final.get(SUMMARY_KEYS.get(name, name))
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    def curves(self) -> dict[str, list[float]]:
        if self.embedded is not None:
            return {k: [math.nan if v is None else float(v) for v in vals]
                    for k, vals in (self.embedded.get("curves") or {}).items()}
        p = self.path / "metrics.jsonl"
        return read_curves(p) if p.exists() else {}


def load_run(path: str | Path) -> RunRecord:
    """Read one run directory; raises RecordError naming the bad file and the problem."""
    path = Path(path)
    cfg_path = path / "config.json"
    if not cfg_path.exists():
        raise RecordError(cfg_path, "missing (not a training-run directory, or the run never started)")
    config = _read_json(cfg_path)
    bench = _read_json(path / "bench.json") if (path / "bench.json").exists() else None
    fin_path = path / "final.json"
    final = _read_json(fin_path) if fin_path.exists() else None
    if fin_path.exists() and final is None:
        raise RecordError(fin_path, "must hold a JSON object, got NoneType")
    return check_record(path, config, final, bench, cfg_path, fin_path, path / "bench.json")


def check_record(path: Path, config: Any, final: Any, bench: Any, cfg_path: Path | str, fin_path: Path | str,
                 bench_path: Path | str, embedded: dict | None = None) -> RunRecord:
    """A :class:`RunRecord` from a run's parsed config.json / final.json (None: unfinished) / bench.json (None),
    after every check of its contents; RecordError names the file (``*_path``) and the problem."""
    if not isinstance(config, dict):
        raise RecordError(cfg_path, f"must hold a JSON object, got {type(config).__name__}")
    for k in ("task", "method", "seed", "total_steps"):
        if k not in config:
            raise RecordError(cfg_path, f"missing key {k!r}")
    if bench is not None and not isinstance(bench, dict):
        raise RecordError(bench_path, "must hold a JSON object")
    if final is not None:
        if not isinstance(final, dict):
            raise RecordError(fin_path, f"must hold a JSON object, got {type(final).__name__}")
        for old, new in FINAL_RENAMED.items():
            if old in final and new not in final:
                final[new] = final.pop(old)
        for k, typ in FINAL_REQUIRED.items():
            if k not in final:
                raise RecordError(fin_path, f"missing key {k!r}")
            if not isinstance(final[k], typ) or isinstance(final[k], bool):
                raise RecordError(fin_path, f"{k!r} has the wrong type: {final[k]!r}")
        for k in FINAL_NUMBERS:
            if k not in final:
                raise RecordError(fin_path, f"missing key {k!r}")
        for k in FINAL_NUMBERS + FINAL_OPTIONAL_NUMBERS:
            v = final.get(k)
            if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
                raise RecordError(fin_path, f"{k!r} must be a number or null, got {v!r}")
        declared = LEGACY_METRICS
        if final.get("metrics") is not None:
            try:
                declared = as_metrics(final["metrics"], where="'metrics'")
            except ValueError as e:
                raise RecordError(fin_path, str(e)) from None
        for m in declared:
            v = final.get(f"eval/{m.name}")
            if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
                raise RecordError(fin_path, f"'eval/{m.name}' must be a number or null, got {v!r}")
        if final["success_rate"] is not None and not 0.0 <= final["success_rate"] <= 1.0:
            raise RecordError(fin_path, f"'success_rate' must lie in [0, 1], got {final['success_rate']!r}")
        for k in ("task", "method", "seed"):
            if final[k] != config[k]:
                raise RecordError(fin_path, f"{k!r} is {final[k]!r} but config.json says {config[k]!r}")
    return RunRecord(path=path, config=config, final=final, bench=bench, embedded=embedded)


def find_run_dirs(root: str | Path) -> list[Path]:
    """Every directory under ``root`` (or ``root`` itself) holding a config.json, final.json or bench.json."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root} is not a directory")
    found = set()
    for name in ("config.json", "final.json", "bench.json"):
        for p in root.rglob(name):
            if not any(part in ("checkpoints", "tb", "eval", "plots", "report") for part in p.parent.parts[-1:]):
                found.add(p.parent)
    return sorted(found)


@dataclass
class LoadResult:
    records: list[RunRecord] = field(default_factory=list)   # finished and unfinished
    errors: list[RecordError] = field(default_factory=list)  # runs left out: their record is unusable
    warnings: list[RecordError] = field(default_factory=list)  # runs kept (final.json is fine), a file is not

    @property
    def finished(self) -> list[RunRecord]:
        return [r for r in self.records if r.finished]

    @property
    def unfinished(self) -> list[RunRecord]:
        return [r for r in self.records if not r.finished]


def load_runs(root: str | Path) -> LoadResult:
    """Load every run under ``root`` (a results folder, or a results bundle file of ``cvm-bench export``);
    unreadable records go to ``errors``, the rest still load."""
    if Path(root).is_file():
        return load_bundle(root)
    res = LoadResult()
    for d in find_run_dirs(root):
        try:
            rec = load_run(d)
        except RecordError as e:
            res.errors.append(e)
            continue
        res.records.append(rec)
        try:  # the learning curves: a corrupt line is named (its curves are left out of the plots)
            rec.curves()
        except RecordError as e:
            res.warnings.append(e)
    return res


GZIP_MAGIC = b"\x1f\x8b"  # a bundle may be gzip-compressed (read by its first bytes, whatever its name)
BUNDLE_FORMAT = "cvm-bench-results"  # results bundles: cvm_bench.suites.bundle writes them
BUNDLE_VERSION = 1


def load_bundle(path: str | Path) -> LoadResult:
    """A bundle file's runs as a :class:`~cvm_bench.suites.results.LoadResult` (a run folder's equivalent)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        if raw[:2] == GZIP_MAGIC:  # `cvm-bench export --out FILE.json.gz`
            raw = gzip.decompress(raw)
        data = json.loads(raw.decode("utf-8"))
    except (EOFError, UnicodeDecodeError, gzip.BadGzipFile, zlib.error) as e:  # BadGzipFile is an OSError: first
        raise ValueError(f"{path}: a truncated or corrupt bundle ({e}); a results bundle is written by "
                         f"`cvm-bench export DIR`") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno}); a results "
                         f"bundle is written by `cvm-bench export DIR`") from None
    if not isinstance(data, dict) or data.get("format") != BUNDLE_FORMAT:
        raise ValueError(f"{path}: not a cvm-bench results bundle (its 'format' must be {BUNDLE_FORMAT!r}); "
                         f"give a results folder or a file written by `cvm-bench export DIR`")
    if data.get("version") != BUNDLE_VERSION:
        raise ValueError(f"{path}: results bundle version {data.get('version')!r}; this cvm-bench reads version "
                         f"{BUNDLE_VERSION}")
    runs = data.get("runs")
    if not isinstance(runs, list):
        raise ValueError(f"{path}: 'runs' must be a list, got {type(runs).__name__}")
    res = LoadResult()
    for i, run in enumerate(runs):
        where = f"{path}: runs[{i}]"
        if not isinstance(run, dict):
            res.errors.append(RecordError(where, f"must be an object, got {type(run).__name__}"))
            continue
        name = str(run.get("run", i))
        where = f"{where} ({name})"
        curves = run.get("curves") or {}
        if not isinstance(curves, dict) or not all(isinstance(v, list) for v in curves.values()):
            res.errors.append(RecordError(where, "'curves' must map keys to lists of numbers"))
            continue
        try:
            rec = check_record(Path(f"{path}::{name}"), run.get("config"), run.get("final"), run.get("bench"),
                                       f"{where} config", f"{where} final", f"{where} bench",
                                       embedded={"curves": curves, "usage": run.get("usage")})
        except RecordError as e:
            res.errors.append(e)
            continue
        res.records.append(rec)
    return res


@dataclass(frozen=True)
class Stat:
    """Mean, sample standard deviation (ddof=1; None for n < 2) and standard error of ``n`` values."""

    mean: float
    std: float | None
    n: int

    @property
    def sem(self) -> float | None:
        return None if self.std is None else self.std / math.sqrt(self.n)


def stat(values: Iterable[float]) -> Stat | None:
    """Stat over the non-None, non-NaN values; None when there are none."""
    xs = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not xs:
        return None
    n = len(xs)
    mean = sum(xs) / n
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1)) if n > 1 else None
    return Stat(mean=mean, std=std, n=n)


def _describe(v: Any) -> str:
    s = json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= 80 else s[:77] + "..."


def _first_difference(runs: Sequence[RunRecord], keys: Iterable[str]) -> str | None:
    ref = runs[0]
    missing = object()
    show = lambda v: "no such field (older code?)" if v is missing else _describe(v)  # noqa: E731
    for key in keys:
        for r in runs[1:]:
            a, b = ref.config.get(key, missing), r.config.get(key, missing)
            if a != b:
                return f"{key!r} differs: {ref.path} has {show(a)}, {r.path} has {show(b)}"
    return None


def check_poolable(runs: Sequence[RunRecord]) -> None:
    """Raise PoolingError when seeds of one (task, label) differ in anything but the seed and bookkeeping."""
    if len(runs) < 2:
        return
    keys = sorted({k for r in runs for k in r.config} - BOOKKEEPING_FIELDS)
    diff = _first_difference(runs, keys)
    if diff:
        raise PoolingError(f"refusing to pool {len(runs)} runs of {runs[0].label!r} on {runs[0].task}: {diff}")
    seeds = [r.seed for r in runs]
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        paths = [str(r.path) for r in runs if r.seed in dup]
        raise PoolingError(f"refusing to pool runs of {runs[0].label!r} on {runs[0].task}: seed(s) {dup} "
                           f"appear more than once ({', '.join(paths)})")


VERSION_KEYS = ("cvm_bench", "mani_skill", "sapien", "torch")
"""The software versions (config.json ``versions``) whose change can change a run's numbers: seeds run under
different ones are marked in the tables, and refused with ``strict``."""


def version_mix(runs: Sequence[RunRecord]) -> str | None:
    """"cvm_bench 0.1.0 (runs/a), 0.2.0 (runs/b)" when the runs were trained under different versions of one of
    ``VERSION_KEYS`` (the first such package); None when they agree (an unrecorded version counts as one)."""
    for key in VERSION_KEYS:
        seen: dict[str, Path] = {}
        for r in runs:
            versions = r.config.get("versions")
            v = versions.get(key) if isinstance(versions, dict) else None
            seen.setdefault(str(v) if v is not None else "unrecorded", r.path)
        if len(seen) > 1:
            return f"{key} " + ", ".join(f"{v} ({p})" for v, p in seen.items())
    return None


def check_comparable(runs: Sequence[RunRecord]) -> None:
    """Raise PoolingError when methods in one task column ran under different budgets or task configs."""
    diff = _first_difference(runs, TASK_FIELDS)
    if diff:
        raise PoolingError(f"refusing to compare methods on {runs[0].task} under different budgets or task "
                           f"configs: {diff}")


@dataclass
class Group:
    """Finished runs of one method (label) on one task within one suite and regime."""

    suite: str
    reward_free: bool
    task: str
    label: str
    runs: list[RunRecord]

    @property
    def regime(self) -> str:
        return self.runs[0].regime

    def stat(self, key: str, scale: float = 1.0) -> Stat | None:
        """Over the runs: final.json's ``key`` times ``scale``."""
        return _scaled(stat(v for v in (r.final.get(key) for r in self.runs) if isinstance(v, (int, float))), scale)

    def metric_stat(self, name: str, scale: float = 1.0) -> Stat | None:
        """Over the runs: the final evaluation's metric ``name`` (``RunRecord.metric``) times ``scale``."""
        return _scaled(stat(r.metric(name) for r in self.runs), scale)

    @property
    def metrics(self) -> tuple[Metric, ...]:
        """The metrics the runs declare, in declaration order (the first run's declaration of a name wins)."""
        return union_metrics(self.runs)

    @property
    def mixed_versions(self) -> str | None:
        """:func:`version_mix` of the runs: which package's versions differ between the seeds, or None."""
        return version_mix(self.runs)


def _scaled(s: Stat | None, scale: float) -> Stat | None:
    if s is None:
        return None
    return Stat(mean=s.mean * scale, std=None if s.std is None else s.std * scale, n=s.n)


def union_metrics(runs: Iterable[RunRecord]) -> tuple[Metric, ...]:
    """Every metric some run declares, first-seen order (the first declaration of a name wins)."""
    out: dict[str, Metric] = {}
    for r in runs:
        for m in r.metrics:
            out.setdefault(m.name, m)
    return tuple(out.values())


def pool(records: Iterable[RunRecord], strict: bool = False) -> list[Group]:
    """Group finished runs by (suite, reward_free, task, label); checks them (PoolingError) and returns the groups.
    Seeds trained under different software versions (``version_mix``) are pooled and marked in the tables
    (``Group.mixed_versions``); ``strict`` refuses them."""
    by_key: dict[tuple, list[RunRecord]] = {}
    for r in records:
        if r.finished:
            by_key.setdefault((r.suite, r.reward_free, r.task, r.label), []).append(r)
    groups = []
    for (suite, rf, task, label), runs in sorted(by_key.items()):
        runs.sort(key=lambda r: r.seed)
        check_poolable(runs)
        mix = version_mix(runs) if strict else None
        if mix:
            raise PoolingError(f"refusing to pool runs of {label!r} on {task} trained under different versions: "
                               f"{mix} (--strict)")
        groups.append(Group(suite=suite, reward_free=rf, task=task, label=label, runs=runs))
    by_column: dict[tuple, list[RunRecord]] = {}
    for g in groups:
        by_column.setdefault((g.suite, g.reward_free, g.task), []).append(g.runs[0])
    for runs in by_column.values():
        check_comparable(runs)
    by_table: dict[tuple, set[str]] = {}
    for g in groups:  # one table = one regime: online and offline numbers are never ranked together
        by_table.setdefault((g.suite, g.reward_free), set()).add(g.regime)
    for (suite, _), regimes in by_table.items():
        if len(regimes) > 1:
            raise PoolingError(f"refusing to pool online and offline runs in one table (suite {suite!r}); "
                               f"keep each regime in its own suite or results folder")
    return groups
