"""docs/protocol.md's action-space and observation rows say what the built envs have: every dimension the
tables state is read from the page and compared with a real env of each task family (ManiSkill's CPU sim,
and the torch simulator for its own mode)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

PROTOCOL = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def _rows(section: str) -> dict[tuple[str, str], str]:
    """(first cell, second cell) -> the whole row, of the first table under ``## section``."""
    text = PROTOCOL.read_text()
    body = text.split(f"## {section}\n", 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in body.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) >= 3 and not set(cells[0]) <= set("-"):
            out[(cells[0], cells[1])] = line
    return out


def _dims(text: str) -> list[int]:
    return [int(m) for m in re.findall(r"\b(\d+)-d\b", text)]


def _flat_dims(obs, skip=("sensor_data", "sensor_param")) -> int:
    n = 0
    for k, v in obs.items():
        if k in skip:
            continue
        n += _flat_dims(v, ()) if isinstance(v, dict) else int(v[0].numel())
    return n


@pytest.fixture(scope="module")
def envs():
    import gymnasium as gym

    import cvm_bench  # noqa: F401  (registers the ids)

    made = {}

    def make(task, **kw):
        key = (task, tuple(sorted(kw.items())))
        if key not in made:
            made[key] = gym.make(task, num_envs=1, **kw)
        return made[key]

    yield make
    for e in made.values():
        e.close()


def test_the_action_rows_match_the_envs(envs):
    rows = _rows("Actions")
    manip = next(v for (k, _), v in rows.items() if k == "manipulation")
    ours = manip.split("|")[3]  # the cvm-bench column
    assert "`pd_joint_pos`" in ours and _dims(ours) == [16]
    for task in ("CVM-Grasp-v1", "CVM-Handover-v1", "CVM-TargetedHandover-v1"):
        space = envs(task, sim_backend="cpu", obs_mode="state", control_mode="pd_joint_pos").unwrapped.single_action_space
        assert sum(int(s.shape[0]) for s in space.values()) == 16, task
    nav = next(v for (k, _), v in rows.items() if k == "navigation")
    assert re.search(r"\b7 discrete\b", nav) and "`se2_discrete`" in nav
    for backend in ("cpu", "torch"):
        env = envs("CVM-RoomCoverage-Easy-v1", sim_backend=backend, obs_mode="state", control_mode="se2_discrete")
        assert int(env.unwrapped.single_action_space.n) == 7, backend


def test_the_observation_rows_match_the_envs(envs):
    rows = _rows("Observations (what the agent may sense)")
    by = {(fam, mode): row for (fam, mode), row in rows.items()}
    nav_state = by[("room coverage", "`state`, `state_dict`")]
    nav_ego = by[("room coverage", "`depth`, `rgb`, `rgbd`, `egocentric`")]
    manip_state = by[("manipulation", "`state`, `state_dict`")]
    manip_rgb = by[("manipulation", "`rgb`")]
    # room coverage: the privileged vector, then the egocentric one, on both simulators
    assert _dims(nav_state)[0] == 46 and re.search(r"scan \(32 rays\)", nav_state)
    for tier in ("Easy", "Hard"):
        task = f"CVM-RoomCoverage-{tier}-v1"
        for backend in ("cpu", "torch"):
            obs, _ = envs(task, sim_backend=backend, obs_mode="state").reset(seed=0)
            assert int(obs.shape[-1]) == 46, (task, backend)
    assert _dims(nav_ego)[0] == 39
    obs, _ = envs("CVM-RoomCoverage-Easy-v1", sim_backend="cpu", obs_mode="depth", image_size=16).reset(seed=0)
    assert _flat_dims(obs) == 39 and obs["extra"]["scan"].shape[-1] == 32
    assert tuple(obs["sensor_data"]["rover_camera"]["depth"].shape[1:]) == (16, 16, 1)
    obs, _ = envs("CVM-RoomCoverage-Easy-v1", sim_backend="torch", obs_mode="egocentric").reset(seed=0)
    assert _flat_dims(obs) == 39 and "sensor_data" not in obs
    # manipulation: the privileged state of each task, and the proprio vector of the image mode
    stated = dict(zip(("Grasp", "Handover", "TargetedHandover"), (65, 65, 144)))
    assert "Grasp and Handover 65-d, TargetedHandover 144-d" in manip_state
    for name, dim in stated.items():
        obs, _ = envs(f"CVM-{name}-v1", sim_backend="cpu", obs_mode="state").reset(seed=0)
        assert int(obs.shape[-1]) == dim, name
    assert _dims(manip_rgb) == [50, 32] and "three 128×128 RGB" in manip_rgb and '`proprio = "qpos"`' in manip_rgb
    obs, _ = envs("CVM-Grasp-v1", sim_backend="cpu", obs_mode="rgb").reset(seed=0)
    assert _flat_dims(obs) == 50
    cams = obs["sensor_data"]
    assert len(cams) == 3 and all(tuple(c["rgb"].shape[1:]) == (128, 128, 3) for c in cams.values())
    obs, _ = envs("CVM-Grasp-v1", sim_backend="cpu", obs_mode="rgb", camera_size=16, proprio="qpos").reset(seed=0)
    assert _flat_dims(obs) == 32
