"""Batched torch kernels of the device coverage path: the 2-D ray-vs-box wall cast and per-range counts.

Both take and return tensors on one device, work on all envs at once with fixed shapes
(no host sync), and are what ``TorchCoverage(compile=True)`` hands to ``torch.compile``.
"""

from __future__ import annotations

import math

import torch

from cvm_bench.devices import host_reads_free

__all__ = ["slab_distances", "visible_counts"]


def slab_distances(px: torch.Tensor, py: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                   boxes: torch.Tensor, per_box: bool | None = None) -> torch.Tensor:
    """Distance along each ray to the nearest box it meets (inf: none).

    px, py: (N,) ray origins; cos, sin: (N, R) unit directions; boxes: (N, M, 4) [x0, y0, x1, y1]
    (NaN rows never hit). A ray starting inside a box has distance 0. -> (N, R), same device.
    per_box: one (N, R) pass per box slot, a running minimum that stays in cache (default on the
    CPU) instead of one (N, R, M) pass (fewer kernel launches: the default on accelerators).
    """
    tiny = 1e-12
    ic = 1.0 / torch.where(cos.abs() < tiny, torch.full_like(cos, tiny), cos)  # (N, R)
    is_ = 1.0 / torch.where(sin.abs() < tiny, torch.full_like(sin, tiny), sin)
    rel = boxes - torch.stack([px, py, px, py], -1)[:, None]  # (N, M, 4) box corners relative to the origin
    if per_box is None:  # the CPU: one pass per box once an (N, R, M) pass would leave the cache
        per_box = host_reads_free(px.device) and cos.numel() * boxes.shape[1] > 1 << 17
    if not per_box:
        rel, ic, is_ = rel[:, None], ic[..., None], is_[..., None]  # (N, 1, M, 4), (N, R, 1)
        return _slab(rel[..., 0] * ic, rel[..., 2] * ic, rel[..., 1] * is_, rel[..., 3] * is_).amin(-1)
    best = torch.full_like(ic, math.inf)
    for m in range(rel.shape[1]):  # box slots (<= ~30 walls per floor), not envs
        r = rel[:, m, :, None]  # (N, 4, 1)
        torch.minimum(best, _slab(r[:, 0] * ic, r[:, 2] * ic, r[:, 1] * is_, r[:, 3] * is_), out=best)
    return best


def visible_counts(dist: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, hit: torch.Tensor,
                    steps: int) -> torch.Tensor:
    """How many entries of each distance-sorted range dist[lo:hi] are <= ``hit`` (all (K,)): a binary
    search in every range at once, ``steps`` >= log2(longest range + 1) fixed iterations (no host sync)."""
    top = dist.numel() - 1
    first = lo
    for _ in range(steps):
        mid = (lo + hi) >> 1
        go = (mid < hi) & (dist.index_select(0, mid.clamp(max=top)) <= hit)
        lo = torch.where(go, mid + 1, lo)
        hi = torch.where(go, hi, mid)
    return lo - first


def _slab(tx0, tx1, ty0, ty1):
    """Entry distance (inf: miss) from the slab distances of a box's four sides; consumes its arguments."""
    near = torch.minimum(tx0, tx1)
    far = torch.maximum(tx0, tx1, out=tx0)
    torch.minimum(far, torch.maximum(ty0, ty1), out=far)
    torch.maximum(near, torch.minimum(ty0, ty1, out=ty0), out=near)
    near.clamp_(min=0.0)  # a ray starting inside a box meets it at 0
    return torch.where(near <= far, near, math.inf)  # NaN boxes compare False: never hit
