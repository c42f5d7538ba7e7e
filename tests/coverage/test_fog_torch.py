"""The torch coverage path (make_coverage(..., device=...)) against the numpy/open3d reference."""

import math

import numpy as np
import pytest
import torch

from cvm_bench.coverage import TIERS, FloorPlan, make_coverage
from cvm_bench.coverage.fog_torch import TorchCoverage

N_ENVS, N_STEPS = 50, 20  # 1000 random poses per tier


def random_poses(plans, rng):
    rooms = [int(rng.choice(p.room_indices(kind=None))) for p in plans]
    pts = np.array([p.sample_point(r, rng, margin=0.1) for p, r in zip(plans, rooms)])
    floor = np.array([p.rooms[r].floor for p, r in zip(plans, rooms)])
    return pts[:, 0], pts[:, 1], rng.uniform(-math.pi, math.pi, len(plans)), floor


@pytest.fixture(scope="module", params=list(TIERS))
def tier_plans(request):
    return [FloorPlan.generate(request.param, s) for s in range(N_ENVS)]


def test_torch_path_matches_the_reference_on_1000_random_poses(tier_plans):
    check_against_reference(tier_plans, dense=False)


def test_dense_enumeration_of_the_cuda_path_matches_on_the_cpu_too():
    check_against_reference([FloorPlan.generate("2F18R-hard", s) for s in range(N_ENVS)], dense=True)


def check_against_reference(tier_plans, dense):
    ref = make_coverage(tier_plans)
    dev = make_coverage(tier_plans, device="cpu", dense=dense)
    assert isinstance(dev, TorchCoverage) and dev.device.type == "cpu" and dev.dense == dense
    rng = np.random.default_rng(0)
    for _ in range(N_STEPS):
        x, y, yaw, fl = random_poses(tier_plans, rng)
        new_ref, scan_ref = ref.reveal_and_scan(x, y, yaw, fl, num_rays=16)
        new, scan = dev.reveal_and_scan(torch.tensor(x), torch.tensor(y), torch.tensor(yaw), torch.tensor(fl),
                                        num_rays=16)
        assert new.dtype == torch.float32 and new.shape == (N_ENVS,) and scan.shape == (N_ENVS, 16)
        np.testing.assert_allclose(new.numpy(), new_ref, atol=0.005 * ref.total_area_m2.max())
        np.testing.assert_allclose(scan.numpy(), scan_ref, atol=1e-3)
    frac = dev.fraction
    assert isinstance(frac, torch.Tensor) and frac.dtype == torch.float32
    assert np.abs(frac.numpy() - ref.fraction).max() <= 0.005  # coverage within 0.5% absolute
    a, b = ref.revealed, dev.revealed.numpy()
    assert (a & b).sum() / max((a | b).sum(), 1) >= 0.995  # the same cells
    assert 0.05 < ref.fraction.mean() < 1.0  # the poses revealed a real share, not nothing or everything
    np.testing.assert_allclose(dev.fraction_per_floor.numpy(), ref.fraction_per_floor, atol=0.005)
    np.testing.assert_allclose(dev.total_area_m2.numpy(), ref.total_area_m2, rtol=1e-6)


def test_goal_visibility_on_both_paths():
    # A (0..4) and B (4..8) share a wall with a 1 m door at (4, 2); the sensor stands in A at (2, 2)
    plan = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4)], doors=[(4.0, 2.0)], door_width=1.0)
    goals = np.array([[6.0, 2.1], [6.0, 3.5], [3.0, 3.5], [1.0, 2.05], [7.9, 2.0]])  # through the door, behind
    # the wall, in A ahead-left, behind the sensor, through the door but beyond 5 m
    n = len(goals)
    want_vis = np.array([True, False, True, False, False])
    want_bearing = np.arctan2(goals[:, 1] - 2.0, goals[:, 0] - 2.0)
    for cov in (make_coverage([plan] * n, fov_deg=120.0), make_coverage([plan] * n, fov_deg=120.0, device="cpu")):
        t = torch.tensor
        vis, bearing, dist = cov.goal_visible(t(goals[:, 0]), t(goals[:, 1]), t([0] * n), t([2.0] * n),
                                              t([2.0] * n), t([0.0] * n), t([0] * n))
        assert vis.dtype == torch.bool and vis.tolist() == want_vis.tolist()
        np.testing.assert_allclose(bearing.numpy(), want_bearing, atol=1e-5)
        np.testing.assert_allclose(dist.numpy(), np.hypot(goals[:, 0] - 2, goals[:, 1] - 2), atol=1e-5)
    hard = FloorPlan.generate("2F18R-hard", 0)
    cov = make_coverage([hard], device="cpu")
    x, y = hard.sample_point(hard.room_indices(floor=0)[0], np.random.default_rng(0))
    vis, _, _ = cov.goal_visible(t([x + 0.5]), t([y]), t([1]), t([x]), t([y]), t([0.0]), t([0]))
    assert not bool(vis[0])  # on another floor: never seen


def test_torch_reset_set_plans_and_bad_inputs():
    square = FloorPlan.single_room(4.0, 4.0)
    b = make_coverage([square, square], device="cpu")
    t = torch.tensor
    b.reveal(t([2.0, 1.0]), t([2.0, 1.0]), t([0.0, 0.0]))
    kept = b.revealed[1].clone()
    big = FloorPlan.generate("2F18R-hard", 0)
    b.set_plans([big], env_idx=t([0]))
    assert float(b.revealed_area_m2[0]) == 0.0 and b.fraction_per_floor.shape == (2, 2)
    h, w = kept.shape[1:]
    assert torch.equal(b.revealed[1, :1, :h, :w], kept) and float(b.revealed_area_m2[1]) > 0
    b.reset(t([1]))
    assert float(b.revealed_area_m2[1]) == 0.0
    with pytest.raises(ValueError, match="floor 1"):
        b.reveal(t([2.0, 2.0]), t([2.0, 2.0]), t([0.0, 0.0]), t([0, 1]))
    with pytest.raises(ValueError, match="non-finite"):
        b.reveal(t([math.nan, 2.0]), t([2.0, 2.0]), t([0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        b.reveal(t([2.0]), t([2.0]), t([0.0]))
    with pytest.raises(ValueError, match="cell_size"):
        make_coverage([square], cell_size=math.nan, device="cpu")


@pytest.mark.gpu
def test_cuda_path_matches_the_reference_without_host_syncs():
    plans = [FloorPlan.generate("2F18R-hard", s) for s in range(64)]
    ref = make_coverage(plans)
    dev = make_coverage(plans, device="cuda")
    assert dev.dense
    rng = np.random.default_rng(1)
    poses = [[torch.tensor(v, device="cuda") for v in random_poses(plans, rng)] for _ in range(10)]
    dev.reveal_and_scan(*poses[0])  # builds the device tables
    dev.reset()
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # any host sync in the per-step calls raises
    try:
        for x, y, yaw, fl in poses:
            new, scan = dev.reveal_and_scan(x, y, yaw, fl)
            frac = dev.fraction
            vis, bearing, dist = dev.goal_visible(x + 0.3, y, fl, x, y, yaw, fl)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    for x, y, yaw, fl in poses:
        ref.reveal_and_scan(x.cpu().numpy(), y.cpu().numpy(), yaw.cpu().numpy(), fl.cpu().numpy())
    assert new.device.type == "cuda" and frac.device.type == "cuda" and vis.device.type == "cuda"
    assert np.abs(frac.cpu().numpy() - ref.fraction).max() <= 0.005
    a, b = ref.revealed, dev.revealed.cpu().numpy()
    assert (a & b).sum() / max((a | b).sum(), 1) >= 0.995
