"""The env API's bad arguments get named errors on every task family and both room-coverage backends (one check,
``cvm_bench.tasks.env_api``, for reset and set_state_dict; ``room_task.check_room_options`` for the room options):
wrongly typed ``reset`` arguments, a state dict of another layout, and an ``image_size`` that is not an int in
range, never an AttributeError or TypeError from deep inside ManiSkill, nor a silent cut."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import cvm_bench  # noqa: F401  (task ids)

ENVS = {
    "grasp (ManiSkill)": ("CVM-Grasp-v1", dict(camera_size=16)),
    "easy (ManiSkill)": ("CVM-RoomCoverage-Easy-v1", dict(image_size=16)),
    "hard (torch, 3 envs)": ("CVM-RoomCoverage-Hard-v1", dict(sim_backend="torch", num_envs=3, device="cpu")),
}


@pytest.fixture(scope="module", params=list(ENVS))
def env(request):
    task, kw = ENVS[request.param]
    e = gym.make(task, obs_mode="state", **kw).unwrapped
    e.reset(seed=0)
    yield e
    e.close()


@pytest.mark.parametrize("kwargs, match", [
    (dict(options="reconfigure"), r"options must be a dict .* got str"),
    (dict(options=[1]), r"options must be a dict .* got list"),
    (dict(seed="zero"), r"reset\(seed='zero'\): seed must be None, an int >= 0 or a list of num_envs="),
    (dict(seed=1.5), r"seed must be None, an int >= 0"),
    (dict(seed=-1), r"seed must be None, an int >= 0"),
    (dict(seed=[0, "a"]), r"a list of seeds must hold ints >= 0"),
    (dict(options={"env_idx": [99]}), r"env_idx must hold env indices in \[0, "),
    (dict(options={"env_idx": "all"}), r"env_idx must hold env indices"),
])
def test_bad_reset_arguments_are_named(env, kwargs, match):
    with pytest.raises(ValueError, match=match):
        env.reset(**kwargs)
    env.reset(seed=0)  # still usable


def _first_tensor_path(d, path=()):
    for k, v in d.items():
        if isinstance(v, dict):
            found = _first_tensor_path(v, (*path, k))
            if found:
                return found
        elif isinstance(v, torch.Tensor) and v.ndim >= 1 and not k.startswith("_traj"):
            return (*path, k)
    return None


def test_set_state_dict_of_another_layout_is_named(env):
    state = env.get_state_dict()
    env.set_state_dict(state)  # its own state goes back
    with pytest.raises(ValueError, match="set_state_dict: state must be a dict"):
        env.set_state_dict("not a state")
    with pytest.raises(ValueError, match=r"set_state_dict: state lacks"):
        env.set_state_dict({"bogus": torch.zeros(1)})
    path = _first_tensor_path(state)
    bad = state
    for k in path[:-1]:
        bad = bad[k]
    bad[path[-1]] = torch.zeros(7, 5)
    with pytest.raises(ValueError, match=rf"\[{path[-1]!r}\] has shape \(7, 5\), expected"):
        env.set_state_dict(state)


@pytest.mark.parametrize("backend", ["physx_cpu", "torch"])
@pytest.mark.parametrize("value, match", [
    (64.7, r"image_size must be an int in \[8, 1024\], got 64.7"),
    (200000, r"image_size must be an int in \[8, 1024\], got 200000"),
    ("64", r"image_size must be an int in \[8, 1024\], got '64'"),
    (4, r"image_size must be an int in \[8, 1024\], got 4"),
])
def test_image_size_must_be_an_int_in_range_on_both_backends(backend, value, match):
    with pytest.raises(ValueError, match=match):
        gym.make("CVM-RoomCoverage-Easy-v1", sim_backend=backend, image_size=value)


@pytest.mark.parametrize("backend", ["physx_cpu", "torch"])
def test_room_options_are_checked_alike(backend):
    for kw, match in ((dict(fov_deg=400), r"fov_deg must be a finite number in \(0, 360\], got 400"),
                      (dict(cell_size=float("nan")), "cell_size must be a finite number > 0"),
                      (dict(scan_rays=2.0), r"scan_rays must be an int in \[1, 4096\], got 2.0"),
                      (dict(depth_far=40.0), r"depth_far must be a finite number in \(0, 16.38\], got 40.0")):
        with pytest.raises(ValueError, match=match):
            gym.make("CVM-RoomCoverage-Easy-v1", sim_backend=backend, **kw)


@pytest.mark.parametrize("task", ["CVM-Grasp-v1", "CVM-RoomCoverage-Easy-v1"])
def test_reconfiguration_of_a_gpu_batch_is_refused_by_name(task):
    """num_envs > 1 is ManiSkill's GPU sim: refused at once, before any scene (or GPU) is touched."""
    with pytest.raises(ValueError, match=r"reconfiguration_freq=1 with num_envs=4 \(the GPU sim\) is not supported"):
        gym.make(task, num_envs=4, reconfiguration_freq=1, sim_backend="physx_cuda")
