"""Small real solver datasets shared by the offline tests (collected once per session)."""

import pytest


@pytest.fixture(scope="session")
def grasp_dataset(tmp_path_factory):
    """8 solver episodes of CVM-Grasp-v1, state observations, pd_joint_pos (about 350 transitions)."""
    from cvm_bench.offline.datasets import collect

    out = tmp_path_factory.mktemp("ds") / "grasp"
    collect("CVM-Grasp-v1", episodes=8, out_dir=out, progress=False)
    return out


@pytest.fixture(scope="session")
def nav_dataset(tmp_path_factory):
    """3 solver episodes of CVM-RoomCoverage-Easy-v1 cut at 40 steps, with 10% action noise (discrete)."""
    from cvm_bench.offline.datasets import collect

    out = tmp_path_factory.mktemp("ds") / "easy"
    collect("CVM-RoomCoverage-Easy-v1", episodes=3, out_dir=out, action_noise=0.1,
            env_kwargs={"max_episode_steps": 40, "layout_seed": 0}, progress=False)
    return out
