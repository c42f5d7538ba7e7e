"""Methods that a test module registers exist only while that module's tests run (tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

from cvm_bench.agents.intrinsic import registry

CONFTEST = Path(__file__).resolve().parents[1] / "conftest.py"

REGISTERS = '''
import torch
from cvm_bench.agents.intrinsic.base import IntrinsicReward
from cvm_bench.agents.intrinsic.registry import names, register


@register("test-cleanup-probe")
class Probe(IntrinsicReward):
    latent_dim = None

    def compute(self, batch):
        return torch.zeros(batch.rewards.shape)


def test_own_method_is_registered():
    assert "test-cleanup-probe" in names()
'''

LATER = '''
from cvm_bench.agents.intrinsic.registry import names


def test_other_modules_do_not_see_it():
    assert "test-cleanup-probe" not in names()
'''


def test_a_test_modules_methods_are_gone_outside_it_and_after_the_session(pytester):
    pytester.makeconftest(CONFTEST.read_text())
    # collected first, tested first and last: before and after the registering module
    pytester.makepyfile(test_a_before=LATER, test_b_registers=REGISTERS, test_c_after=LATER)
    registry.names()  # every real method imported now: the inner session imports none (pytester unloads them)
    before = dict(registry._REGISTRY)
    result = pytester.runpytest_inprocess("-p", "no:cacheprovider", "-p", "no:xdist", "-q")
    result.assert_outcomes(passed=3)
    assert registry._REGISTRY == before  # the registry is unchanged after the session


def test_no_test_method_is_left_in_this_sessions_registry():
    """tests/agents/test_ppo.py registers test-probe and test-float-update when it is collected."""
    leftover = [n for n in registry.names() if not registry.method_class(n).__module__.startswith("cvm_bench.")]
    assert leftover == []
