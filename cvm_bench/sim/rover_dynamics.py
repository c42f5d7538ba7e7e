"""The rover's motion in torch, batched over N envs: the ManiSkill ``cvm_rover`` without PhysX.

What PhysX does with the rover (``cvm_bench/tasks/rover.py``, ``assets/rover.urdf``), as measured by
``benchmarks/fit_rover.py``, and what this module reproduces per physics substep (5 per action):

- drives: x, y and yaw carry velocity drives (damping k, force limit F) toward world-frame targets
  fixed from the yaw at the start of the control step. PhysX's TGS solver runs ``iterations`` (15)
  position iterations of h = dt / 15; each solves the drive implicitly (the velocity gap keeps
  1 / (1 + k h / m) of itself) until the substep's drive impulse reaches F dt, and moves the joint by
  h v. Both sums have closed forms (:meth:`RoverDynamics._drive`).
- a contact force inside those iterations (friction, a ramp's push-back) costs position, not final
  velocity: against the drive it settles at a velocity gap f / k_eff, k_eff = k / (1 + k h / m), so the
  joint moves f dt / k_eff less per substep while the reported speed recovers. Friction is PhysX's
  average of the body's 0 and the static geometry's default 0.3.
- walls: the body is a circle (r = 0.18 m) against the axis-aligned wall boxes overlapping its collision
  cylinder's height (z + 0.01 .. z + 0.30), pushed out as the drives give way (:meth:`_push_out`), so it
  stops at a face and slides along it. Wall friction (the drives' push times ``wall_friction``) opposes
  the contact point's slide; PhysX's cylinder touches walls at the vertices of a 32-gon, whose push off
  the centre line turns the body toward lying flat on the wall (unless it is wedged in a corner).
- height (passive z): gravity; the z joint's lower limit 0 (no contact, no friction); the supports
  under the disc are the upper floors' slabs and the ramps, a ramp's height under a flat disc being its
  uphill rim's. The body rests ``clearance`` below a support's top. Crossing a ramp's top edge stops
  the body for a substep, as PhysX's edge contact does.

Every tensor lives on ``device``; ``step`` has no Python loop over envs and no host sync.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.devices import host_reads_free
from cvm_bench.sim.rover_native import native_step
from cvm_bench.tasks.rover_spec import CONTROL_FREQ, ROVER_HEIGHT, ROVER_RADIUS, SIM_FREQ

__all__ = ["DriveParams", "RoverDynamics"]

_FAR = 1.0e6  # padding boxes / ramps sit here: never near a body
_CELL = 1.0  # m: side of the coarse cells that list the boxes near them
_REACH = ROVER_RADIUS + 0.15  # a cell lists every box within this of it: one control step moves < 0.15 m
_RING = 8  # support contact points


@dataclass(frozen=True)
class DriveParams:
    """The rover's physical constants. The URDF / controller / SceneConfig values are taken as they are; the
    contact constants (floor_friction ... vertex_phase) were fitted to ManiSkill CPU rollouts of all three
    tiers (the scripted explorer, held random actions, wall slides, pushes, corners, the Hard ramp) by
    ``.venv/bin/python benchmarks/fit_rover.py`` (coordinate search on the 25-step open-loop error)."""

    damping: float = 2000.0
    """Drive damping (N s/m, N m s/rad for yaw): RoverVelControllerConfig.damping."""
    force_limit: float = 300.0
    """Drive force bound (N, N m): RoverVelControllerConfig.force_limit."""
    iterations: int = 15
    """PhysX TGS position iterations per substep (ManiSkill SceneConfig.solver_position_iterations)."""
    mass_x: float = 5.6
    """Mass the x drive moves (kg): x, y, z links and the body."""
    mass_y: float = 5.4
    """Mass the y drive moves (kg)."""
    inertia_yaw: float = 0.081
    """The body's yaw inertia (kg m^2)."""
    mass_z: float = 5.2
    """Mass on the passive z joint (kg): the z link and the body; its weight presses on a support."""
    gravity: float = 9.81
    clearance: float = 0.01
    """Height of the collision cylinder's bottom above the link origin (m)."""
    step_height: float = 0.05
    """A support edge at most this far above the body's bottom carries it (ramps rise ~6 mm per substep)."""
    floor_friction: float = 0.1575
    """Friction coefficient body / slab and body / ramp."""
    floor_lever: float = 0.1454
    """Radius (m) of the ring of support contacts (their friction resists turning on a slab)."""
    wall_friction: float = 0.15
    """Friction coefficient body / wall."""
    wall_lever: float = 0.171
    """Lever arm (m) of the wall friction about the yaw axis."""
    sides: int = 32
    """PhysX's cylinder touches a wall at the vertices of a ``sides``-gon (the turn's period in yaw)."""
    vertex_lever: float = 0.1845
    """Radius (m) of the touching vertex: the push into a wall, off the centre line, turns the body."""
    vertex_phase: float = -0.0025
    """Yaw (rad) of a vertex in the body frame, modulo 2 pi / sides."""
    ramp_vertex_lever: float = 0.076
    """As vertex_lever, for the ramp's push-back on the bottom rim's vertex."""

    def k_eff(self, mass: float, sim_freq: float = SIM_FREQ) -> float:
        """Force per unit velocity gap of a contact force held against the drive in TGS's iterations (N s/m)."""
        return self.damping / (1.0 + self.damping / (sim_freq * self.iterations * mass))


def _clip_overlaps(boxes: np.ndarray) -> np.ndarray:
    """The same solid with no box end inside another box across its whole width (M', 6): a wall meeting another
    one ends in it, and its end face, flush with the other's face, would be a second contact there."""
    b, eps = [list(r) for r in boxes], 1e-6
    for a in b:
        for o in b:
            if o is a or abs(o[2] - a[2]) > eps or abs(o[5] - a[5]) > eps:
                continue
            for k in (0, 1):  # clip along axis k where o spans a's whole extent across it
                c = 1 - k
                if o[c] <= a[c] + eps and o[c + 3] >= a[c + 3] - eps:
                    if o[k] <= a[k] + eps and a[k] < o[k + 3] - eps:
                        a[k] = min(o[k + 3], a[k + 3])
                    elif o[k] + eps < a[k + 3] and a[k + 3] <= o[k + 3] + eps:
                        a[k + 3] = max(o[k], a[k])
    out = np.array(b, np.float64).reshape(-1, 6)
    return out[(out[:, 3] > out[:, 0] + 1e-9) & (out[:, 4] > out[:, 1] + 1e-9)]


def _plan_tables(plan: FloorPlan):
    """Host tables of one plan: walls (M, 6), slabs (S, 5) x0 y0 x1 y1 top, ramps (R, 8), grid origin, shape."""
    walls = _clip_overlaps(plan.wall_boxes()).astype(np.float32)
    fb = plan.floor_boxes()
    slabs = fb[fb[:, 5] > 1e-6][:, [0, 1, 3, 4, 5]].astype(np.float32)  # the ground floor has no collision
    ramps = np.array([[rp.axis == "y", rp.ascent, *rp.rect, rp.floor_low * plan.floor_height,
                       rp.floor_high * plan.floor_height] for rp in plan.ramps], np.float32).reshape(-1, 8)
    x0, y0, x1, y1 = plan.bounds()
    origin = (x0 - 1.0, y0 - 1.0)
    shape = (int(math.ceil((y1 - y0 + 2.0) / _CELL)), int(math.ceil((x1 - x0 + 2.0) / _CELL)))
    return walls, slabs, ramps, origin, shape


def _cell_lists(rects: np.ndarray, origin, shape) -> list[list[int]]:
    """Per cell (row-major) the indices of the rects (x0, y0, x1, y1 columns) within _REACH of it."""
    h, w = shape
    out: list[list[int]] = [[] for _ in range(h * w)]
    for b, (x0, y0, x1, y1) in enumerate(rects):
        j0, j1 = (int(np.floor((v - origin[0]) / _CELL)) for v in (x0 - _REACH, x1 + _REACH))
        i0, i1 = (int(np.floor((v - origin[1]) / _CELL)) for v in (y0 - _REACH, y1 + _REACH))
        for i in range(max(i0, 0), min(i1, h - 1) + 1):
            for j in range(max(j0, 0), min(j1, w - 1) + 1):
                out[i * w + j].append(b)
    return out


def _padded(lists_per_plan: list[list[list[int]]], offsets: list[int], cells: int) -> np.ndarray:
    """(P * cells, B) int64 global indices (0: the padding entry) of per-plan, per-cell lists."""
    width = max(1, max((len(c) for lists in lists_per_plan for c in lists), default=1))
    out = np.zeros((len(lists_per_plan), cells, width), np.int64)
    for p, lists in enumerate(lists_per_plan):
        for c, idx in enumerate(lists):
            out[p, c, : len(idx)] = np.asarray(idx, np.int64) + offsets[p]
    return out.reshape(-1, width)


class RoverDynamics:
    """N rovers, one plan each. State: ``qpos`` / ``qvel`` (N, 4) float32 (x, y, z, yaw) on ``device``, yaw as
    PhysX keeps the joint's position (not wrapped to a turn: within (-2 pi, 2 pi], jumping by 4 pi at the ends).

    ``step(cmd)`` advances one control step from body-frame ``(v m/s, omega rad/s)`` commands (N, 2),
    as RoverVelController + PhysX do (see the module docstring).
    """

    def __init__(self, plans: Sequence[FloorPlan], device="cpu", sim_freq: int = SIM_FREQ,
                 control_freq: int = CONTROL_FREQ, params: DriveParams | None = None, native: bool = True):
        self.device = torch.device(device)
        # on the CPU, the same model as one C loop per env (cvm_bench.sim.rover_native; float32 rounding apart)
        self._native = bool(native) and host_reads_free(self.device)
        self.params = p = params or DriveParams()
        self.substeps = int(sim_freq) // int(control_freq)
        self.dt = 1.0 / float(sim_freq)
        self.num_envs = len(plans)
        masses = (p.mass_x, p.mass_y, p.inertia_yaw)
        h = self.dt / p.iterations
        f32 = dict(dtype=torch.float32, device=self.device)
        self._r = torch.tensor([1.0 / (1.0 + p.damping * h / m) for m in masses], **f32)  # gap kept per iteration
        self._lim = torch.tensor([p.force_limit * self.dt / m for m in masses], **f32)  # |dv| per substep
        self._keff = [p.k_eff(m, sim_freq) for m in masses]
        ang = (torch.arange(_RING, **f32) + 0.5) * (2 * math.pi / _RING)
        self._ring = (torch.cos(ang)[:, None] * p.floor_lever, torch.sin(ang)[:, None] * p.floor_lever)  # (K, 1)
        self.qpos = torch.zeros(self.num_envs, 4, **f32)
        self.qvel = torch.zeros(self.num_envs, 4, **f32)
        self._plans: list[FloorPlan] = []
        self.set_plans(plans)

    # ------------------------------------------------------------------ layouts (host work)
    def set_plans(self, plans: Sequence[FloorPlan], env_idx=None) -> None:
        """The plans of all N envs (``env_idx`` None) or of rows ``env_idx`` (LongTensor / list (b,), one plan
        each): rebuilds the per-env box tables (host work, once per layout change). Poses are kept."""
        if env_idx is None:
            if len(plans) != self.num_envs:
                raise ValueError(f"need {self.num_envs} plans, got {len(plans)}")
            new = list(plans)
        else:
            new = list(self._plans)
            for k, i in enumerate(torch.as_tensor(env_idx).reshape(-1).tolist()):
                new[i] = plans[k]
        self._plans = new
        uniq: dict[int, int] = {}
        for pl in new:
            uniq.setdefault(id(pl), len(uniq))
        tabs = [_plan_tables(pl) for pl in {id(pl): pl for pl in new}.values()]
        cells = max(t[4][0] * t[4][1] for t in tabs)
        walls, slabs = [np.full((1, 6), _FAR, np.float32)], [np.full((1, 5), _FAR, np.float32)]
        w_lists, s_lists, w_off, s_off = [], [], [], []
        for wb, sb, _, origin, shape in tabs:
            w_off.append(sum(map(len, walls)))
            s_off.append(sum(map(len, slabs)))
            walls.append(wb)
            slabs.append(sb)
            w_lists.append(_cell_lists(wb[:, [0, 1, 3, 4]], origin, shape))
            s_lists.append(_cell_lists(sb[:, :4], origin, shape))
        dev, f32 = self.device, torch.float32
        # coordinate planes (6, M) / (5, S): a gather by (B, N) cell lists gives one contiguous (B, N) per coordinate
        self._wall_planes = torch.from_numpy(np.ascontiguousarray(np.concatenate(walls).T)).to(dev)
        self._slab_planes = torch.from_numpy(np.ascontiguousarray(np.concatenate(slabs).T)).to(dev)
        self._wall_cells = torch.from_numpy(_padded(w_lists, w_off, cells)).to(dev)
        self._slab_cells = torch.from_numpy(_padded(s_lists, s_off, cells)).to(dev)
        pid = np.array([uniq[id(pl)] for pl in new])
        self._cell_base = torch.from_numpy(pid * cells).to(dev)
        self._origin = torch.tensor([tabs[k][3] for k in pid], dtype=f32, device=dev)
        self._grid = torch.tensor([tabs[k][4] for k in pid], dtype=torch.long, device=dev)  # (N, 2) rows, cols
        n_ramps = max(len(t[2]) for t in tabs)
        self._ramp = None  # no ramp in any plan: the ramp code is skipped
        if n_ramps:
            rp = np.zeros((len(new), n_ramps, 8), np.float32)
            rp[:, :, 2:6] = [_FAR, _FAR, _FAR + 1, _FAR + 1]
            for i, k in enumerate(pid):
                rp[i, : len(tabs[k][2])] = tabs[k][2]
            ay, up = rp[..., 0] > 0.5, rp[..., 1] > 0  # climbs along y; toward + axis
            s0, s1 = np.where(ay, rp[..., 3], rp[..., 2]), np.where(ay, rp[..., 5], rp[..., 4])
            u0, u1 = np.where(ay, rp[..., 2], rp[..., 3]), np.where(ay, rp[..., 4], rp[..., 5])
            slope = np.where(up, 1.0, -1.0) * (rp[..., 7] - rp[..., 6]) / (s1 - s0)  # dz / d(axis)
            cols = dict(ay=ay, up=up, s0=s0, s1=s1, u0=u0, u1=u1, zl=rp[..., 6], zh=rp[..., 7], slope=slope,
                        edge=np.where(up, s1, s0))  # edge: the top edge's line
            self._ramp = {k: torch.from_numpy(np.ascontiguousarray(v.T, dtype=bool if v.dtype == bool else np.float32))
                          .to(dev) for k, v in cols.items()}  # each (R, N)
        # no slab or ramp in any plan (single-floor tiers): the body stays on the z limit, the support code is skipped
        self._supports = bool(n_ramps or any(len(t[1]) for t in tabs))
        self._floor_height = torch.tensor([pl.floor_height for pl in new], dtype=f32, device=dev)
        self._top_floor = torch.tensor([pl.num_floors - 1 for pl in new], dtype=f32, device=dev)

    # ------------------------------------------------------------------ state
    def place(self, env_idx, x, y, yaw, floor) -> None:
        """Teleport rows ``env_idx`` (LongTensor (b,) with (b,) values, or a bool mask (N,) with (N,) values)
        to (x, y, yaw) on ``floor`` at zero velocity, z = floor * floor_height (less 5 mm above the ground floor:
        it settles onto the slab), as RoomCoverageEnv._initialize_episode does."""
        idx = torch.as_tensor(env_idx, device=self.device)
        fl = torch.as_tensor(floor, device=self.device).float()
        fh = self._floor_height if idx.dtype == torch.bool else self._floor_height[idx]
        z = fl * fh - torch.where(fl > 0, 0.005, 0.0)
        row = torch.stack([torch.as_tensor(v, dtype=torch.float32, device=self.device).expand_as(fl)
                           for v in (x, y)] + [z, torch.as_tensor(yaw, dtype=torch.float32, device=self.device)
                                               .expand_as(fl)], 1)
        if idx.dtype == torch.bool:
            self.qpos = torch.where(idx[:, None], row, self.qpos)
            self.qvel = torch.where(idx[:, None], torch.zeros_like(row), self.qvel)
        else:
            self.qpos = self.qpos.index_copy(0, idx, row)
            self.qvel = self.qvel.index_fill(0, idx, 0.0)

    def get_state(self) -> torch.Tensor:
        """(N, 8) float32: qpos then qvel."""
        return torch.cat([self.qpos, self.qvel], 1)

    def set_state(self, state: torch.Tensor, env_idx=None) -> None:
        """Rows of ``state`` (b, 8) into envs ``env_idx`` (default all N)."""
        state = torch.as_tensor(state, dtype=torch.float32, device=self.device).reshape(-1, 8)
        if env_idx is None:
            self.qpos, self.qvel = state[:, :4].clone(), state[:, 4:].clone()
        else:
            idx = torch.as_tensor(env_idx, device=self.device).long()
            self.qpos = self.qpos.index_copy(0, idx, state[:, :4])
            self.qvel = self.qvel.index_copy(0, idx, state[:, 4:])

    def base_pose(self) -> torch.Tensor:
        """(N, 4) float32: x, y, z, yaw wrapped to [-pi, pi) (as Rover.base_pose)."""
        yaw = torch.remainder(self.qpos[:, 3] + math.pi, 2 * math.pi) - math.pi
        return torch.cat([self.qpos[:, :3], yaw[:, None]], 1)

    def body_velocity(self) -> torch.Tensor:
        """(N, 4) float32: forward, left, up (m/s) and yaw rate (rad/s) in the body frame (as Rover.body_velocity)."""
        c, s = torch.cos(self.qpos[:, 3]), torch.sin(self.qpos[:, 3])
        d = self.qvel
        return torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2], d[:, 3]], 1)

    def floor(self) -> torch.Tensor:
        """(N,) int64: the nearest floor to the body's height, clamped to the plan's floors (as _pose_floor)."""
        return torch.minimum(torch.round(self.qpos[:, 2] / self._floor_height).clamp(min=0), self._top_floor).long()

    # ------------------------------------------------------------------ motion
    # Per-box tensors are (B, N): box slot first, so reductions over boxes run across contiguous env rows.
    def step(self, cmd: torch.Tensor) -> None:
        """One control step of all N envs: ``cmd`` (N, 2) float32 body-frame (v m/s, omega rad/s) on ``device``."""
        if self._native and native_step(self, cmd):
            return
        cmd = torch.as_tensor(cmd, dtype=torch.float32, device=self.device).reshape(-1, 2)
        yaw = self.qpos[:, 3]
        # the controller's world-frame targets, from the yaw at the start of the control step
        vt = torch.stack([cmd[:, 0] * torch.cos(yaw), cmd[:, 0] * torch.sin(yaw), cmd[:, 1]], 1)
        ij = torch.floor((self.qpos[:, :2] - self._origin) / _CELL).long()
        col = torch.minimum(ij[:, 0].clamp(min=0), self._grid[:, 1] - 1)
        row = torch.minimum(ij[:, 1].clamp(min=0), self._grid[:, 0] - 1)
        flat = self._cell_base + row * self._grid[:, 1] + col
        walls = self._wall_planes[:, self._wall_cells[flat].T].unbind(0)  # 6 x (B, N): the boxes reachable now
        slabs = self._slab_planes[:, self._slab_cells[flat].T].unbind(0)  # 5 x (S, N)
        self._rescue(walls)
        support = self._support(self.qpos[:, 0], self.qpos[:, 1], self.qpos[:, 2], slabs)
        for _ in range(self.substeps):
            support = self._substep(vt, walls, slabs, support)

    def _drive(self, v0: torch.Tensor, vt: torch.Tensor):
        """One substep of the x, y, yaw drives from velocity v0 toward vt ((N, 3) each), summed in closed form
        over the TGS iterations -> (displacement (N, 3), end velocity (N, 3)). Iteration i's velocity is
        v0 + (vt - v0)(1 - r^i) until the impulse bound |dv| <= lim binds, then v0 +- lim."""
        it = self.params.iterations
        r, lim = self._r, self._lim
        delta = vt - v0
        s = 1.0 - lim / delta.abs().clamp_min(1e-12)  # > 0 where the bound binds within this substep
        k = torch.where(s > 0, torch.floor(torch.log(s.clamp_min(1e-30)) / torch.log(r)), torch.full_like(s, it))
        k = k.clamp(0, it)  # iterations before the bound binds
        rk = torch.pow(r, k)
        sgn = torch.sign(delta)
        free = k - r * (1 - rk) / (1 - r)  # sum over those iterations of (1 - r^i)
        disp = (self.dt / it) * (it * v0 + delta * free + sgn * lim * (it - k))
        return disp, v0 + torch.where(k >= it, delta * (1 - rk), sgn * lim)

    def _support(self, x, y, zref, slabs):
        """Height (N,) the link origin rests at on the slabs / ramps under the disc at (x, y) (N,) that a body
        at ``zref`` can ride onto (-inf: none; the z limit 0 is not one), and the ramp's gradient gx, gy (N,)."""
        prm, rad = self.params, ROVER_RADIUS
        zero = torch.zeros_like(x)
        if not self._supports:
            return torch.full_like(x, -math.inf), zero, zero
        top_ok = zref + prm.clearance + prm.step_height
        x0, y0, x1, y1, top = slabs
        gx, gy = torch.relu(torch.maximum(x0 - x, x - x1)), torch.relu(torch.maximum(y0 - y, y - y1))
        hs = torch.where((gx * gx + gy * gy < rad * rad) & (top <= top_ok), top, -math.inf).max(0).values
        if self._ramp is None:
            return hs - prm.clearance, zero, zero
        rp = self._ramp
        s, u = torch.where(rp["ay"], y, x), torch.where(rp["ay"], x, y)
        du = (u - torch.maximum(torch.minimum(u, rp["u1"]), rp["u0"])).abs()
        reach = torch.sqrt(torch.relu(rad * rad - du * du))  # half chord of the disc along the climb
        rim = torch.where(rp["up"], s + reach, s - reach)  # the disc's uphill-most point: a flat disc rests on it
        srim = torch.maximum(torch.minimum(rim, rp["s1"]), rp["s0"])
        hr = rp["zl"] + rp["slope"] * (srim - torch.where(rp["up"], rp["s0"], rp["s1"]))
        over = (du < rad) & (s + reach > rp["s0"]) & (s - reach < rp["s1"]) & (hr <= top_ok)
        best, j = torch.where(over, hr, -math.inf).max(0, keepdim=True)
        # the slope under the rim; none once the rim is past the top edge (the body sits on that edge)
        slope = torch.where(srim == rim, rp["slope"], 0.0).gather(0, j)[0]
        slope = torch.where(best[0] > hs, slope, 0.0)
        ay = rp["ay"].gather(0, j)[0]
        return torch.maximum(hs, best[0]) - prm.clearance, torch.where(ay, zero, slope), torch.where(ay, slope, zero)

    @staticmethod
    def _walls_at(x, y, walls, zmask):
        """Distances (B, N) from (x, y) (N,) to the boxes (+inf for boxes not at the body's height) and their
        outward normals nx, ny (B, N); a centre inside a box (see _rescue) reads distance 0."""
        x0, y0, _, x1, y1, _ = walls
        dx, dy = x - torch.clamp(x, x0, x1), y - torch.clamp(y, y0, y1)
        d2 = dx * dx + dy * dy
        inv = torch.rsqrt(d2.clamp_min(1e-18))
        return torch.where(zmask, d2 * inv, math.inf), dx * inv, dy * inv

    def _rescue(self, walls) -> None:
        """A centre inside a wall box (a state set from outside; the motion never gets there) leaves through the
        box's nearest face, once per control step."""
        x, y, z = self.qpos[:, 0], self.qpos[:, 1], self.qpos[:, 2]
        x0, y0, z0, x1, y1, z1 = walls
        ex, ey = torch.minimum(x - x0, x1 - x), torch.minimum(y - y0, y1 - y)
        at = (z0 < z + ROVER_HEIGHT) & (z1 > z + self.params.clearance) & (ex >= 0) & (ey >= 0)
        depth, j = torch.where(at, torch.minimum(ex, ey), -1.0).max(0, keepdim=True)
        sel = [w.gather(0, j)[0] for w in (x0, y0, x1, y1)]
        ex, ey = ex.gather(0, j)[0], ey.gather(0, j)[0]
        inside = depth[0] >= 0
        out = depth[0] + ROVER_RADIUS
        nx = torch.where(ex < ey, torch.where(x - sel[0] < sel[2] - x, -1.0, 1.0), 0.0)
        ny = torch.where(ex < ey, 0.0, torch.where(y - sel[1] < sel[3] - y, -1.0, 1.0))
        self.qpos = torch.where(inside[:, None], torch.stack([x + nx * out, y + ny * out, z, self.qpos[:, 3]], 1),
                                self.qpos)

    def _vertex_torque(self, yaw, cx, cy, force, lever: float):
        """Yaw torque (N m) of a contact force ``force`` pushing the body away from the contact direction (cx, cy):
        PhysX's cylinder touches at the vertex of its ``sides``-gon nearest that direction, off it by phi."""
        step = 2 * math.pi / self.params.sides
        phi = torch.remainder(yaw + self.params.vertex_phase - torch.atan2(cy, cx) + step / 2, step) - step / 2
        return lever * force * torch.sin(phi)

    def _contact_force(self, vtx, vty, nx, ny):
        """Force (N) a wall of normal (nx, ny) takes from drives heading for (vtx, vty): what stops their push
        into it, at most what the drive nearest the normal can give (its force limit). Broadcasting shapes."""
        into = torch.relu(-(vtx * nx + vty * ny)) * self._keff[0]
        return torch.minimum(into, self.params.force_limit / torch.maximum(nx.abs(), ny.abs()).clamp_min(1e-6))

    def _push_out(self, x, y, vx, vy, v0, vt, walls, zmask, passes: int):
        """(x, y) (N,) out of the deepest wall box, ``passes`` times (a corner takes two), as the drives give way:
        the contact's impulse (stopping the momentum of the substep's start velocity ``v0`` into the wall, then
        the drives' push) moves both joints by impulse / k_eff; what is left goes along the joint nearest the
        normal (the one at its force limit). (vx, vy) gives by the push, then keeps none of it into the wall.
        Returns x, y, vx, vy and the last pass's (distances, nx, ny) (B, N) before its push."""
        kx, ky = self._keff[0], self._keff[1]
        for _ in range(passes):
            geo = d, nx, ny = self._walls_at(x, y, walls, zmask)
            dmin, j = d.min(0, keepdim=True)
            n1, n2 = nx.gather(0, j)[0], ny.gather(0, j)[0]
            pen = torch.relu(ROVER_RADIUS - dmin[0])  # 0: no box hit, and all below is 0 too
            force = self._contact_force(vt[0], vt[1], n1, n2)
            impulse = self.params.mass_x * torch.relu(-(v0[0] * n1 + v0[1] * n2)) + force * self.dt
            impulse = torch.minimum(impulse, pen * kx)
            ax = (n1.abs() >= n2.abs()).float()
            na = n1 * ax + n2 * (1.0 - ax)  # the normal's component along the joint nearest it (|na| >= 0.7)
            na = torch.where(na == 0, 1.0, na)  # no normal: a box not at the body's height over its centre
            rest = torch.relu(pen - impulse / kx) / na
            x = x + impulse * n1 / kx + rest * ax
            y = y + impulse * n2 / ky + rest * (1.0 - ax)
            give = torch.minimum(force, impulse / self.dt)
            vx, vy = vx + give * n1 / kx, vy + give * n2 / ky
            vn = torch.clamp(vx * n1 + vy * n2, max=0.0) * (pen > 0) / na
            vx, vy = vx - vn * ax, vy - vn * (1.0 - ax)
        return x, y, vx, vy, geo

    def _substep(self, vt, walls, slabs, support):
        """One physics substep of all N envs; ``support`` = _support at the current pose; returns the new one."""
        prm, rad, dt = self.params, ROVER_RADIUS, self.dt
        kx, ky, kw = self._keff
        x0, y0, z0, yaw0 = self.qpos.unbind(1)
        v0 = self.qvel[:, 0], self.qvel[:, 1]
        vtx, vty = vt[:, 0], vt[:, 1]
        disp, v1 = self._drive(self.qvel[:, [0, 1, 3]], vt)
        dx, dy, dw = disp.unbind(1)
        # a slab or ramp under the body (not the z limit: no contact there): the ramp's push-back, and the
        # weight on a ring of points (on a ramp all on the uphill rim), each with friction against its own slip
        # (slide plus turn there), so sliding and turning share the friction
        zs0, gx, gy = support
        if self._supports:
            weight = prm.mass_z * prm.gravity * ((zs0 > 0) & (z0 - zs0 < 1e-3)).float()
            dx, dy = dx - weight * gx * dt / kx, dy - weight * gy * dt / ky
            ramp = (gx != 0) | (gy != 0)
            gn = torch.sqrt(gx * gx + gy * gy).clamp_min(1e-12)
            rx = torch.where(ramp, gx / gn * rad, self._ring[0])  # (K, N) contact points
            ry = torch.where(ramp, gy / gn * rad, self._ring[1])
            sx, sy = dx - dw * ry, dy + dw * rx
            sl = torch.sqrt(sx * sx + sy * sy).clamp_min(1e-12)
            travel = _RING * (dt / kx + (rx * rx + ry * ry) * dt / kw)  # a point's slip per N of all the points
            f = torch.minimum((prm.floor_friction / _RING) * weight, sl / travel) / sl
            dx, dy = dx - (f * sx).sum(0) * dt / kx, dy - (f * sy).sum(0) * dt / ky
            dw = dw - (f * (rx * sy - ry * sx)).sum(0) * dt / kw
            # the ramp's push-back acts at the polygon's lowest-reaching vertex on the uphill rim (see the walls)
            dw = dw + self._vertex_torque(yaw0, gx, gy, weight * gn * ramp, prm.ramp_vertex_lever) * dt / kw
        # walls: out of them (see _push_out), then their friction: the push into each times wall_friction,
        # against the slide of the contact point (the body's along the wall plus the rim's turn)
        zmask = (walls[2] < z0 + ROVER_HEIGHT) & (walls[5] > z0 + prm.clearance)
        x, y, vx, vy, (d, nx, ny) = self._push_out(x0 + dx, y0 + dy, v1[:, 0], v1[:, 1], v0, (vtx, vty),
                                                   walls, zmask, 2)
        normal = self._contact_force(vtx, vty, nx, ny) * (d < rad + 1e-3)
        mx, my = x - x0, y - y0
        mn = mx * nx + my * ny
        sx, sy = mx - mn * nx + dw * rad * ny, my - mn * ny - dw * rad * nx
        sl = torch.sqrt(sx * sx + sy * sy).clamp_min(1e-12)
        travel = dt / kx + prm.wall_lever ** 2 * dt / kw  # the contact point's travel per N of friction
        f = torch.minimum(prm.wall_friction * normal, sl / travel)  # sliding friction, or as much as sticks it
        fx, fy = f * sx / sl, f * sy / sl
        torque = prm.wall_lever * (nx * fy - ny * fx).sum(0)
        # the touching vertex sits phi off the wall's normal: the push there turns the body too (the two
        # strongest contacts); on one wall it rolls along it, wedged against walls of two directions the
        # friction left unused holds it
        top, j = normal.topk(min(2, len(normal)), dim=0)
        n1, n2 = nx.gather(0, j), ny.gather(0, j)
        vtx_t = self._vertex_torque(yaw0, -n1, -n2, top, prm.vertex_lever).sum(0)
        wedged = ((nx * n2[0] - ny * n1[0]).abs() > 0.3) & (normal > 0)
        hold = torch.where(wedged.any(0), prm.wall_lever * (prm.wall_friction * normal - f).sum(0), 0.0)
        dw = dw + (torque + torch.sign(vtx_t) * torch.relu(vtx_t.abs() - hold)) * dt / kw
        # friction never reverses the contact point's slide: it moves the body along the wall it touches (at a
        # corner by up to f dt / k_eff < 1 mm into the other one, which the next substep's push-out takes back)
        x, y = x - fx.sum(0) * dt / kx, y - fy.sum(0) * dt / ky
        if self._ramp is not None:
            x, y, vx, vy = self._ramp_edge(x0, y0, x, y, vx, vy, z0)
        # height: gravity, then the support under the new disc (or the z limit) stops the fall
        vz = self.qvel[:, 2] - prm.gravity * dt
        z1 = z0 + vz * dt
        new = self._support(x, y, z0, slabs)
        zs1 = new[0].clamp_min(0.0)
        rest = z1 <= zs1
        vz = torch.where(rest, (zs1 - zs0.clamp_min(0.0)) / dt, vz)
        z1 = torch.where(rest, zs1, z1)
        yaw = yaw0 + dw  # PhysX keeps a revolute joint's position in (-2 pi, 2 pi], by jumps of 4 pi
        yaw = yaw - 4 * math.pi * ((yaw > 2 * math.pi).float() - (yaw <= -2 * math.pi).float())
        self.qpos = torch.stack([x, y, z1, yaw], 1)
        self.qvel = torch.stack([vx, vy, vz, v1[:, 2]], 1)
        return new

    def _ramp_edge(self, x0, y0, x, y, vx, vy, z0):
        """PhysX stops the body for one substep where its disc's leading point crosses a ramp's top edge (the
        slab's face going up, the ramp's end face going down): (x, y) (N,) back to the crossing, the velocity
        along the ramp zeroed."""
        rp, rad = self._ramp, ROVER_RADIUS
        ay = rp["ay"]
        sa, sb, u = torch.where(ay, y0, x0), torch.where(ay, y, x), torch.where(ay, x, y)
        edge, fwd = rp["edge"], sb > sa
        lead = torch.where(fwd, rad, -rad)
        hit = torch.where(fwd, (sa + lead < edge) & (sb + lead >= edge), (sa + lead > edge) & (sb + lead <= edge))
        hit &= (u > rp["u0"] - rad) & (u < rp["u1"] + rad) & ((z0 + self.params.clearance - rp["zh"]).abs() < 0.1)
        k = hit.float().argmax(0, keepdim=True)
        stop = (edge - lead).gather(0, k)[0]  # the axis coordinate where the leading point meets the edge
        hx, hy = hit.any(0) & ~ay.gather(0, k)[0], hit.any(0) & ay.gather(0, k)[0]
        return torch.where(hx, stop, x), torch.where(hy, stop, y), torch.where(hx, 0.0, vx), torch.where(hy, 0.0, vy)
