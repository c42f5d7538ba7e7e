"""The torch forward camera (cvm_bench.sim.camera.TorchCamera) against the ManiSkill env's depth references.

Easy / Medium: ``ColumnDepth`` (what the env runs on single-floor plans), int16 mm equal except that a
column's wall distance comes from a float32 slab cast here and from open3d's float32 triangle hit there:
the two can differ by an ulp or so (~5e-7 m at 5 m), and a column whose distance sits that close to a
half millimetre rounds the other way in each of its wall pixels (1 mm). Hard: ``PlanRaycaster.depth_image``
(open3d against the plan mesh) with each env in a scene of its own, as the CPU sim's one env casts it: within
1 mm everywhere both hit, the same hit pixels (measured: 1.2e-5 m at most). Not against one scene of all N
plans: PlanRaycaster stacks env i 100 i m up in float32 vertices and ray origins, so its own depths of env i
are off by the rounding of that z (~6e-8 * 100 i m) divided by the ray's slope, mm at i ~ 10, and at the few
rays grazing an edge a surface apart (cm to m by env 32; what the issue's 1 cm bound here was measuring).
"""

import math

import numpy as np
import pytest
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.raycast import PlanRaycaster
from cvm_bench.sim.camera import TorchCamera
from cvm_bench.tasks.rover_sensing import ColumnDepth
from cvm_bench.tasks.rover_spec import CAMERA_HEIGHT, GOAL_COLOUR, ROOM_COLOURS, WALL_COLOUR

S, FAR = 64, 10.0


def poses(plans, rng, on_ramp_every=0):
    """Random camera poses inside random rooms (margin 0.35 m), every ``on_ramp_every``-th on a ramp:
    (x, y, z, yaw) float64 arrays, z the camera height above floor 0."""
    xs, ys, zs = [], [], []
    for i, p in enumerate(plans):
        if on_ramp_every and p.ramps and i % on_ramp_every == 0:
            x0, y0, x1, y1 = p.ramps[0].rect
            x, y, f = rng.uniform(x0 + 0.35, x1 - 0.35), rng.uniform(y0 + 0.35, y1 - 0.35), 0
        else:
            room = int(rng.choice(p.room_indices(kind=None)))
            (x, y), f = p.sample_point(room, rng, margin=0.35), p.rooms[room].floor
        xs.append(x)
        ys.append(y)
        zs.append(float(p.surface_z(x, y, f)) + CAMERA_HEIGHT)
    return np.array(xs), np.array(ys), np.array(zs), rng.uniform(-math.pi, math.pi, len(plans))


def reference_mm(plans, x, y, z, yaw):
    """The env's depth observation (RoomCoverageEnv._raycast_depth) as int16 mm, and its float depth: the mesh
    raycast of each env in its own scene (no z-stacking, see the module docstring)."""
    rc, col = PlanRaycaster(plans), ColumnDepth(plans, S, 90.0, FAR)
    if col.exact:  # horizontal rays: stacking moves them with the walls, exactly
        d = col(rc, x, y, z, yaw)
    else:
        d = np.concatenate([PlanRaycaster([p]).depth_image(x[i:i + 1], y[i:i + 1], z[i:i + 1], yaw[i:i + 1], width=S,
                                                           height=S, max_range=FAR) for i, p in enumerate(plans)])
    return np.rint(np.asarray(d, np.float32) * 1000.0).astype(np.int16), d


def check_exact(plans, device="cpu", rounds=3):
    cam = TorchCamera(plans, image_size=S, depth_far=FAR, device=device)
    assert cam.exact
    rng = np.random.default_rng(7)
    for _ in range(rounds):
        x, y, z, yaw = poses(plans, rng)
        ref, ref_m = reference_mm(plans, x, y, z, yaw)
        mm = cam.depth_mm(*(torch.tensor(a, device=device) for a in (x, y, z, yaw)))
        assert mm.shape == (len(plans), S, S, 1) and mm.dtype == torch.int16 and mm.device.type == cam.device.type
        diff = np.abs(mm[..., 0].cpu().numpy().astype(np.int64) - ref)
        assert diff.max() <= 1 and (diff == 0).mean() >= 0.999, ((diff == 0).mean(), diff.max())
        d = cam.depth(x, y, z, yaw).cpu().numpy()
        assert d.dtype == np.float32 and np.abs(d - ref_m).max() <= 2e-5
        buf = torch.full_like(mm, -7)  # a kept buffer: the same image, written in place
        assert cam.depth_mm(x, y, z, yaw, out=buf) is buf and torch.equal(buf, mm)
        # a real picture: sky above the walls, walls, floor (not all one thing)
        assert 0.03 < (ref == 0).mean() < 0.7 and (ref > 3000).mean() > 0.02


@pytest.mark.parametrize("tier", ["1F6R-easy", "1F9R-medium"])
def test_single_floor_tiers_equal_column_depth(tier):
    check_exact([FloorPlan.generate(tier, s) for s in range(12)])


def test_mixed_single_floor_tiers_in_one_batch():
    check_exact([FloorPlan.generate("1F6R-easy" if s % 2 else "1F9R-medium", s) for s in range(6)], rounds=1)


def check_mesh(plans, device="cpu", rounds=3, upper_floor=None):
    cam = TorchCamera(plans, image_size=S, depth_far=FAR, device=device, chunk_pixels=5 * S * S)  # 3 chunks
    assert not cam.exact
    rng = np.random.default_rng(3)
    for _ in range(rounds):
        x, y, z, yaw = poses(plans, rng, on_ramp_every=3)
        ref, ref_m = reference_mm(plans, x, y, z, yaw)
        d = cam.depth(*(torch.tensor(a, device=device) for a in (x, y, z, yaw))).cpu().numpy()
        np.testing.assert_array_equal(d > 0, ref_m > 0)  # the same pixels hit within depth_far
        err = np.abs(d - ref_m)
        assert err.max() <= 1e-3, err.max()
        buf = torch.full((len(plans), S, S, 1), -7, dtype=torch.int16, device=device)
        mm = cam.depth_mm(x, y, z, yaw, out=buf)[..., 0].cpu().numpy()
        assert mm.dtype == np.int16 and np.array_equal(mm, np.rint(d * 1000.0).astype(np.int16))
        assert np.abs(mm.astype(np.int64) - ref).max() <= 1
        assert upper_floor is None or (z > 2.0).any() == upper_floor
        assert (ref == 0).mean() < 0.7 and np.percentile(ref[ref > 0], 90) - np.percentile(ref[ref > 0], 10) > 1500


def test_hard_tier_within_1mm_of_the_mesh_raycast():
    check_mesh([FloorPlan.generate("2F18R-hard", s) for s in range(12)], upper_floor=True)


def test_a_batch_with_one_multi_floor_plan_casts_every_env_per_pixel():
    check_mesh([FloorPlan.generate(t, s) for s, t in enumerate(["1F6R-easy", "2F18R-hard", "1F9R-medium"] * 2)],
               rounds=2)


def test_the_per_pixel_cast_on_single_floor_plans_too():
    plans = [FloorPlan.generate("1F9R-medium", s) for s in range(6)]
    cam = TorchCamera(plans, image_size=S)
    x, y, z, yaw = poses(plans, np.random.default_rng(1))
    exact = cam.depth(x, y, z, yaw)
    cam.exact = False  # what rgb() casts
    per_pixel = cam.depth(x, y, z, yaw)
    assert torch.equal(per_pixel > 0, exact > 0) and float(torch.abs(per_pixel - exact).max()) <= 1e-3


def test_set_plans_of_some_envs_gives_a_fresh_cameras_images():
    plans = [FloorPlan.generate("1F6R-easy", s) for s in range(4)]
    cam = TorchCamera(plans, image_size=S)
    new = [FloorPlan.generate("1F9R-medium", 40), FloorPlan.generate("2F18R-hard", 41)]
    cam.set_plans(new, env_idx=[1, 3])
    mixed = [plans[0], new[0], plans[2], new[1]]
    assert cam.plans == mixed and not cam.exact
    x, y, z, yaw = poses(mixed, np.random.default_rng(2))
    assert torch.equal(cam.depth(x, y, z, yaw), TorchCamera(mixed, image_size=S).depth(x, y, z, yaw))
    cam.set_plans([FloorPlan.generate("1F6R-easy", 9)], env_idx=[3])  # fits: rows rewritten in place
    assert cam.exact == all(p.num_floors == 1 for p in cam.plans)
    with pytest.raises(ValueError, match="env_idx"):
        cam.set_plans(new, env_idx=[0])
    with pytest.raises(ValueError, match="4 values"):
        cam.depth(x[:3], y[:3], z[:3], yaw[:3])


def _hue(pixels):
    c = pixels.reshape(-1, 3).astype(np.float64).mean(0)
    return c / c.sum()


def test_rgb_walls_floors_and_the_goal_post():
    # rooms A (0..4) and B (4..8), their door off to the side at y = 3.5; cameras in A at (1, 2)
    plan = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4)], doors=[(4.0, 3.5)], door_width=0.6)
    cam = TorchCamera([plan] * 3, image_size=S)
    x, y, z = np.full(3, 1.0), np.full(3, 2.0), np.full(3, CAMERA_HEIGHT)
    yaw = np.zeros(3)  # facing +x: the shared wall 3 m ahead
    goal = np.array([[2.5, 2.0, 0], [6.0, 2.0, 0], [-0.5, 2.0, 0]])  # ahead; behind the wall; behind the camera
    rgb = cam.rgb(x, y, z, yaw, goal=goal)
    assert rgb.shape == (3, S, S, 3) and rgb.dtype == torch.uint8
    img = rgb.numpy()
    red = (img[..., 0] > 120) & (img[..., 1] < 40) & (img[..., 2] < 40)
    assert red[0].sum() > 50 and red[1].sum() == 0 and red[2].sum() == 0
    np.testing.assert_allclose(_hue(img[0][red[0]]), np.array(GOAL_COLOUR) / sum(GOAL_COLOUR), atol=0.02)
    np.testing.assert_allclose(_hue(img[1, S // 2 - 8:S // 2, :8]), np.array(WALL_COLOUR) / sum(WALL_COLOUR), atol=0.01)
    np.testing.assert_allclose(_hue(img[1, -4:]), ROOM_COLOURS[0] / ROOM_COLOURS[0].sum(), atol=0.01)
    assert (img[1, :2, S // 4:-S // 4] == 0).all()  # above the wall ahead: nothing
    assert img[1, -1, S // 2].astype(int).sum() > img[1, S // 2 + 6, S // 2].astype(int).sum() + 20  # nearer: brighter
    # without a goal, the same images but the post's pixels
    plain = cam.rgb(x, y, z, yaw).numpy()
    assert (plain[1] == img[1]).all() and (plain[0] != img[0]).any(-1).sum() == red[0].sum()


def test_rgb_floor_colour_per_room_through_a_door():
    plan = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4)], doors=[(4.0, 2.0)], door_width=1.2)
    cam = TorchCamera([plan], image_size=S)
    img = cam.rgb([1.0], [2.0], [CAMERA_HEIGHT], [0.0]).numpy()[0]
    d = cam.depth([1.0], [2.0], [CAMERA_HEIGHT], [0.0]).numpy()[0]
    col = S // 2  # the door's column: the floor of room B beyond the doorway (past 3 m), room A's before
    v = (np.arange(S) + 0.5 - S / 2) / (S / 2)  # rows' down offsets (90 deg)
    far_rows = [r for r in range(S // 2, S) if 3.2 < d[r, col] and abs(d[r, col] - CAMERA_HEIGHT / v[r]) < 1e-4]
    assert len(far_rows) >= 2 and np.allclose(_hue(img[far_rows, col]), ROOM_COLOURS[1] / ROOM_COLOURS[1].sum(), atol=0.01)
    assert np.allclose(_hue(img[-3:, col]), ROOM_COLOURS[0] / ROOM_COLOURS[0].sum(), atol=0.01)


@pytest.mark.gpu
def test_on_the_gpu():
    check_exact([FloorPlan.generate("1F9R-medium", s) for s in range(8)], device="cuda", rounds=1)
    check_mesh([FloorPlan.generate("2F18R-hard", s) for s in range(8)], device="cuda", rounds=1)
    plan = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4)], doors=[(4.0, 3.5)], door_width=0.6)
    cam = TorchCamera([plan], image_size=S, device="cuda")
    one = torch.tensor([1.0], device="cuda")
    rgb = cam.rgb(one, one * 2, one * CAMERA_HEIGHT, one * 0, goal=torch.tensor([[2.5, 2.0, 0.0]], device="cuda"))
    assert rgb.device.type == "cuda" and (rgb[..., 0] > 120).sum() > 50
