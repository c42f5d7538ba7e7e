"""Whether reading a tensor's values on the host is free: the one switch between the CPU paths and the accelerator
paths of the batched code (room-coverage simulator, coverage, actions, bonus, sampling).

On the CPU a host read costs nothing, so the code there takes shortcuts that read values (exact cell
enumeration, index lists, early exits, value checks that raise). On any other device each read is a device sync
per step, so the code takes branch-free masked paths instead. ``with emulate_accelerator():`` makes the CPU take
the accelerator paths (objects built and calls made inside the block): how the host-read probe of the tests
checks, on a machine without a GPU, that the GPU path never reads the host.
"""

from __future__ import annotations

import contextlib
import os

import torch

AUTO_ENV = "CVM_BENCH_AUTO_DEVICE"
"""``CVM_BENCH_AUTO_DEVICE=cpu``: ``"auto"`` (sim_backend, device) means the CPU even where CUDA is present (the
test suite pins its unmarked tests so: their assertions hold on the CPU sim)."""

_emulating = 0


def auto_uses_cuda() -> bool:
    """What ``"auto"`` resolves to: CUDA when torch sees a device, unless ``CVM_BENCH_AUTO_DEVICE=cpu``."""
    return torch.cuda.is_available() and os.environ.get(AUTO_ENV, "").strip().lower() != "cpu"


def host_reads_free(device) -> bool:
    """True on the CPU (outside :func:`emulate_accelerator`): reading values there costs no device sync."""
    return torch.device(device).type == "cpu" and not _emulating


@contextlib.contextmanager
def emulate_accelerator():
    """Inside the block, CPU tensors take the accelerator paths (no host reads, masked updates, no C kernels)."""
    global _emulating
    _emulating += 1
    try:
        yield
    finally:
        _emulating -= 1
