"""Map images and episode records: colour table, floors side by side, trajectory, PNG and GIF files."""

import json
import math

import imageio.v3 as iio
import numpy as np
import pytest

from cvm_bench.coverage import CoverageMap, FloorPlan
from cvm_bench.coverage.pictures import coverage_image, episode_gif, episode_image
from cvm_bench.coverage.render import COLORS, Display, map_image, save_png


def colour_count(img, cls):
    return int(np.all(img == COLORS[cls], axis=-1).sum())


def test_image_colours_follow_the_map():
    m = CoverageMap(FloorPlan.single_room(4.0, 4.0))
    img0 = map_image(m.classes, m.revealed, m.origin, m.cell_size, scale=1)
    assert img0.dtype == np.uint8 and img0.shape == (*m.shape, 3)
    assert colour_count(img0, Display.FLOOR_SEEN) == 0
    assert colour_count(img0, Display.FLOOR_UNSEEN) == 80 * 80
    m.reveal(2.0, 2.0, 0.0, fov_deg=360.0, max_range=10.0)
    img1 = coverage_image(m, scale=2)
    assert img1.shape == (2 * m.shape[0], 2 * m.shape[1], 3)
    assert colour_count(img1, Display.FLOOR_SEEN) == 4 * 80 * 80
    # +y is up: a path along the bottom wall (small y) is drawn in the lower half of the image
    img2 = coverage_image(m, scale=1, trajectory=[[0.5, 0.3, 0.0, 0], [3.5, 0.3, 0.0, 0]])
    rows = np.nonzero(np.all(img2 == COLORS[Display.PATH], axis=-1))[0]
    assert rows.size >= 55 and rows.min() > img2.shape[0] * 0.8


def record_for(plan: FloorPlan, steps: int = 40):
    # drive along the room centres of floor 0, turning on the spot
    rng = np.random.default_rng(0)
    rooms = plan.room_indices(floor=0)[:3]
    traj = []
    for r in rooms:
        x, y = plan.sample_point(r, rng)
        for k in range(steps // len(rooms)):
            traj.append([x, y, -math.pi + 2 * math.pi * k / (steps // len(rooms)), 0])
    return {"task": "test", "plan": plan.to_dict(), "trajectory": traj, "start": [traj[0][0], traj[0][1], 0],
            "goal": [traj[-1][0], traj[-1][1], plan.num_floors - 1], "coverage": 0.0, "revealed_area_m2": 0.0,
            "success": False, "fov_deg": 90.0, "max_range": 5.0, "cell_size": 0.05}


def test_episode_image_replays_the_reveal_and_draws_floors_side_by_side(tmp_path):
    plan = FloorPlan.generate("2F18R-hard", 4)
    rec = json.loads(json.dumps(record_for(plan)))  # as stored on disk
    m = CoverageMap(plan)
    t = np.asarray(rec["trajectory"])
    for x, y, yaw, f in t:
        m.reveal(x, y, yaw, floor=int(f))
    img = episode_image(rec, scale=1)
    h, w = m.shape
    assert img.shape == (h, 2 * w + 6, 3)  # two floors and a 6-cell separator
    # every seen floor cell is drawn as seen, unless a marker or the path covers it
    seen = colour_count(img, Display.FLOOR_SEEN)
    assert 0.9 * m.revealed_area_m2 / 0.05**2 <= seen <= m.revealed_area_m2 / 0.05**2
    for cls in (Display.START, Display.GOAL, Display.ROBOT):
        assert colour_count(img, cls) > 0
    # the goal is on floor 1: drawn right of the separator
    cols = np.nonzero(np.all(img == COLORS[Display.GOAL], axis=-1))[1]
    assert cols.min() > w + 6
    path = save_png(img, tmp_path / "map.png")
    assert np.array_equal(iio.imread(path), img)
    with pytest.raises(ValueError, match="uint8"):
        save_png(img.astype(np.float32), tmp_path / "bad.png")


def test_episode_gif_has_growing_coverage(tmp_path):
    plan = FloorPlan.generate("1F6R-easy", 1)
    out = episode_gif(record_for(plan), tmp_path / "ep.gif", num_frames=5, fps=5.0, scale=1)
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 5 and frames.shape[-1] in (3, 4)
    seen = [colour_count(f[..., :3], Display.FLOOR_SEEN) for f in frames]
    assert seen == sorted(seen) and seen[-1] > seen[0]
    with pytest.raises(ValueError, match="lacks 'plan'"):
        episode_image({"trajectory": []})


@pytest.mark.parametrize("poses", [0, 1])
def test_episode_gif_of_an_episode_of_0_or_1_poses_is_one_frame(tmp_path, poses):
    plan = FloorPlan.generate("1F6R-easy", 1)
    rec = record_for(plan)
    rec = {**rec, "trajectory": rec["trajectory"][:poses]}
    frames = iio.imread(episode_gif(rec, tmp_path / "ep.gif", num_frames=5, scale=1), index=None)
    assert frames.shape[0] == 1 and np.array_equal(frames[0][..., :3], episode_image(rec, scale=1))


def test_from_record_rebuilds_the_map_of_the_replayed_trajectory():
    plan = FloorPlan.generate("1F6R-easy", 2)
    rec = record_for(plan)
    m = CoverageMap(plan)
    for x, y, yaw, f in rec["trajectory"][:10]:
        m.reveal(x, y, yaw, floor=int(f))
    part = CoverageMap.from_record(rec, steps=10)
    assert np.array_equal(part.revealed, m.revealed) and part.fraction == pytest.approx(m.fraction)
    full = CoverageMap.from_record(rec)
    assert full.fraction > part.fraction
    # a map copied out of a batch through the public fog state equals the original
    from cvm_bench.coverage import make_coverage
    b = make_coverage([FloorPlan.single_room(3.0, 3.0), plan])
    b.load_fog_state(1, full.batch.fog_state(0))
    assert np.array_equal(CoverageMap.of_env(b, 1).revealed, full.revealed) and b.fraction[1] == pytest.approx(full.fraction)
    with pytest.raises(ValueError, match="non-finite"):
        CoverageMap.from_record({**rec, "trajectory": [[float("nan"), 0.0, 0.0, 0]]})


def test_episode_picture_has_title_legend_scale_bar_and_a_readable_size(tmp_path):
    from cvm_bench.coverage.pictures import episode_picture, episode_title
    from cvm_bench.suites import maps

    plan = FloorPlan.generate("1F6R-easy", 1)
    rec = {**record_for(plan), "task": "CVM-RoomCoverage-Easy-v1", "coverage": 0.4567}
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "episode_003.json").write_text(json.dumps(rec))
    (run / "config.json").write_text(json.dumps({"method": "cvm", "task": rec["task"]}))
    _, loaded = maps.load_episode(run, 3)
    assert loaded["method"] == "cvm" and loaded["episode"] == 3
    assert episode_title(loaded) == "CVM-RoomCoverage-Easy-v1  ·  cvm  ·  episode 3  ·  coverage 45.7%"
    img = episode_picture(loaded)
    assert img.dtype == np.uint8 and 700 <= max(img.shape[:2]) <= 1100  # about 800 px
    plain = episode_image(loaded, scale=1)
    top, bottom = img[:40], img[-60:]
    assert (top.sum(-1) < 200).sum() > 200  # dark title text above the map
    for cls in (Display.START, Display.GOAL, Display.PATH, Display.FLOOR_SEEN, Display.FLOOR_UNSEEN):
        assert colour_count(bottom, cls) > 20, cls  # a legend swatch of each
    assert colour_count(img, Display.FLOOR_SEEN) > 0.9 * colour_count(plain, Display.FLOOR_SEEN) * 4  # map >= 2x
    dark = np.all(bottom < 40, axis=-1)
    def longest_run(row):
        edges = np.flatnonzero(np.diff(np.r_[0, row, 0].astype(int)))  # starts and ends of the dark runs
        return int((edges[1::2] - edges[::2]).max())

    run_len = max(longest_run(row) for row in dark if row.any())
    assert run_len >= 0.1 * img.shape[1]  # the scale bar: a long dark horizontal run
    out = maps.write_map(loaded, tmp_path / "map.png")
    assert np.array_equal(iio.imread(out), img)
