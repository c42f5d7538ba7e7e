"""Deprecated alias of :mod:`cvm_bench.training`, where the run loop lives now (above both trainers, so
that ``agents`` never imports ``offline``). Old callers keep working, with a DeprecationWarning;
``tests/test_architecture.py`` exempts this one module from the package table. Import
``cvm_bench.training`` instead; this module goes once nothing imports it."""

from __future__ import annotations

import warnings

from cvm_bench.training import (
    checkpoint_paths,
    final_record,
    load_checkpoint,
    run_metadata,
    save_checkpoint,
    train,
)

__all__ = ["checkpoint_paths", "final_record", "load_checkpoint", "run_metadata", "save_checkpoint", "train"]

warnings.warn("cvm_bench.agents.rundir is deprecated: import cvm_bench.training", DeprecationWarning, stacklevel=2)
