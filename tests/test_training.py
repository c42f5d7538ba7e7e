"""The seam between the run loop and the trainers, and the one configuration hash.

No env is built here: the protocol is checked on the two trainer classes, the hash and the
bookkeeping fields on configs (the run loop itself is tests/agents/test_rundir.py's,
test_determinism.py's and tests/offline/test_offline_train.py's).
"""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from cvm_bench.agents.config import NOT_HASHED, RUN_METADATA, TrainConfig, canonical_hash
from cvm_bench.agents.ppo import PPOTrainer
from cvm_bench.offline.train import OfflineTrainer
from cvm_bench.suites import results
from cvm_bench.suites.suite import load_suite, run_config_hash, same_run_request
from cvm_bench.training import Trainer, check_config, check_method, run_metadata

FIELDS = set(TrainConfig.field_names())


# --- the Trainer protocol ----------------------------------------------------------------------
def _protocol_members() -> dict[str, object]:
    """The protocol's methods and properties (its data attributes are instance attributes)."""
    return {k: v for k, v in vars(Trainer).items()
            if not k.startswith("_") and (callable(v) or isinstance(v, property))}


@pytest.mark.parametrize("cls", [PPOTrainer, OfflineTrainer])
def test_both_trainers_have_every_member_of_the_protocol(cls):
    members = _protocol_members()
    assert {"iterate", "actor", "state_dict", "load_state_dict", "close", "max_episode_steps",
            "episode_metrics"} <= set(members)
    for name, member in members.items():
        own = inspect.getattr_static(cls, name, None)
        assert own is not None, f"{cls.__name__} lacks Trainer.{name}"
        assert isinstance(own, property) == isinstance(member, property), f"{cls.__name__}.{name}: property or not"
        if callable(member):
            want = list(inspect.signature(member).parameters)
            assert list(inspect.signature(own).parameters) == want, f"{cls.__name__}.{name} takes other arguments"
    # the counters the loop reads are set by both constructors
    for attr in ("cfg", "iteration", "env_steps", "time_s", "train_time_s"):
        for c in (PPOTrainer, OfflineTrainer):
            assert f"self.{attr} =" in inspect.getsource(c.__init__), (c.__name__, attr)


def test_no_bonus_is_named_by_regime():
    assert check_method("ppo") == "ppo" and check_method("sac+bc", "offline") == "sac+bc"
    assert check_method("ppo", "offline") == "ppo"  # the alias keeps working offline
    with pytest.raises(ValueError, match="'sac\\+bc' is the offline regime's plain learner.*online, plain PPO is 'ppo'"):
        check_method("sac+bc")
    with pytest.raises(ValueError, match="unknown method 'sacbc'"):
        check_method("sacbc", "offline")
    from cvm_bench.agents.intrinsic import make, names, registry

    assert "sac+bc" not in names() and "sac+bc" in names(aliases=True)
    assert registry.canonical("sac+bc") == registry.NO_BONUS == "ppo"
    assert registry.method_class("sac+bc") is registry.method_class("ppo")
    from cvm_bench.agents.types import EnvSpec

    assert make("sac+bc", EnvSpec({"state": (3,)}, (2,), None, 1)).name == "sac+bc"


# --- one hash, one list of fields that change no number ----------------------------------------
def test_not_hashed_is_the_bookkeeping_list_without_stale_names():
    assert set(NOT_HASHED) <= FIELDS
    assert results.BOOKKEEPING_FIELDS == {"seed", *NOT_HASHED, *RUN_METADATA}
    assert set(run_metadata()) == set(RUN_METADATA)  # what config.json holds beside the fields
    stale = results.BOOKKEEPING_FIELDS - FIELDS - set(RUN_METADATA)
    assert not stale, f"bookkeeping names that are no TrainConfig field nor run metadata: {sorted(stale)}"


def test_the_hash_leaves_out_exactly_not_hashed():
    cfg = TrainConfig.for_task("PushCube-v1", seed=3)
    assert cfg.config_hash() == canonical_hash({k: v for k, v in cfg.to_dict().items() if k not in NOT_HASHED})
    other = {"checkpoint_every": 7, "keep_checkpoints": 5, "tensorboard": not cfg.tensorboard}
    assert set(other) == set(NOT_HASHED)
    for k, v in other.items():
        changed = dataclasses.replace(cfg, **{k: v})
        assert changed.config_hash() == cfg.config_hash() and cfg.differences(changed.to_dict()) == [], k
    for k, v in {"seed": 4, "gamma": 0.5, "vector": "sync", "torch_threads": 2, "eval_episodes": 3}.items():
        changed = dataclasses.replace(cfg, **{k: v})
        assert changed.config_hash() != cfg.config_hash() and cfg.differences(changed.to_dict()) == [k], k


def test_a_suite_run_records_the_trainers_hash():
    for name in ("quick", "offline-quick"):
        for spec in load_suite(name).runs():
            want = TrainConfig.from_dict(spec.config).config_hash()
            assert spec.config_hash == run_config_hash(spec.config) == want, spec.run_id
    old = {"config_hash": "0123456789abcdef", "config": {"task": "A-v1", "seed": 0}}  # a suite hash of older code
    assert same_run_request(old, {"config_hash": "fedcba9876543210", "config": {"task": "A-v1", "seed": 0}})
    assert not same_run_request(old, {"config_hash": "fedcba9876543210", "config": {"task": "A-v1", "seed": 1}})


def test_the_one_configuration_check():
    cfg = TrainConfig.for_task("PushCube-v1", seed=3)
    check_config(cfg, cfg.config_hash(), None, "x")
    # a hash of older code (NOT_HASHED changed since) with the same fields: the same configuration
    check_config(cfg, "0" * 16, {**cfg.to_dict(), "checkpoint_every": 9}, "x")
    with pytest.raises(ValueError, match=r"^run x holds a different configuration \(fields differ: gamma, seed\)$"):
        check_config(cfg, "0" * 16, {**cfg.to_dict(), "gamma": 0.1, "seed": 1}, "run x holds")
    with pytest.raises(ValueError, match=r"^x a different configuration$"):
        check_config(cfg, "0" * 16, None, "x")


def test_a_suite_naming_sac_bc_online_is_refused_at_validation():
    from cvm_bench.suites.suite import SuiteError, parse_suite

    text = 'name = "x"\ntasks = ["PushCube-v1"]\nmethods = ["ppo", "sac+bc"]\nseeds = [0]\nsteps = 100\n'
    with pytest.raises(SuiteError, match=r"x.toml: methods entry 'sac\+bc' \(run PushCube-v1__sac\+bc__s0\): "
                                         r"method 'sac\+bc' is the offline regime's plain learner"):
        parse_suite(text, source="x.toml").validate()
