"""The divergence guard: one check per iteration, for both trainers, on values already brought to the host.

A trainer puts 0-d device tensors of its health into the ONE device->host copy of its metrics row
(:func:`health_scalars`: are the parameters, the advantages, the bonus finite?) and records, from the
host values, the quantities that were not finite (:func:`nonfinite`) in its ``nonfinite`` attribute.
The run loop (``training/rundir.py``) reads that list after every ``iterate`` and, when it is not
empty, stops the run with a :class:`cvm_bench.errors.DivergenceError` before anything of the diverged
iteration is written: metrics.jsonl ends at the last good iteration and the newest checkpoint is the
last good one. No host sync is added per step, and none per iteration beyond the row's own copy.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import torch
from torch import nn

PREFIX = "guard/"  # health keys: computed with the row's scalars, never logged


def all_finite(tensors: Iterable[torch.Tensor]) -> torch.Tensor:
    """0-d float tensor: 1 when every element of every tensor is finite, else 0 (device-side, no sync)."""
    flags = [torch.isfinite(t.detach()).all() for t in tensors]
    if not flags:
        return torch.ones(())
    return torch.stack(flags).all().float()


def health_scalars(modules: Mapping[str, nn.Module], tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``guard/<name>`` 0-d tensors: for each module, whether its parameters are finite; for each tensor
    (advantages, bonus, ...), whether it is."""
    out = {f"{PREFIX}{name}": all_finite([t]) for name, t in tensors.items()}
    out.update({f"{PREFIX}{name} parameters": all_finite(m.parameters()) for name, m in modules.items()})
    return out


def nonfinite(host: Mapping[str, float], checked: Iterable[str] = ()) -> list[str]:
    """The names of what diverged, from a row's host values, roughly in causal order: the ``guard/`` tensor
    flags that are 0 (bonus, advantages: what the update consumed), each key of ``checked`` (losses, bonus means)
    whose value is not finite, then the modules whose parameters are not finite (what the update produced).
    Pops nothing: callers drop ``guard/`` keys."""
    flags = [k[len(PREFIX):] for k, v in host.items() if k.startswith(PREFIX) and v != 1.0]
    bad = [k for k in flags if not k.endswith(" parameters")]
    bad += [k for k in checked if k in host and host[k] is not None and not math.isfinite(host[k])]
    return bad + [k for k in flags if k.endswith(" parameters")]
