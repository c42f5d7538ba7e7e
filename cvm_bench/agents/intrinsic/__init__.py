"""Intrinsic rewards behind one interface: ``make(name, spec, **cfg)``."""

from cvm_bench.agents.intrinsic.base import IntrinsicReward, TrainedReward
from cvm_bench.agents.intrinsic.registry import check_name, describe, make, names, register
from cvm_bench.agents.types import EnvSpec

__all__ = ["EnvSpec", "IntrinsicReward", "TrainedReward", "check_name", "describe", "make", "names", "register"]
