"""Coverage maps against areas computed with a pencil (paper eq. 28), on every backend: the numpy
reference, its C kernels (NativeCoverage), the torch path (exact and dense enumeration)."""

import math

import numpy as np
import pytest

from cvm_bench.coverage import CoverageMap, FloorPlan, NativeCoverage, ReferenceCoverage, make_coverage


@pytest.fixture(scope="module")
def square():
    return FloorPlan.single_room(4.0, 4.0)


class TorchMap:
    """CoverageMap's interface over the torch path (one env), so the pencil tests hold on both paths."""

    def __init__(self, plan, dense=False, **kw):
        import torch

        self.torch = torch
        self.b = make_coverage([plan], device="cpu", dense=dense, **kw)
        self.plan, self.cell_size, self.origin = plan, self.b.cell_size, tuple(self.b.origins[0])
        f, (h, w) = plan.num_floors, self.b.shapes[0]
        self.classes = self.b.classes[0, :f, :h, :w].numpy()
        self._crop = (f, h, w)

    def reveal(self, x, y, yaw, fov_deg=None, max_range=None, floor=0):
        t = self.torch.tensor
        return float(self.b.reveal(t([x]), t([y]), t([yaw]), t([floor]), fov_deg=fov_deg, max_range=max_range)[0])

    @property
    def revealed(self):
        f, h, w = self._crop
        return self.b.revealed[0, :f, :h, :w].numpy()

    fraction = property(lambda self: float(self.b.fraction[0]))
    revealed_area_m2 = property(lambda self: float(self.b.revealed_area_m2[0]))
    total_area_m2 = property(lambda self: float(self.b.total_area_m2[0]))


@pytest.fixture(params=["reference", "native", "torch", "torch-dense"])
def Map(request):
    """The map class under test: the numpy reference, with its C kernels, or the torch path (exact or
    dense enumeration)."""
    if request.param in ("reference", "native"):
        native = request.param == "native"

        def make(plan, **kw):
            m = CoverageMap(plan, native=native, **kw)
            assert type(m.batch) is (NativeCoverage if native else ReferenceCoverage)
            return m

        return make
    return lambda plan, **kw: TorchMap(plan, dense=request.param == "torch-dense", **kw)


@pytest.fixture(params=[False, True], ids=["reference", "native"])
def native(request):
    """Whether the host backend under test runs its C kernels (NativeCoverage) or is the plain reference."""
    return request.param


def two_rooms(doors):
    # partition rectangles; walls 0.1 m thick centred on their edges, so the free interiors are
    # A = [0.05, 3.95] x [0.05, 3.95] and B = [4.05, 7.95] x [0.05, 3.95]
    return FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4)], doors=doors, door_width=1.0)


def test_single_room_floor_area_is_its_interior(Map, square):
    assert Map(square).total_area_m2 == pytest.approx(16.0)


def test_full_circle_beyond_the_corners_sees_everything(Map, square):
    m = Map(square)
    new = m.reveal(2.0, 2.0, 0.0, fov_deg=360.0, max_range=3.0)
    assert m.fraction == pytest.approx(1.0, abs=1e-3)
    assert new == pytest.approx(m.revealed_area_m2)


@pytest.mark.parametrize("xy", [(2.0, 2.0), (2.013, 1.971)])
def test_quarter_fov_facing_x_sees_a_quarter(Map, square, xy):
    m = Map(square)
    m.reveal(*xy, 0.0, fov_deg=90.0, max_range=10.0)
    # the triangle from the sensor to the east wall: (4 - x)^2 of 16 m^2
    assert m.fraction == pytest.approx((4 - xy[0]) ** 2 / 16.0, abs=0.01)  # cell-centre sampling of the edges


@pytest.mark.parametrize("r", [0.8, 1.5])
def test_short_range_sees_a_quarter_disc(Map, square, r):
    m = Map(square)
    m.reveal(2.0, 2.0, 0.3, fov_deg=90.0, max_range=r)
    assert m.fraction == pytest.approx((math.pi * r * r / 4) / 16.0, rel=0.02)


def test_closed_wall_hides_the_room_behind_it(Map):
    # A and B share a closed wall; both open onto a corridor C above them, through doors on one line y = 4:
    # no straight line from inside A passes both doors, so nothing of B can be seen from A
    plan = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4), (0, 4, 8, 5.5)], doors=[(0.8, 4.0), (7.2, 4.0)],
                                     door_width=1.0)
    m = Map(plan)
    m.reveal(2.0, 2.0, 0.0, fov_deg=360.0, max_range=10.0)
    rows, cols = np.nonzero(m.revealed[0] & (m.classes[0] == 1))
    x = m.origin[0] + (cols + 0.5) * m.cell_size
    y = m.origin[1] + (rows + 0.5) * m.cell_size
    assert not np.any((x > 4.05) & (y < 3.95))  # nothing of B
    assert ((x < 3.95) & (y < 3.95)).sum() * m.cell_size**2 == pytest.approx(3.9 * 3.9, rel=1e-3)  # all of A
    assert (y > 4.05).any()  # and some of C through A's door


def test_doorway_reveals_only_the_visible_wedge(Map):
    plan = two_rooms(doors=[(4.0, 2.0)])
    m = Map(plan)
    m.reveal(2.0, 2.0, 0.0, fov_deg=90.0, max_range=10.0)
    rows, cols = np.nonzero(m.revealed[0] & (m.classes[0] == 1))
    x = m.origin[0] + (cols + 0.5) * m.cell_size
    y = m.origin[1] + (rows + 0.5) * m.cell_size
    in_b = x > 4.05
    # rays from (2, 2) pass the 1 m opening of the 0.1 m wall at x = 4 iff |slope| <= 0.5 / 2.05
    s = 0.5 / 2.05
    wedge_area = s * ((7.95 - 2) ** 2 - (4.05 - 2) ** 2)
    assert in_b.sum() * m.cell_size**2 == pytest.approx(wedge_area, rel=0.03)
    assert not np.any(np.abs(y[in_b] - 2.0) > s * (x[in_b] - 2.0) + 2 * m.cell_size)
    # and the 90 deg triangle in room A: (3.95 - 2)^2
    assert (~in_b & (x < 3.95)).sum() * m.cell_size**2 == pytest.approx(1.95**2, rel=0.02)


def test_coverage_is_monotone_and_reveal_returns_the_increment(native):
    plan = FloorPlan.generate("1F6R-easy", 0)
    m = CoverageMap(plan, native=native)
    rng = np.random.default_rng(0)
    prev = 0.0
    for _ in range(20):
        room = int(rng.choice(plan.room_indices()))
        x, y = plan.sample_point(room, rng)
        before = m.revealed.copy()
        new = m.reveal(x, y, rng.uniform(-math.pi, math.pi))
        assert m.revealed_area_m2 == pytest.approx(prev + new)
        assert m.fraction >= prev / m.total_area_m2 - 1e-12
        assert np.all(m.revealed[before])  # nothing is ever un-revealed
        prev = m.revealed_area_m2
    assert 0.0 < m.fraction <= 1.0


def test_batched_with_n_different_plans_matches_single_maps(square, native):
    plans = [square, FloorPlan.single_room(3.0, 5.0), FloorPlan.generate("2F18R-hard", 1),
             FloorPlan.generate("1F9R-medium", 2)]
    n = len(plans)
    b = make_coverage(plans, fov_deg=90.0, max_range=5.0, native=native)
    rng = np.random.default_rng(1)
    singles = [CoverageMap(p, native=native) for p in plans]
    for _ in range(3):
        rooms = [int(rng.choice(p.room_indices())) for p in plans]
        pts = [p.sample_point(r, rng) for p, r in zip(plans, rooms)]
        floors = np.array([p.rooms[r].floor for p, r in zip(plans, rooms)])
        x, y = np.array([q[0] for q in pts]), np.array([q[1] for q in pts])
        yaw = rng.uniform(-math.pi, math.pi, n)
        new = b.reveal(x, y, yaw, floors)
        assert new.shape == (n,) and new.dtype == np.float32
        for i in range(n):
            assert singles[i].reveal(x[i], y[i], yaw[i], floor=int(floors[i])) == pytest.approx(float(new[i]), abs=1e-6)
    for i in range(n):
        assert singles[i].fraction == pytest.approx(float(b.fraction[i]))
        assert singles[i].revealed_area_m2 == pytest.approx(float(b.revealed_area_m2[i]))
    assert b.fraction_per_floor.shape == (n, 2)
    assert np.isnan(b.fraction_per_floor[0, 1]) and not np.isnan(b.fraction_per_floor[2, 1])


def test_reveal_poses_equals_sequential_reveals_and_reset_clears_one_env(native):
    plan = FloorPlan.generate("1F6R-easy", 3)
    rng = np.random.default_rng(2)
    pts = np.array([plan.sample_point(int(rng.choice(plan.room_indices())), rng) for _ in range(12)])
    yaw = rng.uniform(-math.pi, math.pi, 12)
    seq = CoverageMap(plan, native=native)
    for (x, y), a in zip(pts, yaw):
        seq.reveal(x, y, a)
    b = make_coverage([plan, plan], native=native)
    area = b.reveal_poses(np.zeros(12, int), pts[:, 0], pts[:, 1], yaw)
    assert area[0] == pytest.approx(seq.revealed_area_m2) and area[1] == 0.0
    assert np.array_equal(b.revealed[0], seq.revealed)
    b.reveal(pts[:2, 0], pts[:2, 1], yaw[:2])
    b.reset([0])
    assert b.revealed_area_m2[0] == 0.0 and b.revealed_area_m2[1] > 0.0 and not b.revealed[0].any()
    assert np.array_equal(b.revealed_env(1), b.revealed[1])
    assert np.array_equal(b.unseen_floor_env(1), b.floor_mask[1] & ~b.revealed[1])


def test_torch_inputs_give_torch_outputs_and_bad_inputs_raise(square, native):
    import torch
    b = make_coverage([square, square], native=native)
    new = b.reveal(torch.tensor([2.0, 1.0]), torch.tensor([2.0, 1.0]), torch.tensor([0.0, 1.0]),
                   torch.zeros(2, dtype=torch.long))
    assert isinstance(new, torch.Tensor) and new.shape == (2,) and bool((new > 0).all())
    with pytest.raises(ValueError, match="floor 1"):
        b.reveal(np.array([2.0, 2.0]), np.array([2.0, 2.0]), np.zeros(2), np.array([0, 1]))
    with pytest.raises(ValueError, match="non-finite"):
        b.reveal(np.array([np.nan, 2.0]), np.array([2.0, 2.0]), np.zeros(2))
    with pytest.raises(ValueError, match="shape"):
        b.reveal(np.array([2.0]), np.array([2.0]), np.zeros(1))
    with pytest.raises(ValueError, match="fov_deg"):
        CoverageMap(square).reveal(2.0, 2.0, 0.0, fov_deg=400.0)


def test_set_plans_replaces_one_env_and_keeps_the_others_maps(square, native):
    import torch
    b = make_coverage([square, square], native=native)
    b.reveal(np.array([2.0, 1.0]), np.array([2.0, 1.0]), np.zeros(2))
    kept = b.revealed[1].copy()
    big = FloorPlan.generate("2F18R-hard", 0)  # larger grid and two floors: the arrays grow
    b.set_plans([big], env_idx=torch.tensor([0]))
    assert b.revealed_area_m2[0] == 0.0 and b.total_area_m2[0] == pytest.approx(CoverageMap(big).total_area_m2)
    h, w = kept.shape[1:]
    assert np.array_equal(b.revealed[1, :1, :h, :w], kept) and b.revealed_area_m2[1] > 0
    x, y = big.sample_point(big.room_indices(floor=1)[0], np.random.default_rng(0))
    new = b.reveal(np.array([x, 1.0]), np.array([y, 1.0]), np.zeros(2), np.array([1, 0]))
    assert new[0] > 0 and b.fraction_per_floor[0, 1] > 0 and b.fraction_per_floor[0, 0] == 0


def test_coverage_map_reveals_with_the_sensor_it_was_built_with(square, native):
    # reveal() without fov_deg / max_range uses the constructor's, not 90 deg / 5 m of its own
    wide = CoverageMap(square, fov_deg=360.0, max_range=3.0, native=native)
    wide.reveal(2.0, 2.0, 0.0)
    assert wide.fraction == pytest.approx(1.0, abs=1e-3)  # all round, past the corners: everything
    short = CoverageMap(square, fov_deg=90.0, max_range=1.0, native=native)
    short.reveal(2.0, 2.0, 0.0)
    assert short.fraction == pytest.approx((math.pi / 4) / 16.0, rel=0.03)  # a quarter disc of radius 1 m
    short.reveal(2.0, 2.0, math.pi, max_range=1.5)  # an argument still overrides the map's sensor
    assert short.fraction == pytest.approx((math.pi / 4 + math.pi * 1.5**2 / 4) / 16.0, rel=0.03)
