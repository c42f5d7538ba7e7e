"""The accelerator path reads nothing on the host per step, checked on the CPU: ``emulate_accelerator`` makes the
CPU take the GPU code paths (``cvm_bench/devices.py``) and the host-read probe (``tests/host_reads.py``) fails on
any ``item``/``tolist``/``bool``/``nonzero``/``cpu``/``numpy``/``multinomial``/distribution validation made by
cvm-bench's code: over one training iteration of every method (the metrics row's one designed copy aside), the
torch simulator's step in every observation mode, the ManiSkill rover's step in depth mode, the evaluation loop
and the coverage update."""

from __future__ import annotations

import pytest
import torch
from host_reads import no_host_reads

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.intrinsic import registry
from cvm_bench.devices import emulate_accelerator, host_reads_free

EASY = "CVM-RoomCoverage-Easy-v1"
BASE = dict(task=EASY, sim_backend="torch", device="cpu", num_envs=2, num_steps=6, total_steps=2 * 6 * 4, hidden_dim=32,
            update_epochs=2,
            obs_mode="egocentric", env_kwargs={"max_episode_steps": 12, "layout_seed": 0}, tensorboard=False)


def _planted(x):
    return x.sum().item(), bool(x.any()), x.tolist(), torch.multinomial(torch.ones(3), 1)


def test_the_probe_catches_every_kind_of_read_and_honours_allow():
    x = torch.ones(3)
    with pytest.raises(AssertionError) as e:
        with no_host_reads(scope=("test_host_reads",)):
            _planted(x)
            torch.distributions.Categorical(logits=torch.zeros(3), validate_args=True)
    msg = str(e.value)
    for what in ("Tensor.item", "Tensor.__bool__", "Tensor.tolist", "torch.multinomial",
                 "torch.distributions argument validation"):
        assert what in msg, msg
    with no_host_reads(scope=("test_host_reads",), allow=("_planted",)):
        _planted(x)  # an allowed function's reads pass
    assert host_reads_free("cpu")
    with emulate_accelerator():
        assert not host_reads_free("cpu")
    assert host_reads_free("cpu")


MAIN = ("ppo", "cvm", "rnd", "e3b", "apt-pm")  # one of each kind in `make test`; every other method in test-slow


@pytest.mark.parametrize("method", [m if m in MAIN else pytest.param(m, marks=pytest.mark.slow)
                                    for m in registry.names()])
def test_a_training_iteration_reads_no_host(method):
    from cvm_bench.agents.ppo import PPOTrainer

    with emulate_accelerator():
        from cvm_bench.agents.config import _init_parameters

        # the policy-mixture buffers: Table 8's 1e5 rows would only cost allocation here
        small = {"buffer_capacity": 64} if "buffer_capacity" in _init_parameters(registry.method_class(method))[0] else {}
        trainer = PPOTrainer(TrainConfig(method=method, method_kwargs=small, **BASE))
        try:
            trainer.iterate()  # the first iteration captures probes and buffers
            trainer._metrics_row = lambda *a, **k: {}  # the iteration's one designed device-to-host copy
            # PPO's target-KL early stop reads approx_kl once per epoch (as CleanRL and ManiSkill do), and the
            # rollout store reads its packed count once or twice per rollout (RolloutStore reads: below): allowed
            with no_host_reads(allow=("_reserve", "update") if trainer.cfg.target_kl is not None else ("_reserve",)):
                trainer.iterate()
        finally:
            trainer.close()


def test_without_target_kl_the_update_reads_nothing_either():
    from cvm_bench.agents.ppo import PPOTrainer

    with emulate_accelerator():
        trainer = PPOTrainer(TrainConfig(method="cvm", target_kl=None, **BASE))
        try:
            trainer.iterate()
            trainer._metrics_row = lambda *a, **k: {}
            with no_host_reads(allow=("_reserve",)):
                trainer.iterate()
        finally:
            trainer.close()


@pytest.mark.parametrize("obs_mode", ["state", "egocentric", "depth", "rgb"])
def test_the_simulator_step_and_its_auto_resets_read_no_host(obs_mode):
    import gymnasium as gym

    import cvm_bench  # noqa: F401

    with emulate_accelerator():
        env = gym.make(EASY, num_envs=5, sim_backend="torch", device="cpu", obs_mode=obs_mode, image_size=16,
                       max_episode_steps=6, layout_seed=0, reward_mode="dense").unwrapped
        env.reset(seed=0)
        gen = torch.Generator().manual_seed(0)
        with no_host_reads():
            for _ in range(14):  # two auto-resets of every env
                env.step(torch.randint(0, 7, (5,), generator=gen))
        env.close()


@pytest.mark.parametrize("task", [EASY, "CVM-RoomCoverage-Hard-v1"])  # the column scheme; the per-pixel cast
def test_the_maniskill_rover_depth_step_reads_no_host(task):
    """The ManiSkill env (CPU sim, on the GPU sim's path): its step in depth obs mode, the depth image and the
    scan (the torch camera and the torch coverage) included, reads nothing in cvm-bench's code."""
    import gymnasium as gym

    import cvm_bench  # noqa: F401

    with emulate_accelerator():
        env = gym.make(task, num_envs=1, sim_backend="cpu", obs_mode="depth", image_size=16, layout_seed=3,
                       max_episode_steps=50).unwrapped
        try:
            env.reset(seed=0)
            assert env._depth_camera is not None and env.coverage_map.device is not None  # the device paths
            with no_host_reads():
                for a in (1, 3, 1, 5):
                    obs, *_ = env.step(torch.tensor([a]))
            assert obs["sensor_data"]["rover_camera"]["depth"].dtype == torch.int16
        finally:
            env.close()


def test_the_evaluation_loop_reads_only_its_chunked_check():
    from cvm_bench.agents.evaluation import Evaluator

    cfg = TrainConfig(method="ppo", **BASE)
    with emulate_accelerator():
        ev = Evaluator(cfg)
        try:
            ev.play(None, 4, uniform_random=True)  # builds the envs
            # allowed, none per step: _play's check per chunk of steps; the envs' reset, once per evaluation; the
            # room-coverage episode records, copied when episodes end (once per round here: a fixed horizon);
            # the results' one copy at the end (a dict comprehension)
            with no_host_reads(allow=("_play", "reset", "last_episode_records", "<dictcomp>")):
                ev.play(None, 4, uniform_random=True)
        finally:
            ev.close()


def test_the_coverage_update_reads_no_host():
    from cvm_bench.coverage.floorplan import FloorPlan
    from cvm_bench.coverage.fog_torch import TorchCoverage

    plans = [FloorPlan.generate("1F6R-easy", s) for s in range(3)]
    with emulate_accelerator():
        cov = TorchCoverage(plans)
        assert cov.dense and cov._native is None  # the accelerator path
        gen = torch.Generator().manual_seed(1)
        x, y = 3 + 4 * torch.rand(3, generator=gen), 3 + 4 * torch.rand(3, generator=gen)
        with no_host_reads():
            for k in range(5):
                cov.reveal(x + 0.1 * k, y, torch.full((3,), 0.3 * k))
                _ = cov.fraction  # the metric, computed on the device
    assert 0 < float(cov.fraction.min()) and float(cov.fraction.max()) < 1


def test_auto_means_the_cpu_in_unmarked_tests(monkeypatch):
    """tests/conftest.py pins "auto" to the CPU for every test not marked gpu (on a CUDA machine too)."""
    import os

    from cvm_bench.agents.envs import resolve_sim_backend
    from cvm_bench.devices import AUTO_ENV, auto_uses_cuda
    from cvm_bench.sim.room_env import resolve_device

    assert os.environ.get(AUTO_ENV) == "cpu" and not auto_uses_cuda()
    assert resolve_sim_backend("auto") == "cpu" and resolve_device("auto").type == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # as on a GPU machine
    assert resolve_sim_backend("auto") == "cpu"
    monkeypatch.delenv(AUTO_ENV)
    assert resolve_sim_backend("auto") == "physx_cuda"  # what a user on that machine gets
