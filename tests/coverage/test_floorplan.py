"""Floor plans: tiers, determinism, connectivity (through the cells a robot can drive), JSON, mesh."""

import numpy as np
import pytest
from scipy import ndimage

from cvm_bench.coverage import TIERS, CellClass, CoverageMap, FloorPlan

ROBOT_RADIUS_M = 0.2


def walkable_components(plan: FloorPlan, cell_size: float = 0.05):
    """Per floor: labels of the 4-connected components of the cells a disc of ROBOT_RADIUS_M fits in."""
    m = CoverageMap(plan, cell_size=cell_size)
    r = int(round(ROBOT_RADIUS_M / cell_size))
    disc = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    out = []
    for f in range(plan.num_floors):
        free = (m.classes[f] == CellClass.FLOOR) | (m.classes[f] == CellClass.RAMP)
        fits = ndimage.binary_erosion(free, structure=disc)
        out.append(ndimage.label(fits)[0])
    return m, out


@pytest.mark.parametrize("tier", list(TIERS))
def test_generated_plans_have_the_advertised_rooms_and_floors_and_are_connected(tier):
    spec = TIERS[tier]
    for seed in range(4):
        p = FloorPlan.generate(tier, seed)
        assert p.num_floors == spec.num_floors and p.tier == tier and p.seed == seed
        assert p.num_rooms == spec.num_floors * spec.rooms_per_floor
        assert p.rooms_per_floor() == [spec.rooms_per_floor] * spec.num_floors
        assert p.is_connected()
        for i in p.room_indices("room"):
            x0, y0, x1, y1 = p.rooms[i].rect
            assert 2.5 - 1e-6 <= min(x1 - x0, y1 - y0) and max(x1 - x0, y1 - y0) <= 6.0 + 1e-6
        # connected for a robot: every room's interior lies in the one component of its floor, and
        # the ramp's two ends are in the components of its floors
        m, labels = walkable_components(p)
        for f in range(p.num_floors):
            ids = set()
            for i in p.room_indices(kind=None, floor=f):
                cx, cy = p.sample_point(i, np.random.default_rng(i), margin=0.4)
                row, col = m.world_to_cell(cx, cy)
                ids.add(int(labels[f][row, col]))
            assert len(ids) == 1 and 0 not in ids, f"{tier} seed {seed} floor {f}: rooms in components {ids}"
        for rp in p.ramps:
            (lx, ly), (hx, hy) = rp.end_points()
            assert labels[rp.floor_low][m.world_to_cell(lx, ly + 0.3)] > 0
            assert labels[rp.floor_high][m.world_to_cell(hx, hy - 0.3)] > 0


@pytest.mark.parametrize("tier", list(TIERS))
def test_same_seed_same_plan(tier):
    assert FloorPlan.generate(tier, 7).to_dict() == FloorPlan.generate(tier, 7).to_dict()
    assert FloorPlan.generate(tier, 7).to_dict() != FloorPlan.generate(tier, 8).to_dict()


def test_unknown_tier_lists_the_valid_ones():
    with pytest.raises(ValueError) as e:
        FloorPlan.generate("3F99R-insane", 0)
    assert "3F99R-insane" in str(e.value)
    for t in TIERS:
        assert t in str(e.value)


def test_json_round_trip(tmp_path):
    p = FloorPlan.generate("2F18R-hard", 3)
    p.save(tmp_path / "plan.json")
    q = FloorPlan.load(tmp_path / "plan.json")
    assert q.to_dict() == p.to_dict()
    assert q == p
    with pytest.raises(ValueError, match="floor-plan dict"):
        FloorPlan.from_dict({"hello": 1})


def test_hard_plan_ramp_geometry():
    p = FloorPlan.generate("2F18R-hard", 0)
    assert len(p.ramps) == 1
    rp = p.ramps[0]
    assert (rp.floor_low, rp.floor_high) == (0, 1)
    assert 5.0 < rp.slope_deg(p.floor_height) < 20.0
    assert p.rooms[rp.rooms[0]].kind == p.rooms[rp.rooms[1]].kind == "stairwell"
    assert rp.rooms[1] in p.room_graph()[rp.rooms[0]]
    (lx, ly), (hx, hy) = rp.end_points()
    assert p.surface_z(lx, ly, 0) == pytest.approx(0.0)
    assert p.surface_z(hx, hy, 1) == pytest.approx(p.floor_height)
    mx, my = (lx + hx) / 2, (ly + hy) / 2
    assert p.surface_z(mx, my, 0) == pytest.approx(p.floor_height / 2)
    # the wedge's top face is the walking surface
    v = p.ramp_vertices(0)
    assert v[:, 2].min() == pytest.approx(0.0) and v[:, 2].max() == pytest.approx(p.floor_height)
    m = p.mesh()
    assert m.bounds[1][2] == pytest.approx(p.floor_height + p.wall_height)
    assert m.bounds[0][2] == pytest.approx(-p.slab_thickness)
    # no floor slab over the stairwell of the upper floor (the hole the ramp comes up through)
    fb = p.floor_boxes()
    x0, y0, x1, y1 = p.rooms[rp.rooms[1]].rect
    over = (fb[:, 0] < x1 - 1e-6) & (fb[:, 3] > x0 + 1e-6) & (fb[:, 1] < y1 - 1e-6) & (fb[:, 4] > y0 + 1e-6)
    assert not np.any(over & (fb[:, 5] > 1.0))


def test_room_queries():
    p = FloorPlan.generate("1F9R-medium", 5)
    rng = np.random.default_rng(0)
    rooms = p.room_indices()
    pts = np.array([p.sample_point(r, rng, margin=0.3) for r in rooms])
    assert np.array_equal(p.room_at(pts[:, 0], pts[:, 1], 0), np.array(rooms))
    assert p.room_at(-5.0, -5.0, 0) == -1
    hops = p.room_hops()
    assert (hops >= 0).all() and (np.diag(hops) == 0).all() and (hops == hops.T).all()
    for d in p.doors:
        assert d.rooms[0] in p.room_graph()[d.rooms[1]]


def test_from_rectangles_auto_doors_and_explicit_doors():
    auto = FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3), (0, 3, 7, 6)])
    assert auto.is_connected() and len(auto.doors) == 3
    d = FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3)], doors=[(4.02, 1.5)])
    assert d.doors[0].normal == "x" and d.doors[0].x == 4.0 and d.doors[0].rooms == (0, 1)
    with pytest.raises(ValueError, match="cannot be reached"):
        FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3)], doors=None)
    with pytest.raises(ValueError, match="not on an edge"):
        FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3)], doors=[(2.0, 1.5)])
    with pytest.raises(ValueError, match="x0 < x1"):
        FloorPlan.from_rectangles([(0, 0, -4, 3)])


def test_from_occupancy_reproduces_the_free_area():
    cs = 0.1
    g = np.ones((40, 60), dtype=np.uint8)
    g[1:-1, 1:30] = 0  # room A: 29 x 38 cells
    g[1:-1, 31:-1] = 0  # room B: 28 x 38 cells
    g[18:22, 30] = 0  # a 0.4 m doorway
    p = FloorPlan.from_occupancy(g, cs, origin=(1.0, 2.0))
    assert p.num_rooms == 1  # joined by the doorway: one free component
    m = CoverageMap(p, cell_size=cs)
    assert m.total_area_m2 == pytest.approx((g == 0).sum() * cs * cs)
    g[18:22, 30] = 1
    with pytest.raises(ValueError, match="cannot be reached"):  # two rooms, no way between them
        FloorPlan.from_occupancy(g, cs)
    g[1:-1, 31:-1] = 1  # fill room B: room A alone
    p2 = FloorPlan.from_occupancy(g, cs)
    assert p2.num_rooms == 1
    m2 = CoverageMap(p2, cell_size=cs)
    m2.reveal(1.5, 2.0, 0.0, fov_deg=360.0, max_range=10.0)  # inside room A
    assert m2.revealed_area_m2 == pytest.approx(29 * 38 * cs * cs, rel=1e-6)
    with pytest.raises(ValueError, match="no enclosed free region"):
        FloorPlan.from_occupancy(np.zeros((5, 5)), 0.1)
