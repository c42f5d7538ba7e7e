"""A host-read probe for code meant to run on an accelerator, usable on the CPU (a test utility).

Inside ``with no_host_reads() as probe:`` the torch operations that read a tensor's values on the host (a
device sync on a GPU) are patched: ``Tensor.item``, ``tolist``, ``__bool__``, ``__int__``, ``__float__``,
``nonzero`` (method and function), ``cpu``, ``numpy``, ``torch.multinomial`` (its host-side check of the
probabilities), and ``torch.distributions`` argument validation. Each call made from cvm-bench's own code (the
caller's file is under ``cvm_bench/``; torch's internals are torch's business) is recorded with the calling
function; on exit the block fails, listing them, unless every caller is in ``allow`` (function names of
designated, once-per-iteration copies). On the CPU none of these are syncs, which is exactly why the probe is
needed: a GPU run would pay for each one per step.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass, field

import torch

PACKAGE = os.sep + "cvm_bench" + os.sep
_TENSOR_METHODS = ("item", "tolist", "__bool__", "__int__", "__float__", "nonzero", "cpu", "numpy")


@dataclass
class Probe:
    allow: tuple[str, ...] = ()
    scope: tuple[str, ...] = (PACKAGE,)
    reads: list[str] = field(default_factory=list)

    def hit(self, what: str, outside_torch: bool = False) -> None:
        frame = sys._getframe(2)  # the caller of the patched operation
        if outside_torch:  # the first caller that is not torch itself (a distribution built by our code)
            while frame is not None and os.sep + "torch" + os.sep in frame.f_code.co_filename:
                frame = frame.f_back
            if frame is None:
                return
        path = frame.f_code.co_filename
        if not any(s in path for s in self.scope) or frame.f_code.co_name in self.allow:
            return
        rel = path.split(PACKAGE, 1)[-1] if PACKAGE in path else os.path.basename(path)
        self.reads.append(f"{what} in {frame.f_code.co_name} ({rel}:{frame.f_lineno})")


@contextlib.contextmanager
def no_host_reads(allow: tuple[str, ...] = (), scope: tuple[str, ...] = (PACKAGE,)):
    probe = Probe(allow=allow, scope=scope)
    saved = {name: getattr(torch.Tensor, name) for name in _TENSOR_METHODS}
    saved_multinomial, saved_nonzero = torch.multinomial, torch.nonzero
    saved_dist_init = torch.distributions.Distribution.__init__

    def patch(name):
        orig = saved[name]

        def wrapper(self, *a, **k):
            probe.hit(f"Tensor.{name}")
            return orig(self, *a, **k)

        return wrapper

    def multinomial(*a, **k):
        probe.hit("torch.multinomial")
        return saved_multinomial(*a, **k)

    def nonzero(*a, **k):
        probe.hit("torch.nonzero")
        return saved_nonzero(*a, **k)

    def dist_init(self, *a, **k):
        saved_dist_init(self, *a, **k)
        if self._validate_args:  # its checks read the parameters' values on the host
            probe.hit("torch.distributions argument validation", outside_torch=True)

    try:
        for name in _TENSOR_METHODS:
            setattr(torch.Tensor, name, patch(name))
        torch.multinomial, torch.nonzero = multinomial, nonzero
        torch.distributions.Distribution.__init__ = dist_init
        yield probe
    finally:
        for name, fn in saved.items():
            setattr(torch.Tensor, name, fn)
        torch.multinomial, torch.nonzero = saved_multinomial, saved_nonzero
        torch.distributions.Distribution.__init__ = saved_dist_init
    if probe.reads:
        uniq = list(dict.fromkeys(probe.reads))
        raise AssertionError(f"{len(probe.reads)} host read(s) on the per-step path:\n  " + "\n  ".join(uniq))
