"""Categorical draws from a seeded generator, without a host read on an accelerator.

``torch.multinomial`` checks its probabilities on the host (a device sync per call on CUDA). The Gumbel-max
trick draws from the same distribution with device-side maths only: ``argmax(log p + G)``, G standard Gumbel
noise from ``generator``. ``auto`` (the default) keeps ``torch.multinomial`` on the CPU, where it costs no sync
and every earlier CPU result reproduces bit for bit, and uses Gumbel-max on every other device.
``with sampler("gumbel"):`` forces one method (the host-read probe runs the GPU path on the CPU this way).
"""

from __future__ import annotations

import contextlib

import torch

from cvm_bench.devices import host_reads_free

METHODS = ("auto", "multinomial", "gumbel")
_method = "auto"


@contextlib.contextmanager
def sampler(method: str):
    """Use ``method`` for every draw inside the block."""
    global _method
    if method not in METHODS:
        raise ValueError(f"unknown sampler {method!r}; valid: {', '.join(METHODS)}")
    old, _method = _method, method
    try:
        yield
    finally:
        _method = old


def _use_gumbel(device: torch.device) -> bool:
    return _method == "gumbel" or (_method == "auto" and not host_reads_free(device))


def gumbel_argmax(logits: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """argmax over the last dim of ``logits`` + standard Gumbel noise: one categorical draw per row."""
    u = torch.rand(logits.shape, device=logits.device, generator=generator, dtype=torch.float32)
    tiny = torch.finfo(torch.float32).tiny
    g = -torch.log(-torch.log(u.clamp(tiny, 1.0 - 1e-7)))
    return (logits.float() + g).argmax(-1)


def categorical(probs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One draw per row of ``probs`` (..., K) -> (...,) int64."""
    if _use_gumbel(probs.device):
        return gumbel_argmax(torch.log(probs.clamp_min(0)), generator)
    flat = probs.reshape(-1, probs.shape[-1])
    return torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])


def with_replacement(weights: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` indices drawn with replacement in proportion to the 1-D ``weights`` (K,) -> (n,) int64."""
    if _use_gumbel(weights.device):
        return gumbel_argmax(torch.log(weights.clamp_min(0)).expand(n, -1), generator)
    return torch.multinomial(weights, n, replacement=True, generator=generator)
