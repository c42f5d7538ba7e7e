"""VecEnv on real ManiSkill envs: dict observations, final observations at episode ends, records."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from cvm_bench.agents.envs import (
    ManiSkillBatchVecEnv,
    VecEnv,
    build_vec_env,
    check_task,
    resolve_sim_backend,
    to_obs_dict,
)
from cvm_bench.agents.networks import ActorCritic
from cvm_bench.agents.types import EnvSpec
from cvm_bench.metrics import SUCCESS_METRICS

# PushCube-v1 state: qpos (9), qvel (9), tcp pose (7), goal position (3), cube pose (7). With zero
# actions the cube does not move and the goal is fixed within an episode: both change only on reset.
SCENE = slice(25, 35)


def _run_to_truncation(env: VecEnv, steps: int):
    obs = env.reset()
    n = env.num_envs
    out = []
    for _ in range(steps):
        res = env.step(torch.zeros(n, *env.action_shape))
        out.append((obs, res))
        obs = res.obs
    return out


@pytest.mark.parametrize("vector, num_envs", [("auto", 1), ("sync", 2)])
def test_final_observation_at_truncation(vector, num_envs):
    env = build_vec_env("PushCube-v1", num_envs=num_envs, vector=vector, env_kwargs={"max_episode_steps": 5})
    assert env.kind == ("maniskill" if num_envs == 1 else "sync")
    steps = _run_to_truncation(env, 7)
    assert set(env.spec.obs_shapes) == {"state"} and env.spec.num_actions is None and env.spec.action_shape == (8,)
    env.close()
    for t, (obs, res) in enumerate(steps):
        done = res.terminated | res.truncated
        assert done.tolist() == [t == 4] * num_envs, t  # the 5-step time limit, nothing else
        assert res.reward.shape == (num_envs,) and res.info["success"].shape == (num_envs,)
        # the transition's s_{t+1} shows the same goal and cube as s_t, also at the cut
        torch.testing.assert_close(res.final_obs["state"][:, SCENE], obs["state"][:, SCENE], atol=1e-3, rtol=0)
        if t == 4:
            assert res.truncated.all() and not res.terminated.any()
            # the reset moved cube and goal: the observation to act on is a new episode's first one
            assert (res.obs["state"][:, SCENE] - res.final_obs["state"][:, SCENE]).abs().amax(dim=1).min() > 0.01
        else:
            assert torch.equal(res.final_obs["state"], res.obs["state"])


def test_room_coverage_discrete_actions_coverage_and_records():
    env = build_vec_env("CVM-RoomCoverage-Easy-v1", num_envs=1, env_kwargs={"max_episode_steps": 6})
    obs = env.reset()
    assert env.discrete and env.spec.num_actions == 7 and env.spec.action_shape == ()
    assert obs["state"].dtype == torch.float32 and env.has_episode_records
    covs = []
    for _ in range(6):
        res = env.step(torch.tensor([1]))  # forward
        covs.append(float(res.info["coverage"][0]))
    env.close()
    assert res.truncated.all() and covs == sorted(covs) and covs[-1] > 0
    recs = env.episode_records()
    assert len(recs) == 1 and recs[0]["coverage"] == pytest.approx(covs[-1], abs=1e-6)
    assert len(recs[0]["trajectory"]) == 7


def test_unknown_task_names_valid_ones():
    with pytest.raises(ValueError, match=r"unknown task 'PickCub-v1'\. Did you mean 'PickCube-v1'.*CVM-RoomCoverage-Easy-v1"):
        check_task("PickCub-v1")


@pytest.mark.parametrize("bad", [{"reward_mode": "bogus"}, {"control_mode": "bogus"}])
def test_bad_mode_in_env_kwargs_is_a_named_error(bad):
    # ManiSkill raises NotImplementedError / AssertionError for these; the VecEnv boundary names them
    key, value = next(iter(bad.items()))
    with pytest.raises(ValueError, match=f"CVM-RoomCoverage-Easy-v1.*{key}.*{value}"):
        build_vec_env("CVM-RoomCoverage-Easy-v1", num_envs=1, env_kwargs={"layout_seed": 0, **bad})


def test_obs_dict_conversion_and_image_networks():
    assert set(to_obs_dict(torch.zeros(3, 5), torch.device("cpu"))) == {"state"}
    flat = to_obs_dict({"agent": {"qpos": torch.zeros(3, 2)}, "extra": {"goal": torch.zeros(3, 3)}}, torch.device("cpu"))
    assert flat["state"].shape == (3, 5)
    spec = EnvSpec(obs_shapes={"state": (7,), "rgb": (64, 64, 6), "depth": (64, 64, 2)}, action_shape=(4,),
                   num_actions=None, num_envs=3)
    net = ActorCritic(spec, hidden_dim=32, hidden_layers=1, latent_dim=5, num_values=2)
    obs = {"state": torch.randn(3, 7), "rgb": torch.randint(0, 255, (3, 64, 64, 6), dtype=torch.uint8),
           "depth": torch.randint(0, 3000, (3, 64, 64, 2), dtype=torch.int16)}
    z = torch.randn(3, 5)
    a, logp, v = net.act(obs, z)
    assert a.shape == (3, 4) and logp.shape == (3,) and v.shape == (3, 2)
    logp2, ent, v2 = net.score_actions(obs, a, z)
    torch.testing.assert_close(logp2, logp)
    with pytest.raises(ValueError, match="latent z of width 5"):
        net.act(obs, None)


def test_multi_agent_dict_actions_are_flattened():
    env = build_vec_env("TwoRobotPickCube-v1", num_envs=1)
    obs = env.reset()
    assert env.action_shape == (16,) and env.spec.action_dim == 16  # two Pandas x 8
    res = env.step(torch.zeros(1, 16))
    env.close()
    assert res.reward.shape == (1,) and obs["state"].shape == res.obs["state"].shape


def test_rgb_observations_are_flattened_to_dict_and_feed_the_cnn():
    env = build_vec_env("PushCube-v1", num_envs=1, obs_mode="rgbd")
    obs = env.reset()
    res = env.step(torch.zeros(1, 8))
    env.close()
    assert set(obs) == {"state", "rgb", "depth"}
    h, w = env.spec.obs_shapes["rgb"][:2]
    assert env.spec.obs_shapes["rgb"] == (h, w, 3) and env.spec.obs_shapes["depth"] == (h, w, 1)
    assert obs["rgb"].dtype == torch.uint8 and res.obs["rgb"].shape == (1, h, w, 3)
    assert obs["rgb"].float().std() > 0  # a real rendered image, not zeros
    net = ActorCritic(env.spec, hidden_dim=32, hidden_layers=1)
    a, _, v = net.act(res.obs)
    assert a.shape == (1, 8) and v.shape == (1, 1)


_WORKER_SCRIPT = """
import json, sys, time, torch
from cvm_bench.agents.envs import build_vec_env
if __name__ == "__main__":
    env = build_vec_env("PushCube-v1", num_envs=2, vector="async", env_kwargs={"max_episode_steps": 10**6})
    env.reset()
    print(json.dumps(env.worker_pids()), flush=True)
    # keep the workers busy for minutes: a resume replaying a long episode (an idle worker would
    # also notice the closed pipe; a busy one only learns of its parent's death from the kernel)
    state = env.state_dict()
    state["actions"] = [torch.zeros(200_000, 8)] * 2
    env.load_state_dict(state)
"""


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (a reaped or exited worker is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_async_workers_die_with_a_sigkilled_trainer(tmp_path):
    script = tmp_path / "trainer.py"
    script.write_text(_WORKER_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        pids = json.loads(proc.stdout.readline())
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        time.sleep(1.0)  # the replay is running in the workers
        assert proc.poll() is None
    finally:
        proc.kill()  # SIGKILL: no atexit, no close(); only the kernel can stop the workers now
        proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = [p for p in pids if _alive(p)]
    for p in survivors:  # do not leave them replaying for minutes after a failure
        os.kill(p, signal.SIGKILL)
    assert not survivors, f"workers {survivors} outlived their trainer"


def test_kinds_are_subclasses_picked_by_the_factory():
    with pytest.raises(TypeError, match="abstract"):
        VecEnv("PushCube-v1")  # the contract alone builds nothing
    assert resolve_sim_backend("torch") == "torch" and resolve_sim_backend("gpu") == "physx_cuda"
    with pytest.raises(ValueError, match="unknown sim_backend 'tpu'; valid values: auto, cpu, .*torch"):
        resolve_sim_backend("tpu")
    env = build_vec_env("PushCube-v1", num_envs=1, env_kwargs={"max_episode_steps": 5}, sim_backend="cpu")
    try:
        assert isinstance(env, ManiSkillBatchVecEnv) and env.kind == "maniskill"
        assert env.metrics == SUCCESS_METRICS  # a ManiSkill built-in declares none: success
        env.reset()
        res = env.step(torch.zeros(1, 8))
        assert set(res.info) == {"success"} and res.info["success"].dtype == torch.bool
        assert env.state_dict()["kind"] == "maniskill"
    finally:
        env.close()


_TORCH_DISPATCH = """
import sys, types
import cvm_bench.agents

class TorchVecEnv:  # stands in for cvm_bench.agents.vec_torch (another module's job)
    def __init__(self, **kwargs):
        self.kwargs = kwargs

fake = types.ModuleType("cvm_bench.agents.vec_torch")
fake.TorchVecEnv = TorchVecEnv
sys.modules["cvm_bench.agents.vec_torch"] = fake
if hasattr(cvm_bench.agents, "vec_torch"):
    delattr(cvm_bench.agents, "vec_torch")
from cvm_bench.agents.config import TrainConfig  # sim_backend="torch" is valid
from cvm_bench.agents.envs import make_vec_env

cfg = TrainConfig(task="CVM-RoomCoverage-Easy-v1", num_envs=3, sim_backend="torch", env_kwargs={"layout_seed": 1},
                  eval_env_kwargs={"max_episode_steps": 9}, seed=4)
env = make_vec_env(cfg, purpose="eval")
print(sorted(env.kwargs.items()), [m for m in ("mani_skill", "sapien") if m in sys.modules])
"""


def test_the_torch_backend_dispatches_to_vec_torch_without_maniskill():
    out = subprocess.run([sys.executable, "-c", _TORCH_DISPATCH], capture_output=True, text=True, check=True).stdout
    assert out.strip() == (
        "[('device', 'auto'), ('env_kwargs', {'layout_seed': 1, 'max_episode_steps': 9}), ('ignore_terminations', True), "
        "('num_envs', 3), ('obs_mode', 'state'), ('purpose', 'eval'), ('seed', 4), "
        "('task', 'CVM-RoomCoverage-Easy-v1'), ('vector', 'auto')] []")
