"""Episode metrics as data: what a task reports each step, and how an episode sums it up.

A task class declares its metrics in a class attribute, the way ManiSkill's ``evaluate()``
returns a dict that everything downstream iterates::

    class MyTask(BaseEnv):
        EPISODE_METRICS = (*SUCCESS_METRICS,
                           Metric("tcp_speed", "max", higher_is_better=False, doc="peak speed (m/s)"))
        def evaluate(self):
            return dict(success=..., tcp_speed=...)      # (N,) tensors, every step

Each ``Metric`` reads one ``evaluate()``/``info`` key (``key``, default its ``name``) and reduces
the steps of an episode to one number with its ``aggregate``:

    final   the value at the episode's last step
    max     the largest value of the episode
    mean    the mean over the episode's steps
    any     1.0 when the value was true (non-zero) at some step, else 0.0

The trainer's logs (``train/<name>``), the evaluator (``eval/<name>``, copied into
``final.json`` with the declarations under ``"metrics"``), the leaderboard's tables (one per
metric with ``table=True``, ranked in the metric's direction) and ``collect``'s dataset card
all iterate the declarations, so a new metric touches its task alone. ``EpisodeStats`` is the
one accumulator they share. A class without ``EPISODE_METRICS`` (ManiSkill's own tasks)
reports ``SUCCESS_METRICS``; ``EPISODE_METRICS`` may also hold plain mappings of ``Metric``'s
fields, so a task module can declare its metrics without importing this one.

This module imports neither SAPIEN nor ManiSkill, and torch only once an ``EpisodeStats`` runs, so
the leaderboard reads declarations without torch.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

AGGREGATES = ("final", "max", "mean", "any")
# the accumulator's own columns and the evaluator's episode count: no metric may take these names
RESERVED_NAMES = ("return", "episode_len", "episodes")


@dataclass(frozen=True)
class Metric:
    """One episode metric of a task (see the module docstring).

    name: the column it is logged under (``train/<name>``, ``eval/<name>``, the leaderboard).
    aggregate: ``final``, ``max``, ``mean`` or ``any`` (how the episode's steps reduce to one number).
    higher_is_better: the direction the leaderboard ranks and bolds in.
    doc: one line saying what it measures (the leaderboard's caption uses it).
    key: the ``info`` key it reads each step; None: ``name``.
    table: whether the leaderboard gives it a table.
    """

    name: str
    aggregate: str
    higher_is_better: bool = True
    doc: str = ""
    key: str | None = None
    table: bool = True

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"Metric name {self.name!r} must be an identifier (it becomes a log key)")
        if self.name in RESERVED_NAMES:
            raise ValueError(f"Metric name {self.name!r} is reserved ({', '.join(RESERVED_NAMES)})")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"Metric {self.name!r}: aggregate={self.aggregate!r}; valid values: {', '.join(AGGREGATES)}")
        if not isinstance(self.higher_is_better, bool) or not isinstance(self.table, bool):
            raise ValueError(f"Metric {self.name!r}: higher_is_better and table must be bools")
        if not isinstance(self.doc, str) or not (self.key is None or isinstance(self.key, str)):
            raise ValueError(f"Metric {self.name!r}: doc must be a string and key a string or None")

    @property
    def info_key(self) -> str:
        """The ``info`` key read each step."""
        return self.key or self.name

    def to_dict(self) -> dict[str, Any]:
        """The declaration as JSON-ready data (``final.json``'s ``"metrics"`` list holds these)."""
        return asdict(self)


SUCCESS_METRICS: tuple[Metric, ...] = (
    Metric("success_once", "any", True, "episodes in which the task succeeded at some step", key="success"),
    Metric("success_at_end", "final", True, "episodes in success at their last step", key="success", table=False),
)
"""What every ManiSkill task reports (``info["success"]``): the default declaration."""


def as_metrics(declared: Iterable[Metric | Mapping[str, Any]], where: str = "EPISODE_METRICS") -> tuple[Metric, ...]:
    """``Metric`` objects from declarations (``Metric`` or mappings of its fields); ValueError naming ``where``.

    Names must be unique.
    """
    out: list[Metric] = []
    try:
        for m in declared:
            if isinstance(m, Metric):
                out.append(m)
            elif isinstance(m, Mapping):
                out.append(Metric(**m))
            else:
                raise ValueError(f"{m!r} is neither a Metric nor a mapping of its fields")
    except TypeError as e:  # not iterable, or a mapping with unknown / missing fields
        raise ValueError(f"{where}: {e}") from None
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    names = [m.name for m in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{where}: metric names {dup} are declared more than once")
    return tuple(out)


def declared_metrics(task_cls: type) -> tuple[Metric, ...]:
    """A task class's ``EPISODE_METRICS`` as ``Metric`` objects (``SUCCESS_METRICS`` when it declares none)."""
    declared = getattr(task_cls, "EPISODE_METRICS", None)
    if declared is None:
        return SUCCESS_METRICS
    return as_metrics(declared, where=f"{getattr(task_cls, '__name__', task_cls)}.EPISODE_METRICS")


class EpisodeStats:
    """The running aggregates of N envs' episodes in progress: return, length and every metric.

    One accumulator for the trainer's logs, the evaluator and ``collect``. All state is (N,)
    tensors on ``device``; ``update`` and ``end`` are batched torch ops (no loop over envs, no
    host sync), so they can run every step of a rollout.

    - ``update(reward, info)``: fold in one vector step; ``reward`` (N,) float, ``info`` a mapping
      of ``info`` keys to (N,) tensors (bool or float) of this step, before any reset. A metric
      whose key is missing is skipped this step.
    - ``end(mask)``: the values of the episodes that end where ``mask`` ((N,) bool), then starts
      those envs afresh. Returns {``return``, ``episode_len``, each reported metric's name}:
      (N,) float32, the value where ``mask``, 0 elsewhere.
    - ``step(reward, info, done)`` = ``update`` then ``end(done)``.

    ``reported``: the names of the metrics some step has reported (host-side bookkeeping, from
    the keys present; a metric never reported has no value). ``state_dict`` holds everything,
    for an exact resume.
    """

    def __init__(self, metrics: Iterable[Metric], num_envs: int, device: torch.device | str = "cpu"):
        import torch

        self.metrics = tuple(metrics)
        self.num_envs, self.device = int(num_envs), torch.device(device)
        self.reported: set[str] = set()
        self._state = self._fresh()

    @property
    def names(self) -> tuple[str, ...]:
        """The columns ``end`` can return: ``return``, ``episode_len``, then every metric's name."""
        return ("return", "episode_len", *(m.name for m in self.metrics))

    def _fresh(self) -> dict[str, torch.Tensor]:
        import torch

        n, dev = self.num_envs, self.device
        # "length" and "return": the key names of checkpoints written before the metrics were data
        state = {"return": torch.zeros(n, device=dev), "length": torch.zeros(n, device=dev)}
        for m in self.metrics:
            if m.aggregate == "any":
                state[m.name] = torch.zeros(n, dtype=torch.bool, device=dev)
            elif m.aggregate == "max":
                state[m.name] = torch.full((n,), -math.inf, device=dev)
            else:  # final: the last value; mean: the running sum, with its own step count
                state[m.name] = torch.zeros(n, device=dev)
                if m.aggregate == "mean":
                    state[f"{m.name}/steps"] = torch.zeros(n, device=dev)
        return state

    def update(self, reward: torch.Tensor, info: Mapping[str, torch.Tensor]) -> None:
        import torch  # already loaded: a dictionary look-up

        s = self._state
        s["return"] += reward
        s["length"] += 1
        for m in self.metrics:
            v = info.get(m.info_key)
            if v is None:
                continue
            self.reported.add(m.name)
            acc = s[m.name]
            if m.aggregate == "any":
                acc |= v if v.dtype == torch.bool else v != 0
            elif m.aggregate == "final":
                acc.copy_(v)  # a copy: the env may reuse its info tensors
            elif m.aggregate == "max":
                torch.maximum(acc, v.float(), out=acc)
            else:
                acc += v
                s[f"{m.name}/steps"] += 1

    def end(self, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        import torch

        s = self._state
        # where(), not a product with the mask: an env that has not ended may hold -inf (max)
        out = {"return": torch.where(mask, s["return"], 0.0), "episode_len": torch.where(mask, s["length"], 0.0)}
        for m in self.metrics:
            if m.name in self.reported:
                out[m.name] = torch.where(mask, self._value(m), 0.0)
        keep = ~mask
        s["return"] *= keep
        s["length"] *= keep
        for m in self.metrics:
            if m.aggregate == "any":
                s[m.name] &= keep
            elif m.aggregate == "max":
                s[m.name].masked_fill_(mask, -math.inf)
            else:
                s[m.name] *= keep
                if m.aggregate == "mean":
                    s[f"{m.name}/steps"] *= keep
        return out

    def step(self, reward: torch.Tensor, info: Mapping[str, torch.Tensor], done: torch.Tensor) -> dict[str, torch.Tensor]:
        self.update(reward, info)
        return self.end(done)

    def _value(self, m: Metric) -> torch.Tensor:
        acc = self._state[m.name]
        if m.aggregate == "any":
            return acc.float()
        if m.aggregate == "mean":
            return acc / self._state[f"{m.name}/steps"].clamp(min=1)
        return acc

    def state_dict(self) -> dict[str, Any]:
        """Copies of every running tensor (on their device) and the reported names."""
        return {**{k: v.clone() for k, v in self._state.items()}, "reported": sorted(self.reported)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore ``state_dict()``; keys it lacks (an older checkpoint) keep their fresh values."""
        import torch

        for k, v in state.items():
            if k == "reported":
                self.reported = set(v)
            elif k in self._state:
                self._state[k] = torch.as_tensor(v).to(self.device, self._state[k].dtype).clone()
