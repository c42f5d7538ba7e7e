"""benchmarks/encoder_probe.py: the pepper-pose targets read from a dataset's env states, and the probe's scores."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import h5py
import numpy as np
import torch

_SPEC = importlib.util.spec_from_file_location(
    "encoder_probe", Path(__file__).resolve().parents[2] / "benchmarks" / "encoder_probe.py")
probe = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(probe)


def _dataset(tmp_path: Path, demos: int = 40, steps: int = 6) -> np.ndarray:
    """A trajectories.h5 with rgb frames and the pepper's env states; returns the demos' (x, y, yaw)."""
    rng = np.random.default_rng(0)
    truth = np.c_[rng.uniform(-0.08, 0.08, demos), rng.uniform(-0.3, -0.2, demos), rng.uniform(-np.pi, np.pi, demos)]
    with h5py.File(tmp_path / "trajectories.h5", "w") as f:
        for i, (x, y, yaw) in enumerate(truth):
            g = f.create_group(f"traj_{i}")
            g["obs/rgb"] = rng.integers(0, 256, (steps + 1, 16, 16, 3), dtype=np.uint8)
            pose = np.zeros((steps + 1, 13), np.float32)
            pose[:, :3] = x, y, 0.02
            pose[:, 3:7] = np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)  # wxyz, about z
            g["env_states/actors/pepper"] = pose
    return truth


def test_frames_reads_xy_and_twice_the_yaw(tmp_path):
    truth = _dataset(tmp_path)
    images, y, demo = probe._frames(tmp_path, frames=4)
    assert images["rgb"].shape == (40 * 4, 16, 16, 3) and images["rgb"].dtype == torch.uint8
    assert np.array_equal(demo, np.repeat(np.arange(40), 4))
    t = truth[demo]
    np.testing.assert_allclose(y[:, :2], t[:, :2], atol=1e-6)
    np.testing.assert_allclose(y[:, 2:], np.c_[np.sin(2 * t[:, 2]), np.cos(2 * t[:, 2])], atol=1e-5)


def test_probe_scores_informative_features_far_better_than_noise(tmp_path):
    _dataset(tmp_path, demos=80)
    _, y, demo = probe._frames(tmp_path, frames=3)
    train = demo < 64
    g = torch.Generator().manual_seed(1)
    informative = torch.from_numpy(y) @ torch.randn(4, 32, generator=g)  # a linear image of the targets
    noise = torch.randn(len(y), 32, generator=g)
    good, bad = probe._probe(informative, y, train, 250), probe._probe(noise, y, train, 250)
    assert good["xy_cm"] < 0.5 and good["yaw_deg"] < 5
    assert bad["xy_cm"] > 2 and bad["yaw_deg"] > 20
    assert probe._probe(informative, y, train, 250) == good  # seeded
