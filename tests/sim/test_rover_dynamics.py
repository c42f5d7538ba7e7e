"""The torch rover (cvm_bench.sim.rover_dynamics) against the ManiSkill rover on PhysX's CPU sim, and its batch API.

Each tier's ManiSkill env (fixed layout seed, ``se2_vel`` control: the discrete actions are rows of
DISCRETE_ACTIONS) records 100-step segments from known starts: random waypoints in the largest room (free
space), held random actions and the scripted explorer from an episode start, a slide along a long wall and,
on Hard, the ramp up and down. The model replays each segment's commands open loop from the segment's first
state. A segment is "walls" where the ManiSkill body came within 3 mm of a wall box, else "free".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.sim.rover_dynamics import RoverDynamics
from cvm_bench.tasks.rover_spec import DISCRETE_ACTIONS, MAX_ANGULAR, MAX_LINEAR, ROVER_HEIGHT, ROVER_RADIUS

TIERS = {"Easy": 11, "Medium": 12, "Hard": 3}  # tier -> layout_seed


pytestmark = pytest.mark.usefixtures("one_torch_thread")
SCALE = np.array([MAX_LINEAR, MAX_ANGULAR], np.float32)


def _record(env, policy, steps):
    agent = env.unwrapped.agent
    robot = agent.robot
    state = [torch.cat([agent.world_qpos()[0], robot.get_qvel()[0]]).numpy().copy()]
    cmd = []
    for t in range(steps):
        a = np.asarray(policy(t), np.float32)
        env.step(a[None])
        cmd.append(a * SCALE)
        state.append(torch.cat([agent.world_qpos()[0], robot.get_qvel()[0]]).numpy().copy())
    return np.array(state), np.array(cmd)


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _near_wall(plan, q):
    b = plan.wall_boxes()
    gap = np.maximum(np.maximum(b[None, :, :2] - q[:, None, :2], q[:, None, :2] - b[None, :, 3:5]), 0)
    at = (b[None, :, 2] < q[:, None, 2] + ROVER_HEIGHT) & (b[None, :, 5] > q[:, None, 2] + 0.01)
    return bool((np.where(at, np.linalg.norm(gap, axis=-1), np.inf) < ROVER_RADIUS + 0.003).any())


def _largest_rect(plan):
    """(x0, y0, x1, y1) of the largest rectangle of a ground-floor room."""
    return max((q for i in plan.room_indices(floor=0) for q in plan.rooms[i].rects),
               key=lambda q: (q[2] - q[0]) * (q[3] - q[1]))


def _wander(agent, rect, rng):
    """A policy of discrete actions toward random waypoints in ``rect``: turn in place when off by > 0.6 rad, arc
    when off by > 0.2, else forward; now and then a stop or a step back (held 2 steps)."""
    state = dict(goal=None, hold=0, a=0)

    def policy(t):
        x, y, _, yaw = agent.world_qpos()[0].tolist()
        if state["hold"] > 0:
            state["hold"] -= 1
            return DISCRETE_ACTIONS[state["a"]]
        if state["goal"] is None or math.hypot(state["goal"][0] - x, state["goal"][1] - y) < 0.2:
            state["goal"] = (rng.uniform(rect[0], rect[2]), rng.uniform(rect[1], rect[3]))
        if rng.random() < 0.08:
            state["hold"], state["a"] = 1, int(rng.choice([0, 2]))
            return DISCRETE_ACTIONS[state["a"]]
        err = (math.atan2(state["goal"][1] - y, state["goal"][0] - x) - yaw + math.pi) % (2 * math.pi) - math.pi
        a = (3 if err > 0 else 4) if abs(err) > 0.6 else ((5 if err > 0 else 6) if abs(err) > 0.2 else 1)
        return DISCRETE_ACTIONS[a]
    return policy


_wall_yaw = math.pi - 0.5  # heading -x and +y: into a wall above the body, then along it


def _wall_start(plan):
    """(x, y) 0.2 m below the longest ground-floor wall with room below it, 0.5 m from its right end."""
    boxes = plan.wall_boxes(floor=0)
    for x0, y0, _, x1, _, _ in sorted(boxes, key=lambda b: b[0] - b[3]):  # the longest along x first
        x, y = x1 - 0.5, y0 - ROVER_RADIUS - 0.2
        gap = np.maximum(np.maximum(boxes[:, :2] - (x, y), (x, y) - boxes[:, 3:5]), 0)
        if x1 - x0 > 3.0 and plan.room_at(x, y, 0) >= 0 and np.linalg.norm(gap, axis=1).min() > ROVER_RADIUS + 0.1:
            return x, y
    raise AssertionError("no long wall with a room below it")


@pytest.fixture(scope="module", params=list(TIERS))
def recorded(request):
    """(tier, plan, {segment name: (states (T+1, 8), commands (T, 2))}) of one tier's ManiSkill env."""
    import gymnasium as gym

    import cvm_bench  # noqa: F401  (registers the tasks)
    from cvm_bench.tasks.solutions.explorer import Explorer

    tier = request.param
    env = gym.make(f"CVM-RoomCoverage-{tier}-v1", obs_mode="none", control_mode="se2_vel",  # physics only
                   layout_seed=TIERS[tier], sim_backend="cpu")
    plan = env.unwrapped.plans[0]
    agent = env.unwrapped.agent
    robot = agent.robot

    def teleport(x, y, z, yaw):
        agent.set_base_pose(torch.tensor([[x, y, z, yaw]], dtype=torch.float32))
        robot.set_qvel(torch.zeros(1, 4))
    segs = {}
    # "free": discrete actions steering to random waypoints inside the largest room rectangle (0.5 m in), with
    # random stops and reversing; "random": uniform random discrete actions, held 4 steps, from the episode's start
    env.reset(seed=1)
    x0, y0, x1, y1 = _largest_rect(plan)
    teleport((x0 + x1) / 2, (y0 + y1) / 2, 0.0, 0.0)
    segs["free"] = _record(env, _wander(agent, (x0 + 0.5, y0 + 0.5, x1 - 0.5, y1 - 0.5), np.random.default_rng(3)), 100)
    env.reset(seed=1)
    held = np.repeat(np.random.default_rng(8).integers(0, 7, 25), 4)
    segs["random"] = _record(env, lambda t: DISCRETE_ACTIONS[held[t]], 100)
    env.reset(seed=0)
    ex = Explorer(env)

    def explore(t):
        a = ex.act()
        ex.steps += 1
        return DISCRETE_ACTIONS[a]
    segs["explorer"] = _record(env, explore, 100)
    env.reset(seed=3)  # into a long wall at 0.5 rad, along it, then turn away and drive off
    teleport(*_wall_start(plan), 0.0, _wall_yaw)
    segs["wall"] = _record(env, lambda t: (1.0, 0.0) if t < 40 or t >= 50 else (0.0, 1.0), 100)
    for rp in plan.ramps:  # up the ramp from its low door, turn round, and down again
        (lx, ly), (hx, hy) = rp.end_points()
        run = math.hypot(hx - lx, hy - ly)
        ux, uy = (hx - lx) / run, (hy - ly) / run
        env.reset(seed=5)
        teleport(lx - 0.6 * ux, ly - 0.6 * uy, rp.floor_low * plan.floor_height, math.atan2(uy, ux))
        n = int((run + 1.2) / (0.1 * MAX_LINEAR))
        segs["ramp"] = _record(env, lambda t, n=n: (1.0, 0.0) if t < n or t >= n + 20 else (0.0, 1.0), 2 * n + 20)
    env.close()
    return tier, plan, segs, _replay(plan, segs)


def _replay(plan, segs):
    """{name: the model's qpos (T+1, 4)}: every segment's commands open loop from its first state, in one batch."""
    names = list(segs)
    steps = max(len(segs[k][1]) for k in names)
    cmd = np.zeros((steps, len(names), 2), np.float32)
    for i, k in enumerate(names):
        cmd[: len(segs[k][1]), i] = segs[k][1]
    dyn = RoverDynamics([plan] * len(names))
    dyn.set_state(torch.from_numpy(np.stack([segs[k][0][0] for k in names])))
    out = [dyn.qpos.numpy().copy()]
    for c in cmd:
        dyn.step(torch.from_numpy(c))
        out.append(dyn.qpos.numpy().copy())
    out = np.stack(out)
    return {k: out[: len(segs[k][1]) + 1, i] for i, k in enumerate(names)}


def test_matches_maniskill(recorded):
    tier, plan, segs, replays = recorded
    kinds = set()
    for name, (states, cmds) in segs.items():
        model = replays[name]
        err = np.linalg.norm(model[1:, :2] - states[1:, :2], axis=1)
        per100 = err.mean() * 100 / max(len(cmds), 100)
        walls = _near_wall(plan, states[1:])
        assert walls == {"free": False, "wall": True}.get(name, walls), f"{tier}/{name}: the scenario changed"
        kinds.add(walls)
        bound = 0.10 if walls else 0.02
        assert per100 <= bound, f"{tier}/{name}: mean xy error {per100:.3f} m per 100 steps (walls: {walls})"
        yaw_err = abs(_wrap(model[-1, 3] - states[-1, 3]))
        assert yaw_err < math.radians(6 if walls else 2), f"{tier}/{name}: final yaw off by {math.degrees(yaw_err):.1f} deg"
    assert kinds == {True, False}, f"{tier}: the segments must cover free space and walls"
    states = segs["wall"][0]  # the slide turned the ManiSkill body toward the wall (friction); the model too
    turned = states[40, 3] - states[0, 3]
    assert turned < -0.2 and abs(_wrap(replays["wall"][40, 3] - states[40, 3])) < 0.3 * abs(turned), turned


def test_floor_changes_on_the_ramp(recorded):
    """On the tier with ramps: up and down at the same steps (±2) as ManiSkill. Without ramps: every segment
    stays on the ground floor on both (no support, slab or wall contact lifts the body)."""
    tier, plan, segs, replays = recorded
    if not plan.ramps:
        assert "ramp" not in segs
        for name, (states, _) in segs.items():
            for z in (states[:, 2], replays[name][:, 2]):
                assert np.abs(z).max() < 0.01, (tier, name, np.abs(z).max())
        return
    states, cmds = segs["ramp"]
    model = replays["ramp"]
    floors = [np.clip(np.round(z / plan.floor_height), 0, plan.num_floors - 1) for z in (states[:, 2], model[:, 2])]
    ms, ours = (np.flatnonzero(np.diff(f)) for f in floors)
    assert len(ms) == 2 and len(ours) == 2, (ms, ours)  # up, then down
    assert np.abs(ms - ours).max() <= 2, (ms, ours)
    assert abs(model[-1, 2] - states[-1, 2]) < 0.01 and abs(model[len(cmds) // 2, 2] - states[len(cmds) // 2, 2]) < 0.01
    top = int(np.argmax(cmds[:, 1] != 0))  # the climb's end: 9 m against the slope's push-back and the friction
    assert np.linalg.norm(model[top, :2] - states[top, :2]) < 0.02, model[top] - states[top, :4]


def _plans():
    return [FloorPlan.generate("1F6R-easy", 1), FloorPlan.generate("1F9R-medium", 2),
            FloorPlan.generate("2F18R-hard", 3), FloorPlan.single_room(3.0, 2.0)]


def _starts(plans):
    xy = torch.tensor([((q[0] + q[2]) / 2, (q[1] + q[3]) / 2) for q in (p.rooms[0].rects[0] for p in plans)])
    return xy[:, 0], xy[:, 1]


def test_batch_matches_single_envs_and_partial_place():
    plans = _plans() * 2
    n = len(plans)
    dyn = RoverDynamics(plans)
    x, y = _starts(plans)
    yaw = torch.linspace(-3, 3, n)
    dyn.place(torch.arange(n), x, y, yaw, torch.zeros(n, dtype=torch.long))
    g = torch.Generator().manual_seed(0)
    cmds = [torch.stack([torch.rand(n, generator=g) * 2 - 1, torch.rand(n, generator=g) * 3 - 1.5], 1) for _ in range(20)]
    for c in cmds[:10]:
        dyn.step(c)
    before = dyn.get_state()
    rows = torch.tensor([1, 6])
    dyn.place(rows, x[rows] + 0.1, y[rows], torch.tensor([0.5, -0.5]), torch.zeros(2, dtype=torch.long))
    after = dyn.get_state()
    keep = torch.ones(n, dtype=torch.bool)
    keep[rows] = False
    assert torch.equal(after[keep], before[keep])
    assert torch.allclose(after[rows, :4], torch.stack([x[rows] + 0.1, y[rows], torch.zeros(2), torch.tensor([0.5, -0.5])], 1))
    assert (after[rows, 4:] == 0).all()
    mask = torch.zeros(n, dtype=torch.bool)
    mask[3] = True  # the env's masked form: (N,) values, rows where mask
    dyn.place(mask, x + 0.2, y, yaw, torch.zeros(n, dtype=torch.long))
    assert torch.allclose(dyn.qpos[3], torch.tensor([x[3] + 0.2, y[3], 0.0, yaw[3]])) and torch.equal(dyn.qpos[~mask], after[~mask, :4])
    start = dyn.get_state()
    for c in cmds[10:]:
        dyn.step(c)
    for i in range(n):  # each row as its own one-env simulator
        one = RoverDynamics([plans[i]])
        one.set_state(start[i: i + 1])
        for c in cmds[10:]:
            one.step(c[i: i + 1])
        assert torch.allclose(one.get_state()[0], dyn.get_state()[i], atol=1e-5), i
    assert dyn.floor().dtype == torch.long and dyn.base_pose().shape == (n, 4) and dyn.body_velocity().shape == (n, 4)


def test_never_inside_a_wall():
    plans = _plans() * 8
    n = len(plans)
    dyn = RoverDynamics(plans)
    x, y = _starts(plans)
    g = torch.Generator().manual_seed(1)
    dyn.place(torch.arange(n), x, y, torch.rand(n, generator=g) * 6, torch.zeros(n, dtype=torch.long))
    m = max(len(p.wall_boxes()) for p in plans)
    boxes = torch.full((n, m, 6), 1e6)  # (N, M, 6) every plan's wall boxes, padded far away
    for i, p in enumerate(plans):
        boxes[i, : len(p.wall_boxes())] = torch.from_numpy(p.wall_boxes()).float()
    cmd, touched = torch.zeros(n, 2), 0
    for t in range(120):
        if t % 15 == 0:  # mostly forward: the bodies reach walls and slide along them, into corners
            cmd = torch.stack([torch.rand(n, generator=g) * 1.4 - 0.4, torch.rand(n, generator=g) * 3 - 1.5], 1)
        dyn.step(cmd)
        q = dyn.qpos[:, None]
        gap = torch.clamp(torch.maximum(boxes[..., :2] - q[..., :2], q[..., :2] - boxes[..., 3:5]), min=0).norm(dim=-1)
        at = (boxes[..., 2] < q[..., 2] + ROVER_HEIGHT) & (boxes[..., 5] > q[..., 2] + 0.01)
        d = torch.where(at, gap, torch.inf).amin(1)
        assert (d > ROVER_RADIUS - 1e-3).all(), (t, float(d.min()))  # never more than 1 mm into a box
        touched += int((d < ROVER_RADIUS + 1e-3).sum())
    assert touched > 100  # the walls were reached


def test_state_round_trip():
    plans = _plans()
    n = len(plans)
    dyn = RoverDynamics(plans)
    x, y = _starts(plans)
    dyn.place(torch.arange(n), x, y, torch.zeros(n), torch.zeros(n, dtype=torch.long))
    cmd = torch.tensor([[1.0, 0.3], [0.5, -1.0], [-1.0, 0.0], [1.0, 1.5]])
    for _ in range(5):
        dyn.step(cmd)
    saved = dyn.get_state().clone()
    assert saved.shape == (n, 8)
    for _ in range(7):
        dyn.step(cmd)
    end = dyn.get_state().clone()
    dyn.set_state(saved)
    for _ in range(7):
        dyn.step(cmd)
    assert torch.equal(dyn.get_state(), end)
    dyn.set_state(saved[[2]], env_idx=torch.tensor([2]))
    assert torch.equal(dyn.get_state()[2], saved[2]) and torch.equal(dyn.get_state()[:2], end[:2])
    q = dyn.qpos.clone()
    q[0, 3] = 3 * math.pi  # unwrapped yaw in, wrapped out
    dyn.set_state(torch.cat([q, dyn.qvel], 1))
    assert abs(float(dyn.base_pose()[0, 3]) + math.pi) < 1e-5


@pytest.mark.gpu
def test_cuda_matches_cpu_without_host_syncs():
    plans = _plans() * 64
    n = len(plans)
    x, y = _starts(plans)
    g = torch.Generator().manual_seed(2)
    yaw = torch.rand(n, generator=g) * 6
    cmds = [torch.stack([torch.rand(n, generator=g) * 2 - 1, torch.rand(n, generator=g) * 3 - 1.5], 1) for _ in range(10)]
    out = []
    for dev in ("cpu", "cuda"):
        dyn = RoverDynamics(plans, device=dev)
        dyn.place(torch.arange(n, device=dev), x.to(dev), y.to(dev), yaw.to(dev), torch.zeros(n, dtype=torch.long, device=dev))
        cm = [c.to(dev) for c in cmds]
        dyn.step(cm[0])
        if dev == "cuda":
            torch.cuda.synchronize()
            torch.cuda.set_sync_debug_mode("error")  # any host sync inside step raises
        try:
            for c in cm[1:]:
                dyn.step(c)
        finally:
            if dev == "cuda":
                torch.cuda.set_sync_debug_mode(0)
        assert dyn.qpos.device.type == dev and dyn.floor().device.type == dev
        out.append(dyn.get_state().cpu())
    assert torch.isfinite(out[1]).all()
    assert torch.allclose(out[0][:, :4], out[1][:, :4], atol=1e-3), (out[0] - out[1]).abs().max()
