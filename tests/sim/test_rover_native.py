"""The C rover kernel (cvm_bench.sim.rover_native) against the torch model it ports (cvm_bench.sim.rover_dynamics).

Two RoverDynamics built alike and placed alike, one stepped by its torch code, one by ``native_step``, must
agree to float32 rounding all along long rollouts: positions within 1e-4 m, yaw within 1e-4 rad, the same floor,
on every tier, at 1, 7 and 64 envs of mixed plans (the kernel reproduces torch's summation order, which
depends on N). The envs run random discrete actions (DISCRETE_ACTIONS scaled as the controller does),
random continuous commands, a slide along a wall (50 steps driving into it at an angle, then along it) and,
on Hard, the ramp (from its low end up to the upper floor, across its top edge). Each scenario is checked to
have happened (wall contact, the floor change), so a layout change cannot empty the test.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import sys
import types
import warnings

import numpy as np
import pytest
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.native import BindingError
from cvm_bench.sim import rover_dynamics, rover_native
from cvm_bench.sim.rover_dynamics import RoverDynamics
from cvm_bench.sim.rover_native import native_step
from cvm_bench.tasks.rover_spec import DISCRETE_ACTIONS, MAX_ANGULAR, MAX_LINEAR, ROVER_HEIGHT, ROVER_RADIUS

TIERS = ("1F6R-easy", "1F9R-medium", "2F18R-hard")
SCALE = torch.tensor([MAX_LINEAR, MAX_ANGULAR])
ACTIONS = torch.tensor(DISCRETE_ACTIONS, dtype=torch.float32) * SCALE
POS_TOL, YAW_TOL = 1e-4, 1e-4


@pytest.fixture(scope="module")
def kernel():
    """The kernel, built here whatever CVM_BENCH_NATIVE says (make setup installs the C compiler it needs)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("CVM_BENCH_NATIVE", raising=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lib = rover_native.load()
        if lib is None:
            if rover_native.compiler() is None:
                pytest.fail("no C compiler (set $CC, or run scripts/setup.sh, which installs gcc): the rover's C "
                            "kernel cannot be built")
            pytest.fail("a C compiler is here but the rover's C kernel did not build (see the warning of load())")
        yield lib


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@functools.cache
def _plan(tier: str, seed: int) -> FloorPlan:
    return FloorPlan.generate(tier, seed)  # ~1 s on Hard: each layout once per session


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _room_point(plan, rng, floor=None):
    rooms = [r for r in plan.room_indices(kind=None) if floor is None or plan.rooms[r].floor == floor]
    r = int(rng.choice(rooms))
    return (*plan.sample_point(r, rng, margin=0.05), plan.rooms[r].floor)


def _wall_start(plan, rng):
    """(x, y, yaw) 0.3 m from a ground-floor wall running along x with a room on its near side, heading into it
    at 35 degrees off its normal (so the body slides along it), a random one of those walls."""
    boxes = plan.wall_boxes(floor=0)

    def gap(x, y):
        return np.linalg.norm(np.maximum(np.maximum(boxes[:, :2] - (x, y), (x, y) - boxes[:, 3:5]), 0), axis=1)

    starts = []
    for x0, y0, _, x1, y1, _ in boxes:
        if x1 - x0 < 2.5:
            continue
        for side in (-1, 1):  # below the wall heading up (+y), or above it heading down
            x, y = (x0 + x1) / 2, (y0 - ROVER_RADIUS - 0.3 if side < 0 else y1 + ROVER_RADIUS + 0.3)
            if plan.room_at(x, y, 0) >= 0 and gap(x, y).min() > ROVER_RADIUS + 0.25:
                starts.append((x, y, -side * math.pi / 2 + math.radians(35)))
    assert starts, "no long wall with a room beside it"
    return starts[int(rng.integers(len(starts)))]


def _ramp_start(plan):
    """(x, y, yaw, floor) 0.6 m before the first ramp's low end, heading up it."""
    rp = plan.ramps[0]
    (lx, ly), (hx, hy) = rp.end_points()
    run = math.hypot(hx - lx, hy - ly)
    ux, uy = (hx - lx) / run, (hy - ly) / run
    return lx - 0.6 * ux, ly - 0.6 * uy, math.atan2(uy, ux), rp.floor_low


def _scenario(tier: str, n: int, seed: int):
    """Plans (mixed layouts of the tier), starts and per-env scripts ('wall', 'ramp', 'discrete', 'continuous')."""
    rng = np.random.default_rng(seed)
    plans = [_plan(tier, int(s)) for s in rng.integers(1, 4, n)]  # three layouts, mixed
    if n == 1:
        scripts = ["ramp" if tier.startswith("2F") else "wall"]
    else:
        scripts = ["wall", "ramp" if tier.startswith("2F") else "wall"] + ["discrete", "continuous"] * n
    scripts = scripts[:n]
    starts = []
    for plan, script in zip(plans, scripts):
        if script == "wall":
            starts.append((*_wall_start(plan, rng), 0))
        elif script == "ramp":
            starts.append(_ramp_start(plan))
        else:
            x, y, fl = _room_point(plan, rng)
            starts.append((x, y, float(rng.uniform(-math.pi, math.pi)), fl))
    return plans, scripts, np.array(starts, np.float64)


def _commands(scripts, steps: int, seed: int) -> torch.Tensor:
    """(steps, N, 2) commands per script: wall: forward 50 steps, a short turn toward the wall's direction, then
    forward curving gently into it; ramp: forward; discrete: random actions held 1-4 steps; continuous: uniform
    within 1.2 x the limits (the drives' force limit binds)."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(steps, len(scripts), 2)
    for i, s in enumerate(scripts):
        if s == "wall":
            out[:, i, 0] = MAX_LINEAR
            out[50:54, i] = torch.tensor([0.2, -MAX_ANGULAR])
            out[54:, i, 1] = 0.1 * MAX_ANGULAR
        elif s == "ramp":
            out[:, i, 0] = MAX_LINEAR
        elif s == "discrete":
            t = 0
            while t < steps:
                hold = int(torch.randint(1, 5, (1,), generator=g))
                out[t: t + hold, i] = ACTIONS[int(torch.randint(0, len(ACTIONS), (1,), generator=g))]
                t += hold
        else:
            out[:, i] = (torch.rand(steps, 2, generator=g) * 2.4 - 1.2) * SCALE
    return out


def _wall_gap(b, q) -> float:
    """Distance from the body's centre to the nearest wall box (b: the plan's wall_boxes()) at its height, minus
    its radius."""
    gap = np.maximum(np.maximum(b[:, :2] - q[:2], q[:2] - b[:, 3:5]), 0)
    at = (b[:, 2] < q[2] + ROVER_HEIGHT) & (b[:, 5] > q[2] + 0.01)
    return float(np.where(at, np.linalg.norm(gap, axis=1), np.inf).min() - ROVER_RADIUS)


def _pair(plans, starts):
    dyns = [RoverDynamics(plans), RoverDynamics(plans)]
    n = len(plans)
    s = torch.from_numpy(starts).float()
    for d in dyns:
        d.place(torch.arange(n), s[:, 0], s[:, 1], s[:, 2], s[:, 3].long())
    return dyns


def _assert_close(torch_dyn, c_dyn, t, what):
    a, b = torch_dyn.qpos, c_dyn.qpos
    dpos = (a[:, :3] - b[:, :3]).abs().max(1).values
    dyaw = _wrap(a[:, 3] - b[:, 3]).abs()
    i = int(torch.argmax(torch.maximum(dpos / POS_TOL, dyaw / YAW_TOL)))
    assert float(dpos[i]) <= POS_TOL and float(dyaw[i]) <= YAW_TOL, (
        f"{what}, step {t}, env {i}: torch {a[i].tolist()} vs C {b[i].tolist()}")
    assert torch.equal(torch_dyn.floor(), c_dyn.floor()), f"{what}, step {t}: floors differ"


@pytest.mark.parametrize("n", [1, 7, 64])
@pytest.mark.parametrize("tier", TIERS)
def test_the_kernel_follows_the_torch_model(kernel, tier, n):
    steps = 100
    seed = 10 * TIERS.index(tier) + n
    plans, scripts, starts = _scenario(tier, n, seed)
    cmds = _commands(scripts, steps, seed)
    slow, fast = _pair(plans, starts)
    walls = {i: plans[i].wall_boxes() for i, s in enumerate(scripts) if s == "wall"}
    touched, floors = set(), {i: set() for i, s in enumerate(scripts) if s == "ramp"}
    for t in range(steps):
        slow.step(cmds[t])
        assert native_step(fast, cmds[t])
        _assert_close(slow, fast, t, f"{tier}, {n} envs")
        q, fl = slow.qpos.numpy(), slow.floor()
        touched |= {i for i, b in walls.items() if _wall_gap(b, q[i]) < 1e-3}
        for i in floors:
            floors[i].add(int(fl[i]))
    assert torch.allclose(slow.qvel, fast.qvel, atol=1e-3), (slow.qvel - fast.qvel).abs().max()
    # the scenarios happened: every wall env reached its wall, every ramp env climbed to the upper floor
    assert touched == set(walls), (touched, scripts)
    for i, fl in floors.items():
        assert fl == {0, 1}, (i, fl)
    if n > 1:  # and the random commands moved the bodies about
        moved = np.linalg.norm(slow.qpos[:, :2].numpy() - starts[:, :2], axis=1)
        assert np.median(moved[2:]) > 0.3, moved


def _over_a_lower_wall(dyn, i: int, plan) -> tuple[float, float]:
    """(x, y) on the upper floor of env i right over a ground-floor wall box, in a cell listing no box at the
    upper floor's height: no wall near, and the nearest slot's normal is 0 (the torch code once divided by it)."""
    z = plan.floor_height
    rows, cols = dyn._grid[i].tolist()
    ox, oy = dyn._origin[i].tolist()
    for r in range(rows):
        for c in range(cols):
            idx = dyn._wall_cells[int(dyn._cell_base[i]) + r * cols + c]
            b = dyn._wall_planes[:, idx]
            x, y = float(b[0, 0] + b[3, 0]) / 2, float(b[1, 0] + b[4, 0]) / 2
            if idx[0] and not ((b[2] < z + ROVER_HEIGHT) & (b[5] > z)).any() and plan.room_at(x, y, 1) >= 0 and \
                    ox + c <= x < ox + c + 1 and oy + r <= y < oy + r + 1:
                return x, y
    raise AssertionError("no upper-floor point over a lower wall")


def test_layout_changes_state_changes_and_flat_commands(kernel):
    plans = [_plan(t, s) for t in TIERS for s in (1, 2)]
    rng = np.random.default_rng(4)
    starts = np.array([(*_room_point(p, rng, floor=0)[:2], 0.5, 0) for p in plans])
    slow, fast = _pair(plans, starts)
    cmd = torch.tensor([1.0, 0.4]).repeat(len(plans))  # flat (2 N,): step() reshapes it, so does the kernel
    for t in range(14):
        if t == 4:  # a layout change of two rows: the kernel rebinds to the new tables
            new = [_plan("2F18R-hard", 3), _plan("1F6R-easy", 3)]
            for d in (slow, fast):
                d.set_plans(new, env_idx=torch.tensor([0, 3]))
        if t == 8:  # states set from outside: a body inside a wall box (the rescue pushes it out), one upstairs
            state = slow.get_state()
            wall = plans[1].wall_boxes(floor=0)[0]
            state[1, :2] = torch.tensor([(wall[0] + wall[3]) / 2, (wall[1] + wall[4]) / 2])
            state[4, :4] = torch.tensor([*_over_a_lower_wall(slow, 4, plans[4]), plans[4].floor_height - 0.01, 0.2])
            for d in (slow, fast):
                d.set_state(state)
        slow.step(cmd)
        assert native_step(fast, cmd)
        _assert_close(slow, fast, t, "layout / state changes")
    with pytest.raises(ValueError, match="commands"):
        native_step(fast, torch.zeros(2, 2))


def test_when_the_kernel_steps_aside(kernel, monkeypatch):
    dyn = RoverDynamics([_plan("1F6R-easy", 1)])
    before = dyn.get_state()
    off_cpu = types.SimpleNamespace(device=torch.device("meta"))
    assert native_step(off_cpu, torch.zeros(1, 2)) is False  # not on the CPU: the caller runs the torch code
    monkeypatch.setenv("CVM_BENCH_NATIVE", "0")
    assert native_step(dyn, torch.ones(1, 2)) is False and torch.equal(dyn.get_state(), before)
    monkeypatch.delenv("CVM_BENCH_NATIVE")
    del dyn._wall_cells  # the torch model lost a table the kernel reads: an error that names it
    with pytest.raises(AttributeError, match="_wall_cells"):
        native_step(dyn, torch.ones(1, 2))


def test_the_bindings_match_the_c_source(kernel):
    src = rover_native.source()
    rover_native.check_signatures(src)
    with pytest.raises(BindingError, match="parameter 5"):
        rover_native.check_signatures(src.replace("float *qvel,", "float *qvel_out,", 1))
    with pytest.raises(BindingError, match="enum Const"):
        rover_native.check_signatures(src.replace("KX, KY, KW", "KY, KX, KW", 1))
    with pytest.raises(TypeError, match="float32"):
        d = RoverDynamics([_plan("1F6R-easy", 1)])
        native_step(d, torch.zeros(1, 2))
        rover_native._bound[d].bound(qpos=d.qpos.double(), qvel=d.qvel, cmd=torch.zeros(1, 2))


def _variant(tmp_path, name, edit):
    """rover_dynamics.py with ``edit`` applied, imported as its own module."""
    path = tmp_path / f"{name}.py"
    path.write_text(edit(open(rover_dynamics.__file__).read()))
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    finally:
        del sys.modules[name]
    return mod


def test_the_kernel_follows_this_torch_model(tmp_path):
    assert rover_native.model_fingerprint() == rover_native.MODEL_FINGERPRINT, (
        "rover_dynamics.py's step code changed since rover_native.c was checked against it: port the change to "
        f"rover_native.c, pass this file's tests, then set MODEL_FINGERPRINT to {rover_native.model_fingerprint()!r}")
    # the hook line, the native flag, comments and docstrings change nothing; a formula does
    first = "        cmd = torch.as_tensor(cmd, dtype=torch.float32, device=self.device).reshape(-1, 2)\n"
    hook = "        if self._native and native_step(self, cmd):  # the C kernel\n            return\n"
    hooked = _variant(tmp_path, "hooked", lambda s: s.replace(first, hook + first, 1)
                      .replace("One control step of all N envs", "One control step (C or torch)", 1)
                      .replace("# walls: out of them", "# a new comment", 1))
    assert hook in open(tmp_path / "hooked.py").read()
    assert rover_native.model_fingerprint(hooked) == rover_native.model_fingerprint()
    changed = _variant(tmp_path, "changed", lambda s: s.replace("prm.wall_friction * normal - f", "normal - f", 1))
    assert rover_native.model_fingerprint(changed) != rover_native.model_fingerprint()
