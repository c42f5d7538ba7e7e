"""Fit the torch rover's DriveParams to ManiSkill rollouts and print the per-segment errors.

    MS_SKIP_ASSET_DOWNLOAD_PROMPT=1 .venv/bin/python benchmarks/fit_rover.py           # record, fit, report
    MS_SKIP_ASSET_DOWNLOAD_PROMPT=1 .venv/bin/python benchmarks/fit_rover.py --no-fit  # report the defaults

Records (ManiSkill CPU sim, one env per tier, ``layout_seed`` fixed, ``se2_vel`` control: the discrete
actions are the same commands as ``DISCRETE_ACTIONS`` rows), per tier: the scripted explorer from a reset,
held random discrete and continuous actions from resets, slides into the top wall of the largest room at
three angles (then turning away), two near head-on pushes into it and two drives into its corner (pushing,
then turning there); on Hard also the ramp up, a turn and the ramp down.
Each segment's qpos / qvel (the rover's ``world_qpos()`` / ``robot.get_qvel()``) per control step and its commands.

Fit: the URDF, controller and solver constants stay as they are (DriveParams docs); the contact constants
(FITTED) are fitted by coordinate search (3 rounds, a shrinking 9-point grid per constant) on the window
error: from every 5th recorded state, 25 steps open loop (all windows in one batch) against ManiSkill's
states (xy metres and 0.18 m * yaw, squared), averaged per segment, then over segments. Report: each segment
replayed open loop from its first state: mean / final xy error, final yaw error, wall contact (ManiSkill
body within 3 mm of a wall box) and, on the ramp, the steps where the floor changes in each.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import numpy as np
import torch

os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")

from cvm_bench.sim.rover_dynamics import DriveParams, RoverDynamics  # noqa: E402
from cvm_bench.tasks.rover_spec import DISCRETE_ACTIONS, MAX_ANGULAR, MAX_LINEAR, ROVER_RADIUS  # noqa: E402

TIERS = {"Easy": 11, "Medium": 12, "Hard": 3}  # tier -> layout_seed
FITTED = ("floor_friction", "floor_lever", "wall_friction", "wall_lever", "vertex_lever", "vertex_phase",
          "ramp_vertex_lever")
STEP = 2 * math.pi / DriveParams().sides  # the vertex phase is fitted within one period
SCALE = np.array([MAX_LINEAR, MAX_ANGULAR], np.float32)


def make_env(tier: str, layout_seed: int):
    import gymnasium as gym

    import cvm_bench  # noqa: F401  (registers the tasks)

    return gym.make(f"CVM-RoomCoverage-{tier}-v1", obs_mode="state", control_mode="se2_vel",
                    layout_seed=layout_seed, sim_backend="cpu")


def teleport(env, x: float, y: float, z: float, yaw: float) -> None:
    agent = env.unwrapped.agent
    robot = agent.robot
    agent.set_base_pose(torch.tensor([[x, y, z, yaw]], dtype=torch.float32))
    robot.set_qvel(torch.zeros(1, 4))


def record(env, policy, steps: int) -> dict:
    """Step ``env`` ``steps`` times with ``policy(t)`` -> action in [-1, 1]^2; qpos / qvel (T+1, 4), cmd (T, 2)."""
    agent = env.unwrapped.agent
    robot = agent.robot
    q, dq, cmd = [agent.world_qpos()[0].numpy().copy()], [robot.get_qvel()[0].numpy().copy()], []
    for t in range(steps):
        a = np.asarray(policy(t), np.float32)
        env.step(a[None])
        cmd.append(a * SCALE)
        q.append(agent.world_qpos()[0].numpy().copy())
        dq.append(robot.get_qvel()[0].numpy().copy())
    return dict(q=np.array(q), dq=np.array(dq), cmd=np.array(cmd))


def held_random(rng: np.random.Generator, discrete: bool):
    """A policy of random actions, each held 1-6 control steps."""
    state = dict(left=0, a=np.zeros(2, np.float32))

    def policy(t):
        if state["left"] == 0:
            state["left"] = int(rng.integers(1, 7))
            state["a"] = (np.array(DISCRETE_ACTIONS[int(rng.integers(0, 7))], np.float32) if discrete
                          else rng.uniform(-1, 1, 2).astype(np.float32))
        state["left"] -= 1
        return state["a"]
    return policy


def segments(tier: str, layout_seed: int, steps: int) -> list[dict]:
    """Every recorded segment of one tier (see the module docstring)."""
    from cvm_bench.tasks.solutions.explorer import Explorer

    env = make_env(tier, layout_seed)
    plan = env.unwrapped.plans[0]
    out = []

    def add(name, rec):
        out.append(dict(name=f"{tier}/{name}", tier=tier, plan=plan, **rec))

    env.reset(seed=0)
    ex = Explorer(env)

    def explore(t):
        a = ex.act()
        ex.steps += 1
        return DISCRETE_ACTIONS[a]
    add("explorer", record(env, explore, steps))
    for k, discrete in ((1, True), (2, False)):
        env.reset(seed=k)
        add("random" if discrete else "random_vel", record(env, held_random(np.random.default_rng(k), discrete), steps))
    room = max(plan.room_indices(floor=0), key=lambda i: plan.rooms[i].area)
    x0, y0, x1, y1 = plan.rooms[room].rect
    face = y1 - plan.wall_thickness / 2
    for th in (0.15, 0.5, 1.0):  # into the top wall heading -x, then turn away and drive off
        env.reset(seed=3)
        teleport(env, x1 - 0.5, face - ROVER_RADIUS - 0.2, 0.0, math.pi - th)
        add(f"wall_{th}", record(env, lambda t: (1.0, 0.0) if t < 40 else ((0.0, 1.0) if t < 50 else (1.0, 0.0)), 60))
    for th in (1.3, 1.55):  # nearly head-on into the top wall: the body turns to lie flat on it
        env.reset(seed=3)
        teleport(env, x1 - 1.5, face - ROVER_RADIUS - 0.05, 0.0, math.pi - th)
        add(f"push_{th}", record(env, lambda t: (1.0, 0.0), 30))
    for yaw in (math.pi / 4, 0.5):  # into the top-right corner, pushing on, then turning there
        env.reset(seed=4)
        teleport(env, x1 - 1.0, face - 1.0, 0.0, yaw)
        add(f"corner_{yaw:.2f}", record(env, lambda t: (1.0, 0.3 if t > 25 else 0.0), 40))
    for i, rp in enumerate(plan.ramps):
        (lx, ly), (hx, hy) = rp.end_points()
        run = math.hypot(hx - lx, hy - ly)
        ux, uy = (hx - lx) / run, (hy - ly) / run
        env.reset(seed=5)
        teleport(env, lx - 0.6 * ux, ly - 0.6 * uy, rp.floor_low * plan.floor_height, math.atan2(uy, ux))
        n_up = int((run + 1.2) / (0.1 * MAX_LINEAR))
        add(f"ramp{i}", record(env, lambda t, n=n_up: (1.0, 0.0) if t < n or t >= n + 20 else (0.0, 1.0),
                               2 * n_up + 20))
    env.close()
    return out


def window_loss(params: DriveParams, segs: list[dict], width: int = 25, stride: int = 5) -> float:
    """Squared error (xy m^2 + (0.18 yaw)^2) of the model over ``width`` steps open loop from every ``stride``-th
    recorded state, averaged per segment, then over segments (each segment weighs the same; all windows of one
    plan run in one batch)."""
    per_seg: dict[int, list[float]] = {}
    by_plan: dict[int, list[int]] = {}
    for k, s in enumerate(segs):
        by_plan.setdefault(id(s["plan"]), []).append(k)
    for group in by_plan.values():
        starts, cmds, goals, owner = [], [], [], []
        for k in group:
            s = segs[k]
            for t in range(0, len(s["cmd"]) - width + 1, stride):
                starts.append(np.concatenate([s["q"][t], s["dq"][t]]))
                cmds.append(s["cmd"][t: t + width])
                goals.append(s["q"][t + 1: t + 1 + width])
                owner.append(k)
        dyn = RoverDynamics([segs[group[0]]["plan"]] * len(starts), params=params)
        dyn.set_state(torch.from_numpy(np.array(starts)))
        cmd, goal = torch.from_numpy(np.array(cmds)), torch.from_numpy(np.array(goals))
        total = torch.zeros(len(starts), dtype=torch.float64)
        for i in range(width):
            dyn.step(cmd[:, i])
            err = dyn.qpos - goal[:, i]
            yaw = torch.remainder(err[:, 3] + math.pi, 2 * math.pi) - math.pi  # PhysX wraps the joint by 4 pi
            total += (err[:, :2].square().sum(1) + (ROVER_RADIUS * yaw).square()).double() / width
        for k, v in zip(owner, total.tolist()):
            per_seg.setdefault(k, []).append(v)
    return float(np.mean([np.mean(v) for v in per_seg.values()]))


def rollout(params: DriveParams, seg: dict) -> np.ndarray:
    """The model's qpos (T+1, 4) replaying the segment's commands open loop from its first state."""
    dyn = RoverDynamics([seg["plan"]], params=params)
    dyn.set_state(torch.from_numpy(np.concatenate([seg["q"][0], seg["dq"][0]]))[None])
    q = [dyn.qpos[0].numpy().copy()]
    for c in seg["cmd"]:
        dyn.step(torch.from_numpy(c)[None])
        q.append(dyn.qpos[0].numpy().copy())
    return np.array(q)


def wall_contact(plan, q: np.ndarray, tol: float = 0.003) -> np.ndarray:
    """(T,) bool: the body within ``tol`` of a wall box at its height."""
    b = plan.wall_boxes()
    lo, hi = b[None, :, :2], b[None, :, 3:5]
    gap = np.linalg.norm(np.maximum(np.maximum(lo - q[:, None, :2], q[:, None, :2] - hi), 0), axis=-1)
    at_height = (b[None, :, 2] < q[:, None, 2] + 0.30) & (b[None, :, 5] > q[:, None, 2] + 0.01)
    return (np.where(at_height, gap, np.inf) < ROVER_RADIUS + tol).any(1)


def floors(plan, z: np.ndarray) -> np.ndarray:
    return np.clip(np.round(z / plan.floor_height), 0, plan.num_floors - 1).astype(int)


def fit(segs: list[dict], params: DriveParams) -> DriveParams:
    best = window_loss(params, segs)
    for rnd in range(3):
        for name in FITTED:
            v0, span = getattr(params, name), 0.4 / 2 ** rnd
            grid = v0 + np.linspace(-span, span, 9) * (STEP / 2 if name == "vertex_phase" else v0)
            for v in grid:
                cand = dataclasses.replace(params, **{name: float(v)})
                loss = window_loss(cand, segs)
                if loss < best:
                    best, params = loss, cand
        print(f"round {rnd}: loss {best:.3e}  " + "  ".join(f"{n}={getattr(params, n):.4f}" for n in FITTED))
    return params


def report(params: DriveParams, segs: list[dict]) -> None:
    print(f"{'segment':22s} {'steps':>5s} {'walls':>5s} {'mean xy cm':>10s} {'final xy cm':>11s} "
          f"{'final yaw deg':>13s}  floor changes (ManiSkill / model)")
    for s in segs:
        m = rollout(params, s)
        e = np.linalg.norm(m[1:, :2] - s["q"][1:, :2], axis=1)
        contact = wall_contact(s["plan"], s["q"][1:]).mean()
        fl = ""
        if s["plan"].num_floors > 1:
            fa, fb = floors(s["plan"], s["q"][:, 2]), floors(s["plan"], m[:, 2])
            fl = f"{np.flatnonzero(np.diff(fa)).tolist()} / {np.flatnonzero(np.diff(fb)).tolist()}"
        print(f"{s['name']:22s} {len(e):5d} {contact:5.2f} {100 * e.mean():10.2f} {100 * e[-1]:11.2f} "
              f"{math.degrees((m[-1, 3] - s['q'][-1, 3] + math.pi) % (2 * math.pi) - math.pi):13.2f}  {fl}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100, help="control steps of the explorer / random segments")
    ap.add_argument("--no-fit", action="store_true", help="only report the errors of the DriveParams defaults")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    segs = [s for tier, seed in TIERS.items() for s in segments(tier, seed, args.steps)]
    print(f"recorded {len(segs)} segments, {sum(len(s['cmd']) for s in segs)} steps in {time.perf_counter() - t0:.0f} s")
    params = DriveParams()
    print(f"window loss of the defaults: {window_loss(params, segs):.3e}")
    if not args.no_fit:
        params = fit(segs, params)
        print("fitted:", {n: round(getattr(params, n), 4) for n in FITTED})
    report(params, segs)


if __name__ == "__main__":
    main()
