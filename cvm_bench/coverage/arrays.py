"""numpy <-> torch at the boundary of the host (numpy/open3d) coverage reference.

The reference implementation computes in numpy on the host; callers may hand it torch
tensors (any device) and get torch tensors back on that device. These two helpers are
that conversion, shared by :mod:`fog` and :mod:`raycast`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["like_input", "to_numpy"]


def to_numpy(a, dtype=None) -> np.ndarray:
    """numpy view/copy of an array-like or torch tensor (a host copy for GPU tensors)."""
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def like_input(out: np.ndarray, ref):
    """``out`` as a torch tensor on ref's device when ref is a torch tensor, else ``out`` itself."""
    if hasattr(ref, "detach"):
        import torch

        return torch.from_numpy(np.ascontiguousarray(out)).to(ref.device)
    return out
