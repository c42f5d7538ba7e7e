"""``cvm-bench solve``: the real entry point in a subprocess, one short episode, video + trajectories; bad input
in this process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py


def _run(*args, tmp_path):
    env = dict(os.environ, MS_SKIP_ASSET_DOWNLOAD_PROMPT="1", CVM_BENCH_CACHE=str(tmp_path / "cache"))
    return subprocess.run(
        [sys.executable, "-m", "cvm_bench", "solve", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )


def test_solve_json_video_trajectories(tmp_path):
    out = _run(
        "CVM-Grasp-v1", "--episodes", "1", "--seed", "3", "--json",
        "--video", str(tmp_path / "vid"), "--video-size", "64", "--save-trajectories", str(tmp_path / "traj"),
        tmp_path=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout)  # --json: one JSON object alone on stdout
    assert summary["task"] == "CVM-Grasp-v1" and summary["episodes"] == 1 and summary["seed"] == 3
    assert summary["success_rate"] == 1.0 and summary["successes"] == [True]
    assert "coverage" not in summary and summary["seconds"] > 0
    assert list((tmp_path / "vid").glob("*.mp4"))
    meta = json.loads((tmp_path / "traj" / "CVM-Grasp-v1_solver.json").read_text())
    episode = meta["episodes"][0]
    assert episode["episode_seed"] == 3 and episode["success"]
    with h5py.File(tmp_path / "traj" / "CVM-Grasp-v1_solver.h5") as f:
        actions = f["traj_0"]["actions"][:]
        assert actions.shape == (episode["elapsed_steps"], 16)  # both arms, flattened
        assert f["traj_0"]["success"][-1]


def test_solve_bad_input(capsys):
    from cvm_bench.commands import main

    assert main(["solve", "CVM-NoSuchTask-v1", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'CVM-NoSuchTask-v1'" in err and "CVM-Grasp-v1" in err and len(err.strip().splitlines()) == 1
    assert main(["solve", "CVM-Grasp-v1", "--episodes", "0"]) == 2
    assert "--episodes must be an int >= 1, got 0" in capsys.readouterr().err
    assert main(["solve", "CVM-Grasp-v1", "--action-noise", "1.5"]) == 2
    assert "--action-noise must be a number in [0, 1], got 1.5" in capsys.readouterr().err


def test_solve_noise_is_collects_noise():
    """Episode k of ``solve --seed S --action-noise L`` executes the draws of episode k of ``collect --seed S
    --action-noise L``: one noise function and one generator per (seed, episode)."""
    import gymnasium as gym
    import numpy as np

    from cvm_bench.offline.datasets import NoisyActions, noise_rng, perturb_action

    class Env:  # records what it executes
        single_action_space = gym.spaces.Box(-2.0, 2.0, (3,), dtype=np.float32)
        unwrapped = None

        def __init__(self):
            self.executed = []

        def reset(self, **kw):
            return np.zeros(3, np.float32), {}

        def step(self, a):
            self.executed.append(np.array(a))
            return np.zeros(3, np.float32), 0.0, False, False, {}

    env = Env()
    env.unwrapped = env
    noisy = NoisyActions(env, 0.1, seed=7)
    for _ in range(2):  # episodes 0 and 1
        noisy.reset()
        for _ in range(4):
            noisy.step(np.full(3, 0.5, np.float32))
    solve_draws = np.stack(env.executed)
    assert not np.allclose(solve_draws, 0.5)  # perturbed, within the Box
    assert (np.abs(solve_draws) <= 2.0).all()
    for k in range(2):  # what collect's recorder executes in its episode k (same function, same generator)
        rng = noise_rng(7, k)
        expected = [perturb_action(np.full(3, 0.5, np.float32), env.single_action_space, 0.1, rng)[1]
                    for _ in range(4)]
        assert np.array_equal(np.stack(expected), solve_draws[4 * k:4 * k + 4])
