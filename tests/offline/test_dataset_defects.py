"""Every dataset defect, driven through the one loader that catches the class: a damaged, incomplete or
mismatched dataset gets a ``CorruptFileError`` naming the file and what is wrong (exit 1 on the command
line, one line), never a traceback or a silent wrong run."""

import json
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from cvm_bench.errors import CorruptFileError
from cvm_bench.offline import data as offline_data
from cvm_bench.offline.datasets import collect


def _h5(d, fn):
    with h5py.File(d / "trajectories.h5", "a") as f:
        fn(f)


def _json(d, name, fn):
    p = d / name
    p.write_text(json.dumps(fn(json.loads(p.read_text()))))


def _drop(f, key):
    del f[key]


def _short_obs(f):
    obs = f["traj_1/obs/state"][:]
    del f["traj_1/obs/state"]
    f["traj_1/obs/state"] = obs[:-2]


def _bad_actions(f):
    a = f["traj_0/actions"][:]
    del f["traj_0/actions"]
    f["traj_0/actions"] = a[:, :3]


def _nan_obs(f):
    obs = f["traj_2/obs/state"][:]
    obs[3, 0] = np.nan
    f["traj_2/obs/state"][...] = obs


def _truncate(d):
    p = d / "trajectories.h5"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])


DEFECTS = {
    # name: (change the copy, the file the error names, what it says)
    "trajectory listed but missing from the h5": (lambda d: _h5(d, lambda f: _drop(f, "traj_3")),
                                                   "trajectories.h5", "no group traj_3"),
    "a missing array": (lambda d: _h5(d, lambda f: _drop(f, "traj_2/rewards")), "trajectories.h5",
                        "traj_2 has no 'rewards'"),
    "fewer observation rows than actions + 1": (lambda d: _h5(d, _short_obs), "trajectories.h5",
                                                "traj_1/obs/state has .* rows, expected"),
    "actions of another shape": (lambda d: _h5(d, _bad_actions), "trajectories.h5", r"actions have shape \(\d+, 3\), expected \(T, \d+\)"),
    "a NaN observation": (lambda d: _h5(d, _nan_obs), "trajectories.h5", "traj_2/obs/state holds non-finite"),
    "truncated h5": (_truncate, "trajectories.h5", "not a readable HDF5 file"),
    "garbage h5": (lambda d: (d / "trajectories.h5").write_bytes(b"\x00garbage" * 100), "trajectories.h5",
                   "not a readable HDF5 file"),
    "corrupt trajectories.json": (lambda d: (d / "trajectories.json").write_text('{"episodes": [1,'),
                                  "trajectories.json", "not valid JSON"),
    "corrupt card.json": (lambda d: (d / "card.json").write_text("{oops"), "card.json", "not valid JSON"),
    "card.json not an object": (lambda d: (d / "card.json").write_text("[1, 2]"), "card.json",
                                "holds a JSON list"),
    "card without a field": (lambda d: _json(d, "card.json", lambda c: {k: v for k, v in c.items() if k != "obs_mode"}),
                             "card.json", "no 'obs_mode' field"),
    "an empty episode list": (lambda d: _json(d, "trajectories.json", lambda m: {**m, "episodes": []}),
                              "trajectories.json", "lists no episodes"),
    "fewer episodes than the card": (lambda d: _json(d, "trajectories.json",
                                                     lambda m: {**m, "episodes": m["episodes"][:-1]}),
                                     "trajectories.json", "lists 7 episodes but card.json says 8"),
    "transitions the card does not count": (lambda d: _json(d, "card.json",
                                                            lambda c: {**c, "transitions": c["transitions"] + 1}),
                                            "card.json", "transitions but trajectories.h5 holds"),
    "elapsed_steps at odds with the h5": (lambda d: _json(d, "trajectories.json", lambda m: {
        **m, "episodes": [{**m["episodes"][0], "elapsed_steps": 1}, *m["episodes"][1:]]}),
        "trajectories.json", "elapsed_steps is 1"),
    "another control mode in the episodes": (lambda d: _json(d, "trajectories.json", lambda m: {
        **m, "episodes": [{**e, "control_mode": "pd_ee_delta_pose"} for e in m["episodes"]]}),
        "trajectories.json", "control_mode is 'pd_ee_delta_pose'"),
}


@pytest.mark.parametrize("name", list(DEFECTS))
def test_every_dataset_defect_is_named_by_the_loader(tmp_path, grasp_dataset, name):
    change, file, what = DEFECTS[name]
    d = tmp_path / "ds"
    shutil.copytree(grasp_dataset, d)
    offline_data.load(d)  # the intact copy loads
    change(d)
    with pytest.raises(CorruptFileError, match=what) as e:
        offline_data.load(d)
    assert os.path.basename(e.value.path) == file and str(e.value).startswith(str(d / file))
    assert "\n" not in str(e.value)


def test_files_of_another_task_are_refused(tmp_path, grasp_dataset, nav_dataset):
    """A dataset folder whose trajectories belong to another task: named, not trained on."""
    d = tmp_path / "mixed"
    shutil.copytree(grasp_dataset, d)
    for name in ("trajectories.h5", "trajectories.json"):
        shutil.copy(nav_dataset / name, d / name)
    with pytest.raises(CorruptFileError, match="env_id is 'CVM-RoomCoverage-Easy-v1' but card.json says task "
                                               "'CVM-Grasp-v1'"):
        offline_data.load(d)
    # the h5 alone swapped (the json matches the card): its observations are not the card's
    d2 = tmp_path / "mixed2"
    shutil.copytree(grasp_dataset, d2)
    shutil.copy(nav_dataset / "trajectories.h5", d2 / "trajectories.h5")
    with pytest.raises(CorruptFileError, match="trajectories.h5"):
        offline_data.load(d2)


def _cli(*args, cwd):
    env = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}
    env.pop("CVM_BENCH_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "cvm_bench", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)


def test_cli_names_the_file_in_one_line_and_exits_1(tmp_path, grasp_dataset):
    d = tmp_path / "ds"
    shutil.copytree(grasp_dataset, d)
    (d / "card.json").write_text("{oops")
    r = _cli("train", "--task", "CVM-Grasp-v1", "--method", "sac+bc", "--regime", "offline", "--dataset", str(d), "--steps", "10", "--out", str(tmp_path / "run"),
             cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "card.json: not valid JSON" in lines[0] and "Traceback" not in r.stderr


NAV = "CVM-RoomCoverage-Easy-v1"
TORCH_NAV = {"max_episode_steps": 30, "layout_seed": 0, "sim_backend": "torch"}  # seconds per dataset


def test_a_damaged_shard_on_a_collect_rerun_is_named(tmp_path):
    out = tmp_path / "g"
    collect(NAV, episodes=2, out_dir=out, progress=False, env_kwargs=TORCH_NAV)
    shard = out / "shards" / "ep_000001.npz"
    shard.write_bytes(shard.read_bytes()[:100])
    (out / "card.json").unlink()  # the rerun must assemble again, reading every shard
    with pytest.raises(CorruptFileError, match="ep_000001.npz: damaged episode shard"):
        collect(NAV, episodes=2, out_dir=out, progress=False, env_kwargs=TORCH_NAV)
    r = _cli("collect", NAV, "--episodes", "2", "--out", str(out), "--sim-backend", "torch", "--env-kwargs",
             json.dumps({k: v for k, v in TORCH_NAV.items() if k != "sim_backend"}), cwd=tmp_path)
    assert r.returncode == 1 and "ep_000001.npz: damaged episode shard" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    shard.unlink()  # what the message says to do: that episode is rolled out again, the same bytes
    card = collect(NAV, episodes=2, out_dir=out, progress=False, env_kwargs=TORCH_NAV)
    assert card["episodes"] == 2
    ref = tmp_path / "ref"
    collect(NAV, episodes=2, out_dir=ref, progress=False, env_kwargs=TORCH_NAV)
    a, b = offline_data.load(out), offline_data.load(ref)
    assert np.array_equal(a.actions.numpy(), b.actions.numpy())


def test_a_corrupt_collect_manifest_is_named(tmp_path):
    out = tmp_path / "g"
    collect(NAV, episodes=1, out_dir=out, progress=False, env_kwargs=TORCH_NAV)
    (out / "collect.json").write_text("not json")
    with pytest.raises(CorruptFileError, match="collect.json: not valid JSON"):
        collect(NAV, episodes=1, out_dir=out, progress=False, env_kwargs=TORCH_NAV)
