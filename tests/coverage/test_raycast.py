"""Raycasting against the plans: depth scans and depth images with distances known in advance."""

import math

import numpy as np
import pytest

from cvm_bench.coverage import FloorPlan, PlanRaycaster, make_coverage
from cvm_bench.coverage.raycast import scan_offsets


def test_scan_distances_to_the_walls_of_a_room_for_n_envs():
    plans = [FloorPlan.single_room(4.0, 4.0), FloorPlan.single_room(6.0, 3.0)]
    r = PlanRaycaster(plans)
    # 4 rays over 360 deg: -180, -90, 0, +90 deg from the heading
    d = r.scan(np.array([1.0, 2.0]), np.array([2.0, 1.0]), np.array([0.0, math.pi / 2]), np.array([0, 0]),
               num_rays=4, fov_deg=360.0, max_range=10.0)
    assert d.shape == (2, 4) and d.dtype == np.float32
    np.testing.assert_allclose(d[0], [1.0, 2.0, 3.0, 2.0], atol=1e-5)
    # env 1 faces +y: behind is -y (1 m), right is +x (4 m), ahead +y (2 m), left -x (2 m)
    np.testing.assert_allclose(d[1], [1.0, 4.0, 2.0, 2.0], atol=1e-5)
    clipped = r.scan(np.array([1.0, 2.0]), np.array([2.0, 1.0]), np.zeros(2), np.zeros(2, int), num_rays=4,
                     max_range=1.5)
    assert float(clipped.max()) == pytest.approx(1.5)


def test_scan_through_a_doorway_and_on_the_upper_floor():
    p = FloorPlan.generate("2F18R-hard", 2)
    b = make_coverage([p, p])
    rp = p.ramps[0]
    (_, _), (hx, hy) = rp.end_points()
    # on floor 1 at the top of the ramp, looking back down it (-y): the hole's far wall is a ramp-length away
    d = b.scan(np.array([hx, hx]), np.array([hy - 0.5, hy - 0.5]), np.array([-math.pi / 2, -math.pi / 2]),
               np.array([1, 0]), num_rays=1, fov_deg=1.0, max_range=20.0)
    assert d[0, 0] == pytest.approx(rp.length - 0.5 - p.wall_thickness / 2, abs=0.02)
    # same x, y on floor 0: the ray runs down the stairwell, out of its open low end and across the corridor
    corridor = next(r for r in p.rooms if r.kind == "corridor" and r.floor == 0)
    width = corridor.rect[3] - corridor.rect[1]
    assert d[1, 0] >= d[0, 0] + width - 0.02


def test_scan_offsets_are_evenly_spread():
    np.testing.assert_allclose(np.degrees(scan_offsets(4, 360.0)), [-180, -90, 0, 90])
    np.testing.assert_allclose(np.degrees(scan_offsets(3, 90.0)), [-45, 0, 45])


def test_depth_image_sees_the_wall_at_its_z_depth_and_the_floor_below():
    p = FloorPlan.single_room(4.0, 4.0)
    r = PlanRaycaster([p, p])
    img = r.depth_image(np.array([1.0, 3.0]), np.array([2.0, 2.0]), np.array([0.5, 0.5]), np.array([0.0, math.pi]),
                        width=16, height=16, hfov_deg=60.0, max_range=10.0)
    assert img.shape == (2, 16, 16) and img.dtype == np.float32
    # a wall perpendicular to the optical axis has the same z-depth in every pixel that sees it
    np.testing.assert_allclose(img[0, 6:10], 3.0, atol=1e-4)
    np.testing.assert_allclose(img[1, 6:10], 3.0, atol=1e-4)
    # the bottom rows look down at the floor, nearer than the wall
    assert (img[0, -1] < 3.0 - 0.5).all() and (img[0, -1] > 0).all()


def test_raycaster_rejects_bad_input():
    p = FloorPlan.single_room(4.0, 4.0)
    with pytest.raises(ValueError, match="sensor_height"):
        PlanRaycaster([p], sensor_height=5.0)
    with pytest.raises(ValueError, match="not a FloorPlan"):
        PlanRaycaster(["plan"])
    r = PlanRaycaster([p])
    with pytest.raises(ValueError, match="num_rays"):
        r.scan(np.ones(1), np.ones(1), np.zeros(1), np.zeros(1, int), num_rays=0)


def test_reveal_and_scan_equals_reveal_then_scan():
    plans = [FloorPlan.generate("1F6R-easy", 0), FloorPlan.generate("2F18R-hard", 0)]
    rng = np.random.default_rng(3)
    rooms = [plans[0].room_indices()[0], plans[1].room_indices(floor=1)[0]]
    pts = np.array([p.sample_point(r, rng) for p, r in zip(plans, rooms)])
    yaw, floor = np.array([0.4, -2.0]), np.array([0, 1])
    a, b = make_coverage(plans), make_coverage(plans)
    new_a = a.reveal(pts[:, 0], pts[:, 1], yaw, floor)
    scan_a = a.scan(pts[:, 0], pts[:, 1], yaw, floor, num_rays=16, fov_deg=180.0, max_range=4.0)
    new_b, scan_b = b.reveal_and_scan(pts[:, 0], pts[:, 1], yaw, floor, num_rays=16, scan_fov_deg=180.0,
                                      scan_max_range=4.0)
    np.testing.assert_array_equal(new_a, new_b)
    np.testing.assert_allclose(scan_a, scan_b, atol=1e-6)
    assert np.array_equal(a.revealed, b.revealed) and (new_a > 0).all()


def test_depth_image_sees_the_ramp_rise():
    p = FloorPlan.generate("2F18R-hard", 0)
    rp = p.ramps[0]
    (lx, ly), _ = rp.end_points()
    r = PlanRaycaster([p])
    # a camera 0.5 m up, 0.2 m before the foot of the ramp, looking up it (+y) and 30 deg down: the centre
    # ray would meet the flat floor after 0.5 / sin(30 deg) = 1 m, but meets the slope first, where
    # 0.5 - t sin(30) = (t cos(30) - 0.2) tan(slope)
    img = r.depth_image(np.array([lx]), np.array([ly - 0.2]), np.array([0.5]), np.array([math.pi / 2]), width=9,
                        height=9, hfov_deg=20.0, pitch=math.radians(30.0), max_range=20.0)
    tan = p.floor_height / rp.length
    t_ramp = (0.5 + 0.2 * tan) / (math.sin(math.radians(30)) + math.cos(math.radians(30)) * tan)
    assert t_ramp < 0.9
    assert img[0, 4, 4] == pytest.approx(t_ramp, abs=0.01)
