"""Bad floor plans are refused with a ValueError naming what is wrong (one test per class of error)."""

import json
import math

import numpy as np
import pytest

from cvm_bench.coverage import CoverageMap, Door, FloorPlan, Room, make_coverage


def good_dict():
    return FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3)]).to_dict()


def test_zero_rooms():
    with pytest.raises(ValueError, match="at least one room"):
        FloorPlan(rooms=())
    with pytest.raises(ValueError, match="at least one room"):
        FloorPlan.from_rectangles([])
    with pytest.raises(ValueError, match="at least one room"):
        FloorPlan.from_dict({**good_dict(), "rooms": [], "doors": []})


def test_overlapping_rooms():
    with pytest.raises(ValueError, match=r"rooms 0 \(room_0\) and 1 \(room_1\) overlap on floor 0"):
        FloorPlan.from_rectangles([(0, 0, 4, 4), (3, 0, 7, 4)])
    # the same rectangles on two floors do not overlap
    FloorPlan.from_rectangles([(0, 0, 0, 4, 4), (1, 0, 0, 4, 4)], doors=None,
                              ramps=[{"rect": (0.5, 1, 1.5, 3.5), "axis": "y", "ascent": 1, "floor_low": 0,
                                      "floor_high": 1, "rooms": (0, 1)}])


def test_rooms_not_connected_by_doors():
    with pytest.raises(ValueError, match=r"rooms 1 \(room_1\) cannot be reached from room 0"):
        FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3)], doors=None)
    d = good_dict()
    d["doors"] = []
    with pytest.raises(ValueError, match="cannot be reached"):
        FloorPlan.from_dict(d)
    with pytest.raises(ValueError, match="cannot be reached"):  # two floors without a ramp
        FloorPlan.from_rectangles([(0, 0, 0, 4, 4), (1, 0, 0, 4, 4)])


def test_plan_not_enclosed_by_walls():
    room = Room(0, ((0.0, 0.0, 4.0, 4.0),), "room", "a")
    FloorPlan(rooms=(room,))  # walls on every edge: closed
    with pytest.raises(ValueError, match="not enclosed by walls: floor 0 is open to the outside from room 0"):
        FloorPlan(rooms=(room,), doors=(Door(0, 0.0, 2.0, 1.0, "x", (0, 0)),))  # a door in the outer wall
    g = np.ones((20, 20), np.uint8)
    g[1:-1, 1:-1] = 0
    g[5:8, 0] = 0  # a gap in the border wall
    with pytest.raises(ValueError, match="not enclosed"):
        FloorPlan.from_occupancy(g, 0.1, exclude_border=False)
    g[5:8, 0] = 1
    assert FloorPlan.from_occupancy(g, 0.1, exclude_border=False).num_rooms == 1


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "3", None, True])
def test_non_finite_or_non_positive_sizes(bad):
    with pytest.raises(ValueError, match="width"):
        FloorPlan.single_room(bad, 3.0)
    for field in ("floor_height", "wall_thickness", "slab_thickness"):
        with pytest.raises(ValueError, match=field):
            FloorPlan.from_rectangles([(0, 0, 4, 3)], **{field: bad})
    for make in (lambda: CoverageMap(FloorPlan.single_room(3.0, 3.0), cell_size=bad),
                 lambda: make_coverage([FloorPlan.single_room(3.0, 3.0)], cell_size=bad),
                 lambda: make_coverage([FloorPlan.single_room(3.0, 3.0)], cell_size=bad, device="cpu"),
                 lambda: FloorPlan.from_occupancy(np.ones((5, 5)), bad),
                 lambda: FloorPlan.single_room(3.0, 3.0).cell_classes(bad, (0.0, 0.0), (4, 4))):
        with pytest.raises(ValueError, match="cell_size"):
            make()
    if bad not in (0.0, -1.0):
        with pytest.raises(ValueError, match="rectangle"):
            FloorPlan.from_rectangles([(0, 0, bad, 3)])


def test_door_width_and_slab_thickness():
    with pytest.raises(ValueError, match="door 0 width"):
        FloorPlan.from_rectangles([(0, 0, 4, 3), (4, 0, 7, 3)], doors=[(4.0, 1.5)], door_width=-0.5)
    with pytest.raises(ValueError, match="slab_thickness 3.0 m must be below floor_height"):
        FloorPlan.from_rectangles([(0, 0, 4, 3)], slab_thickness=3.0)


def test_malformed_json_names_the_file(tmp_path):
    bad = tmp_path / "plan.json"
    bad.write_text('{"rooms": [')
    with pytest.raises(ValueError, match=r"plan\.json: malformed JSON"):
        FloorPlan.load(bad)
    with pytest.raises(ValueError, match=r"missing\.json: cannot read"):
        FloorPlan.load(tmp_path / "missing.json")
    bad.write_text(json.dumps({**good_dict(), "num_floors": "two"}))
    with pytest.raises(ValueError, match=r"plan\.json: floor plan: 'num_floors' must be an integer, got 'two'"):
        FloorPlan.load(bad)


@pytest.mark.parametrize("where, key, value, message", [
    ("plan", "num_floors", 1.5, "'num_floors' must be an integer"),
    ("plan", "floor_height", "tall", "'floor_height' must be a finite number"),
    ("plan", "rooms", "all", "'rooms' must be a list"),
    ("room", "floor", "0", r"rooms\[0\]: 'floor' must be an integer"),
    ("room", "kind", 3, r"rooms\[0\]: 'kind' must be a string"),
    ("room", "kind", "garage", "kind 'garage'; valid kinds"),
    ("room", "rects", [[0, 0, "4", 3]], "rectangle"),
    ("door", "width", None, r"doors\[0\]: 'width' must be a finite number"),
    ("door", "normal", "z", "normal 'z' is not one of"),
    ("door", "rooms", [0, 9], "joins rooms"),
])
def test_wrongly_typed_fields(where, key, value, message):
    d = good_dict()
    target = {"plan": d, "room": d["rooms"][0], "door": d["doors"][0]}[where]
    target[key] = value
    with pytest.raises(ValueError, match=message):
        FloorPlan.from_dict(d)


def test_wrongly_typed_parts_built_in_python():
    with pytest.raises(ValueError, match="rooms\\[0\\] is a tuple, not a Room"):
        FloorPlan(rooms=((0, 0, 4, 4),))
    with pytest.raises(ValueError, match="room 0 is on floor 0.5"):
        FloorPlan(rooms=(Room(0.5, ((0.0, 0.0, 4.0, 4.0),)),))
    with pytest.raises(ValueError, match="seed must be an integer"):
        FloorPlan(rooms=(Room(0, ((0.0, 0.0, 4.0, 4.0),)),), seed="7")
