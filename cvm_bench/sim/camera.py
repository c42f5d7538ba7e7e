"""The rover's forward camera in torch: depth and flat-shaded colour images of N floor plans at once.

:class:`TorchCamera` is the batched torch twin of the ManiSkill env's egocentric depth
(``RoomCoverageEnv._raycast_depth``). On plans with one floor, no ramps and full-height walls
(``exact``) it is the column scheme of :class:`cvm_bench.tasks.rover_sensing.ColumnDepth`: one 2-D wall
cast per image column, and ColumnDepth's float64 per-pixel rule evaluated once per column (where the
wall's top cuts it) and once per row (the floor's depth), so a pixel costs a few int16 operations.
Otherwise one ray per pixel against the plan's boxes, as :meth:`cvm_bench.coverage.PlanRaycaster.depth_image`
casts against the plan mesh. Every tensor lives on ``device``; a call does no host sync on an
accelerator and loops in Python over box slots and env chunks, never over envs. No SAPIEN or open3d.

Camera frame as the references: row 0 is the top of the image, column 0 its left; a pixel of
offsets (u right, v down) looks along ``forward - u * left - v * up``, so its ray parameter is the
z-depth. The per-pixel cast: walls and the slabs of upper floors are axis-aligned boxes grouped in
"classes" of one z-range (a class per floor's walls, one per slab level), floor 0 is the plane z = 0,
a ramp is its wedge (the box of its footprint and height cut by its slope plane). A class whose
z-range holds the camera meets a pixel's ray where the column's 2-D ray first enters one of its
footprints, if the ray is then inside the z-range (one value per column, one bound per row); a class
above or below the camera is seen by one half of the rows only, and is cast there box by box, nearest
entry first. Misses are pushed past ``_NONE`` by arithmetic, not masks (see :func:`_penalised`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.grid import wall_table
from cvm_bench.coverage.kernels import slab_distances
from cvm_bench.coverage.native import load as load_native
from cvm_bench.devices import host_reads_free
from cvm_bench.tasks.rover_spec import (
    CAMERA_FOV_DEG,
    CORRIDOR_COLOUR,
    GOAL_COLOUR,
    GOAL_POST,
    RAMP_COLOUR,
    ROOM_COLOURS,
    WALL_COLOUR,
)

__all__ = ["TorchCamera"]

BACKGROUND, WALL, RAMP, GOAL, ROOM0 = 0, 1, 2, 3, 4  # palette slots; room k of a plan is ROOM0 + k
_FLOOR0 = -1  # palette index of a floor-0 plane hit until the raster names its room
_CELL = 0.1  # m, room raster of floor 0 (generated plans' room edges lie on this grid: exact there)
_SENT = 0x4000  # int16 "nothing" of the exact mm image: above every depth, cleared by one bitwise and
_INF = math.inf
_BIG, _NONE = 1e35, 1e20  # a missed entry is pushed to >= _NONE by a penalty of (entry - exit) * _BIG


def _host_tables(plan: FloorPlan) -> dict:
    """Numpy tables of one plan (built once per plan; see TorchCamera.set_plans)."""
    if len(plan.rooms) > 255 - ROOM0:
        raise ValueError(f"TorchCamera takes plans of at most {255 - ROOM0} rooms (uint8 palette), got {len(plan.rooms)}")
    wb = np.asarray(plan.wall_boxes(), dtype=np.float64).reshape(-1, 6)
    exact = (plan.num_floors == 1 and not plan.ramps and bool(np.allclose(wb[:, 2], 0.0))
             and bool(np.allclose(wb[:, 5], plan.wall_height)))
    w0 = wall_table([plan])[0, 0]
    boxes, pal = [wb], [np.full(len(wb), WALL)]
    upper_wells = {rp.rooms[1] for rp in plan.ramps}  # as geometry.floor_boxes: no slab over a ramp
    for k, room in enumerate(plan.rooms):  # slabs of upper floors; floor 0 is the plane z = 0
        if room.floor > 0 and k not in upper_wells:
            z1 = room.floor * plan.floor_height
            boxes.append(np.array([(x0, y0, z1 - plan.slab_thickness, x1, y1, z1) for x0, y0, x1, y1 in room.rects]))
            pal.append(np.full(len(room.rects), ROOM0 + k))
    boxes, pal = np.concatenate(boxes).reshape(-1, 6), np.concatenate(pal)
    zkeys = np.round(boxes[:, [2, 5]], 9)
    classes = [(z, boxes[(zkeys == z).all(1)][:, [0, 1, 3, 4]], pal[(zkeys == z).all(1)])
               for z in np.unique(zkeys, axis=0)]
    ramps = []
    for i, rp in enumerate(plan.ramps):
        v = plan.ramp_vertices(i)  # v[0]: low edge at the low floor, v[4]: high edge at the high floor
        a = 0 if rp.axis == "x" else 1
        slope = (v[4, 2] - v[0, 2]) / (v[4, a] - v[0, a])
        ab = (slope, 0.0) if a == 0 else (0.0, slope)  # top surface z = ab . (x, y) + c
        ramps.append([*rp.rect, v[0, 2], v[4, 2], *ab, v[0, 2] - slope * v[0, a]])
    x0, y0, x1, y1 = plan.bounds()
    ox, oy = math.floor(x0 / _CELL + 1e-9) * _CELL, math.floor(y0 / _CELL + 1e-9) * _CELL
    w, h = int(math.ceil((x1 - ox) / _CELL - 1e-9)), int(math.ceil((y1 - oy) / _CELL - 1e-9))
    gx, gy = np.meshgrid(ox + (np.arange(w) + 0.5) * _CELL, oy + (np.arange(h) + 0.5) * _CELL)
    room = plan.room_at(gx, gy, 0)
    colours = [ROOM_COLOURS[k % len(ROOM_COLOURS)] if r.kind == "room" else CORRIDOR_COLOUR
               for k, r in enumerate(plan.rooms)]
    palette = np.array([(0, 0, 0), WALL_COLOUR, RAMP_COLOUR, GOAL_COLOUR, *colours], dtype=np.float64)
    return {"exact": exact, "walls0": w0[~np.isnan(w0).any(1)], "classes": classes,
            "ramps": np.array(ramps, dtype=np.float64).reshape(-1, 9), "top": plan.wall_height,
            "fh": plan.floor_height, "origin": (ox, oy),
            "raster": np.where(room >= 0, ROOM0 + room, BACKGROUND).astype(np.uint8),
            "palette": np.rint(palette * 255).astype(np.uint8)}


def _sizes(t: dict) -> dict:
    return {"m0": len(t["walls0"]), "c": len(t["classes"]), "mc": max(len(c[1]) for c in t["classes"]),
            "r": len(t["ramps"]), "h": t["raster"].shape[0], "w": t["raster"].shape[1], "p": len(t["palette"])}


def _pack(tabs: list[dict], pads: dict) -> dict:
    """Padded numpy rows of plans' tables (NaN boxes and ramps never hit; padded classes are empty)."""
    n = len(tabs)
    out = {"walls0": np.full((n, max(pads["m0"], 1), 4), np.nan, np.float32),
           "cls_rect": np.full((n, pads["c"], pads["mc"], 4), np.nan, np.float32),
           "cls_z": np.zeros((n, pads["c"], 2)), "cls_pal": np.zeros((n, pads["c"], pads["mc"]), np.int64),
           "ramps": np.full((n, pads["r"], 9), np.nan), "raster": np.zeros((n, pads["h"], pads["w"]), np.uint8),
           "grid": np.zeros((n, 4)), "palette": np.zeros((n, pads["p"], 3), np.uint8),
           "top": np.array([t["top"] for t in tabs]), "fh": np.array([t["fh"] for t in tabs])}
    for i, t in enumerate(tabs):  # once per layout change
        out["walls0"][i, : len(t["walls0"])] = t["walls0"]
        for c, (z, rect, pal) in enumerate(t["classes"]):
            out["cls_z"][i, c], out["cls_rect"][i, c, : len(rect)], out["cls_pal"][i, c, : len(pal)] = z, rect, pal
        out["ramps"][i, : len(t["ramps"])] = t["ramps"]
        h, w = t["raster"].shape
        out["raster"][i, :h, :w] = t["raster"]
        out["grid"][i] = (*t["origin"], w, h)
        out["palette"][i, : len(t["palette"])] = t["palette"]
    return out


def _penalised(entry, exit_):
    """entry where entry <= exit_, else a value >= _NONE: max(entry, (entry - exit_) * _BIG), no mask
    (on the CPU a masked fill or a where costs ~15 times a max). exit_ is never +inf (nor NaN) here."""
    return torch.maximum(entry, (entry - exit_).mul_(_BIG))


def _intervals(px, py, dx, dy, rects):
    """Ray parameters where the column rays (px, py) + t (dx, dy) are inside axis-aligned footprints.

    px, py: (n,) float32; dx, dy: (n, S) float32; rects: (n, M, 4) float32 [x0, y0, x1, y1] ->
    (t_in, t_out) (n, S, M) float32; t_in may be negative (origin inside), >= _NONE on a miss or when
    the footprint is wholly behind; NaN rects (padding): t_in inf, t_out -inf."""
    tiny = 1e-12
    ix = 1.0 / torch.where(dx.abs() < tiny, torch.full_like(dx, tiny), dx)[..., None]
    iy = 1.0 / torch.where(dy.abs() < tiny, torch.full_like(dy, tiny), dy)[..., None]
    rel = (rects - torch.stack([px, py, px, py], -1)[:, None])[:, None]  # (n, 1, M, 4)
    ax, bx, ay, by = rel[..., 0] * ix, rel[..., 2] * ix, rel[..., 1] * iy, rel[..., 3] * iy
    t_in = torch.maximum(torch.minimum(ax, bx), torch.minimum(ay, by))
    t_out = torch.minimum(torch.maximum(ax, bx), torch.maximum(ay, by))
    behind = torch.maximum(t_in - t_out, t_out.neg()).mul_(_BIG)  # > 0: entry after exit, or exit behind
    return torch.maximum(t_in, behind).nan_to_num_(nan=_INF), t_out.nan_to_num_(nan=-_INF)


def _z_range(h, v, z0, z1):
    """Ray parameters (lo, hi) at which rows of down-offsets v ((S,) float64) from heights h ((n, 1)
    float64) are between z0 and z1 ((n, K) float64) -> (n, K, S) float32 each."""
    a = (h - z1)[..., None] / v  # v != 0: an odd S's level middle row divides by a tiny offset
    b = (h - z0)[..., None] / v
    return torch.minimum(a, b).float(), torch.maximum(a, b).float()


def _first_entry(s_in, s_out, q, qh, ids):
    """Nearest entry of rows into a class of boxes: s_in, s_out (m, S, K) float32 columns' intervals
    sorted by entry (>= _NONE: none); q, qh (m, H, 1) float32 where the rows enter and leave the
    class's z-range; ids (m, S, K) int64 palette indices or None -> (t (m, H, S) float32 (>= _NONE:
    none), palette indices or None)."""
    m, s, kk = s_in.shape
    best = torch.full((m, q.shape[1], s), _INF, device=s_in.device)
    e, x = torch.empty_like(best), torch.empty_like(best)
    pal = torch.zeros(best.shape, dtype=torch.long, device=best.device) if ids is not None else None
    for j in range(kk):  # box slots, nearest entry first (<= ~26: one floor's walls); no masks (see _penalised)
        torch.maximum(s_in[:, None, :, j], q, out=e)
        torch.minimum(s_out[:, None, :, j], qh, out=x)
        torch.maximum(e, torch.sub(e, x, out=x).mul_(_BIG), out=e)
        if pal is not None:
            pal = torch.where(e < best, ids[:, None, :, j], pal)
        torch.minimum(best, e, out=best)
    return best, pal


class TorchCamera:
    """Forward-camera images of N envs, one plan each (see the module docstring).

    plans: N :class:`FloorPlan`; image_size: S (square images); hfov_deg: the field of view (both
    axes); depth_far: m, depths beyond it read 0; device: where every table and output lives.
    ``exact``: every plan has one floor, no ramps and full-height walls, so :meth:`depth` is the
    column scheme, equal to ColumnDepth up to its open3d wall distances (float32 slab cast here); set it
    False to force the per-pixel cast (what :meth:`rgb` always casts). ``chunk_pixels``: the per-pixel
    cast works on env chunks of about this many pixels (default 2^18 on the CPU, 2^24 elsewhere).
    native: the C wall cast of :mod:`cvm_bench.coverage.native` on the CPU (same float32 operations as
    the torch one, which the other devices run).
    """

    def __init__(self, plans, image_size: int = 128, hfov_deg: float = CAMERA_FOV_DEG, depth_far: float = 10.0,
                 device="cpu", chunk_pixels: int | None = None, native: bool = True):
        self.size, self.depth_far, self.device = int(image_size), float(depth_far), torch.device(device)
        if self.size < 1 or not 0 < hfov_deg < 180 or not 0 < depth_far * 1000 < _SENT - 1:
            raise ValueError(f"need image_size >= 1, 0 < hfov_deg < 180, 0 < depth_far < 16.38 m (int16 mm); got "
                             f"{image_size}, {hfov_deg}, {depth_far}")
        s, dev = self.size, self.device
        self._f = f = (s / 2) / math.tan(math.radians(hfov_deg) / 2)
        u = (np.arange(s) + 0.5 - s / 2) / f  # offsets: right (columns), down (rows), as the references
        f64 = {"dtype": torch.float64, "device": dev}
        self._u = torch.tensor(u, **f64)
        self._angle = torch.tensor(-np.arctan(u), **f64)  # ColumnDepth's column yaws (left positive)
        self._norm = torch.tensor(np.sqrt(1.0 + u * u), **f64)
        v32 = u.astype(np.float32).astype(np.float64)  # the per-pixel reference's rays are float32
        self._v32 = torch.tensor(v32, **f64)
        self._vdiv = torch.tensor(np.where(v32 == 0, 1e-12, v32), **f64)
        self._v_ext = torch.tensor(np.concatenate([[-np.inf], u, [np.inf]]), **f64)  # rows -1 .. S
        self._pair = torch.tensor([0, 1], device=dev).view(2, 1, 1)  # rows r - 1, r in _v_ext
        self._rows1 = torch.arange(1, s + 1, dtype=torch.int16, device=dev).view(1, s, 1)
        self._half = s // 2  # rows 0..H-1 look up, rows S-H..S-1 look down
        self._native = load_native() if native and host_reads_free(dev) else None
        self._chunk = int(chunk_pixels or (1 << 18 if host_reads_free(dev) else 1 << 24))
        self._host: dict[int, tuple[FloorPlan, dict]] = {}
        self.plans: list[FloorPlan] = []
        self.set_plans(plans)

    @property
    def num_envs(self) -> int:
        return len(self.plans)

    # ------------------------------------------------------------------ plans (host work)
    def _tables(self, plan) -> dict:
        if not isinstance(plan, FloorPlan):
            raise ValueError(f"expected a FloorPlan, got {type(plan).__name__}")
        hit = self._host.get(id(plan))
        if hit is None or hit[0] is not plan:
            hit = self._host[id(plan)] = (plan, _host_tables(plan))
        return hit[1]

    def set_plans(self, plans, env_idx=None) -> None:
        """Replace every plan (env_idx None: ``plans`` are the N envs') or those of envs ``env_idx``
        (a sequence or tensor of len(plans) indices). Host work once per layout change: rows are
        rewritten in place when the new plans fit the current padding, else every table is rebuilt."""
        plans = list(plans)
        if env_idx is None:
            if not plans:
                raise ValueError("need at least one plan")
            self.plans, tabs = plans, [self._tables(p) for p in plans]
            self._pads = {k: max(_sizes(t)[k] for t in tabs) for k in _sizes(tabs[0])}
            self._set(_pack(tabs, self._pads), None)
        else:
            idx = torch.as_tensor(env_idx, dtype=torch.long).reshape(-1).cpu()
            if len(idx) != len(plans) or (len(idx) and (idx.min() < 0 or idx.max() >= self.num_envs)):
                raise ValueError(f"env_idx must hold {len(plans)} indices in 0..{self.num_envs - 1}")
            for i, p in zip(idx.tolist(), plans):
                self.plans[i] = p
            tabs = [self._tables(p) for p in plans]
            if all(_sizes(t)[k] <= self._pads[k] for t in tabs for k in self._pads):
                self._set(_pack(tabs, self._pads), idx.to(self.device))
            else:
                self.set_plans(self.plans)
                return
        live = {id(p) for p in self.plans}
        self._host = {k: v for k, v in self._host.items() if k in live}
        self.exact = all(self._host[id(p)][1]["exact"] for p in self.plans)

    def _set(self, arrays: dict, idx) -> None:
        if idx is None:
            self._t = {k: torch.as_tensor(v, device=self.device) for k, v in arrays.items()}
            return
        for k, v in arrays.items():
            self._t[k][idx] = torch.as_tensor(v, device=self.device)

    # ------------------------------------------------------------------ inputs
    def _pose(self, x, y, z, yaw):
        n = self.num_envs
        out = [torch.as_tensor(a, device=self.device).reshape(-1).double() for a in (x, y, z, yaw)]
        if any(a.shape != (n,) for a in out):
            raise ValueError(f"x, y, z, yaw must each hold {n} values (one per env)")
        return out

    # ------------------------------------------------------------------ exact column scheme
    def _wall_cast(self, px, py, cos, sin):
        """(N, S) float32 floor-0 wall distances of the column rays (the C kernel on the CPU)."""
        walls = self._t["walls0"]
        if self._native is None:
            return slab_distances(px, py, cos, sin, walls)
        d, (n, s) = torch.empty_like(cos), cos.shape
        self._native.slab_cast(P=n, R=s, M=walls.shape[1], px=px, py=py, cs=cos, sn=sin, boxes=walls, out=d,
                               work=torch.empty(2 * s, dtype=torch.float32))
        return d

    def _columns(self, x, y, z, yaw):
        """ColumnDepth's values per column and row: (t_floor (N, S - H) float64 floor z-depth of the rows
        that look down, t_wall (N, S) float64 wall z-depth of each column, rw (N, S) int64 first row
        whose ray meets that wall at or below its top)."""
        ang = yaw[:, None] + self._angle  # (N, S) world yaw of each column's ray, float64 as ColumnDepth
        cos, sin = torch.cos(ang).float().contiguous(), torch.sin(ang).float().contiguous()
        px, py = x.float().contiguous(), y.float().contiguous()  # the reference's rays are float32
        t_wall = self._wall_cast(px, py, cos, sin).double() / self._norm  # open3d's float32 d, then float64
        h, v, s = z[:, None], self._u, self.size
        t_floor = h / v[self._half:]  # (N, S - H) the rows that look down
        top = self._t["top"][:, None]
        # the wall shows in row r iff h - v_r t_wall <= top (ColumnDepth's float64 test, monotone in r):
        # the row r of the threshold offset, then that test itself at rows r - 1 and r (v_ext: the row
        # offsets between a -inf and a +inf row, so both rows exist) moves it by at most one
        r = torch.ceil(((h - top) / t_wall).nan_to_num_(0.0) * self._f + (s / 2 - 0.5)).clamp_(0, s).long()
        vr = self._v_ext.index_select(0, (r + self._pair).view(-1)).view(2, *r.shape)  # (2, N, S)
        return t_floor, t_wall, r + 1 - ((h - vr * t_wall) <= top).sum(0)

    def _exact_image(self, x, y, z, yaw, mm: bool, img: torch.Tensor) -> torch.Tensor:
        """img (N, S, S) int16 mm (mm) or float32 m of the column scheme, filled; the camera below the wall
        top (a rover on the floor), so every row that looks down sees the floor or the wall."""
        t_floor, t_wall, rw = self._columns(x, y, z, yaw)
        big = _SENT if mm else 1e9  # "nothing": above every depth

        def val(t):  # ColumnDepth's zeroing (float64; t >= 0, so inf and NaN fail it too), its float32
            keep = t <= self.depth_far  # cast, and for mm the env's np.rint(d * 1000)
            if mm:
                return torch.where(keep, torch.round(t.clamp(max=self.depth_far).float() * 1000.0).to(torch.int16), big)
            return torch.where(keep, t, big).float()

        hh = self._half
        wall, floor = val(t_wall), val(t_floor)
        # rows that look up: the wall from row rw down (above, the ray passes over its top), no floor
        up = torch.sub(self._rows1[:, :hh], rw.to(torch.int16)[:, None], out=img[:, :hh]).clamp_(0, 1)  # 1: shows
        up.mul_((wall & (_SENT - 1) if mm else wall.masked_fill(wall >= big, 0.0))[:, None])  # in place: no temporaries
        # rows that look down: the nearer of floor and wall, the one ColumnDepth keeps (rounding is monotone)
        low = torch.minimum(floor[:, :, None], wall[:, None], out=img[:, hh:])
        low.bitwise_and_(_SENT - 1) if mm else low.masked_fill_(low >= big, 0.0)
        return img

    # ------------------------------------------------------------------ per-pixel cast
    def _cast(self, x, y, z, yaw, palette: bool, goal=None, t_max=_INF):
        """By env chunks: (t (N, S, S) float32 z-depth of the first surface, >= _NONE where none (inf with
        the palette), boxes entered past t_max left out; palette index (N, S, S) int64 or None; goal post
        z-depth (N, S, S) float32 (inf: hidden by nothing but not hit) or None)."""
        n, s = self.num_envs, self.size
        step = max(1, self._chunk // (s * s))
        parts = [self._cast_chunk(slice(a, min(a + step, n)), x, y, z, yaw, palette, goal, t_max)
                 for a in range(0, n, step)]
        return tuple(None if p[0] is None else torch.cat(p) for p in zip(*parts))

    def _cast_chunk(self, sl, x, y, z, yaw, palette, goal, t_max):
        t = {k: v[sl] for k, v in self._t.items()}
        x, y, h, yaw = x[sl], y[sl], z[sl][:, None], yaw[sl]
        n, s, half = len(x), self.size, self._half
        cy, sy = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
        dx, dy = (cy + sy * self._u).float(), (sy - cy * self._u).float()  # (n, S) columns' directions
        px, py, v = x.float(), y.float(), self._v32
        best = torch.where(v > 0, h / self._vdiv, _INF).float()[:, :, None].expand(n, s, s).contiguous()
        pal = torch.full((n, s, s), _FLOOR0, dtype=torch.long, device=x.device) if palette else None

        def take(cand, ids):  # keep the nearer of what is seen so far and cand (ids: its palette indices)
            nonlocal pal
            if pal is not None:
                pal = torch.where(cand < best, ids, pal)
            torch.minimum(best, cand, out=best)

        c, mc = t["cls_rect"].shape[1:3]
        t_in, t_out = _intervals(px, py, dx, dy, t["cls_rect"].reshape(n, c * mc, 4))
        t_in, t_out = t_in.view(n, s, c, mc), t_out.view(n, s, c, mc)
        z0, z1 = t["cls_z"][..., 0], t["cls_z"][..., 1]  # (n, C)
        lo, hi = _z_range(h, self._vdiv, z0, z1)  # (n, C, S)
        inside = (z0 <= h) & (h <= z1)  # the class's z-range holds the camera: column values
        first, arg = t_in.clamp(min=0.0).min(-1)  # (n, S, C)
        first = first.masked_fill_(~inside[:, None], _INF)
        for k in range(c):
            take(_penalised(first[:, None, :, k], hi[:, k, :, None]),
                 t["cls_pal"][:, k].gather(1, arg[..., k])[:, None] if palette else None)
        # classes above (below) the camera: seen by the rows that look up (down), box by box, nearest first
        above, below = z0 > h, z1 < h
        rows = torch.arange(half, device=x.device)
        rows = torch.where(above[..., None], rows, s - half + rows)  # (n, C, H)
        q = lo.gather(2, rows).clamp_(min=0.0).masked_fill_(~(above | below)[..., None], _INF)
        qh = hi.gather(2, rows)
        if t_max < _INF:  # a box entered past depth_far shows as nothing anyway
            t_in = torch.maximum(t_in, (t_in - t_max).mul_(_BIG))
        s_in, order = t_in.sort(-1)
        s_out = t_out.gather(3, order)  # (n, S, C, Mc) sorted by entry
        cpu = host_reads_free(x.device)  # there a count is free to read: cast only the envs and slots that matter
        slots = (s_in < _NONE).sum(-1).amax((0, 1)).tolist() if cpu else [mc] * c
        for k in range(c):
            for sel, r0 in ((above[:, k], 0), (below[:, k], s - half)):
                envs = sel.nonzero()[:, 0] if cpu else slice(None)
                if cpu and (len(envs) == 0 or slots[k] == 0):
                    continue
                ids = t["cls_pal"][envs, k].gather(1, order[envs, :, k, : slots[k]].flatten(1)).view(
                    -1, s, slots[k]) if palette else None
                bh, ph = _first_entry(s_in[envs, :, k, : slots[k]], s_out[envs, :, k, : slots[k]],
                                      q[envs, k, :, None], qh[envs, k, :, None], ids)
                if not cpu:
                    bh = bh.masked_fill_(~sel[:, None, None], _INF)
                seen = best[envs, r0:r0 + half]
                if palette:
                    pal[envs, r0:r0 + half] = torch.where(bh < seen, ph, pal[envs, r0:r0 + half])
                best[envs, r0:r0 + half] = torch.minimum(seen, bh)
        for r in range(t["ramps"].shape[1]):  # wedges: footprint box cut by the top surface z <= a.(x, y) + c
            rp = t["ramps"][:, r]
            a_in, a_out = _intervals(px, py, dx, dy, rp[:, None, :4].float())
            envs = (a_in[:, :, 0] < _NONE).any(1).nonzero()[:, 0] if cpu else slice(None)  # envs facing it
            if cpu and len(envs) == 0:
                continue
            rp, hr = rp[envs], h[envs]
            lo_r, hi_r = _z_range(hr, self._vdiv, rp[:, 4:5], rp[:, 5:6])
            e = torch.maximum(a_in[envs, None, :, 0], lo_r[:, 0, :, None])
            x_ = torch.minimum(a_out[envs, None, :, 0], hi_r[:, 0, :, None])
            # g(t) = a.(x, y) + c - z along the ray, >= 0 inside: g0 + t g1 with g1 (m, S, S) per pixel
            g0 = (rp[:, 6] * x[envs] + rp[:, 7] * y[envs] + rp[:, 8] - hr[:, 0]).float()[:, None, None]
            g1 = ((rp[:, 6:7] * dx[envs] + rp[:, 7:8] * dy[envs])[:, None] + v[:, None]).float()
            tp = -g0 / g1
            e = torch.where(g1 > 0, torch.maximum(e, tp), e).clamp_(min=0.0)
            x_ = torch.where(g1 < 0, torch.minimum(x_, tp), x_)
            cand = _penalised(e, x_)
            if palette:
                pal[envs] = torch.where(cand < best[envs], RAMP, pal[envs])
            best[envs] = torch.minimum(best[envs], cand)
        post = None
        if goal is not None:  # the goal post: one more box, kept apart (the depth image never shows it)
            gx, gy, gz = goal[sl, 0].float(), goal[sl, 1].float(), goal[sl, 2].double() * t["fh"]
            rect = torch.stack([gx - GOAL_POST[0], gy - GOAL_POST[1], gx + GOAL_POST[0], gy + GOAL_POST[1]], -1)
            g_in, g_out = _intervals(px, py, dx, dy, rect[:, None])
            lo_g, hi_g = _z_range(h, self._vdiv, gz[:, None], gz[:, None] + 2 * GOAL_POST[2])
            e = torch.maximum(g_in[:, None, :, 0], lo_g[:, 0, :, None]).clamp_(min=0.0)
            post = _penalised(e, torch.minimum(g_out[:, None, :, 0], hi_g[:, 0, :, None]))
            post.masked_fill_(post >= _NONE, _INF)
        if palette:  # floor-0 hits: the room under the hit point, from the plan's raster
            xh, yh = px[:, None, None] + best * dx[:, None], py[:, None, None] + best * dy[:, None]
            g = t["grid"].float()
            ix = ((xh - g[:, 0, None, None]) / _CELL).floor().clamp_(-1, 1 << 20).long()
            iy = ((yh - g[:, 1, None, None]) / _CELL).floor().clamp_(-1, 1 << 20).long()
            w = t["raster"].shape[2]
            ok = (ix >= 0) & (iy >= 0) & (ix < g[:, 2, None, None]) & (iy < g[:, 3, None, None])
            cell = t["raster"].reshape(n, -1).gather(1, (iy.clamp(min=0) * w + ix.clamp(min=0)).reshape(n, -1)
                                                     .clamp_(max=t["raster"][0].numel() - 1))
            room = torch.where(ok, cell.view(n, s, s).long(), BACKGROUND)
            pal = torch.where(pal == _FLOOR0, room, pal).masked_fill_(best >= _NONE, BACKGROUND)
            best.masked_fill_(best >= _NONE, _INF)
        return best, pal, post

    # ------------------------------------------------------------------ images
    def _out(self, out, shape, dtype):
        if out is None:
            return torch.empty(shape, dtype=dtype, device=self.device)
        if out.shape != shape or out.dtype != dtype or out.device != self.device or not out.is_contiguous():
            raise ValueError(f"out must be a contiguous {dtype} tensor of shape {shape} on {self.device}")
        return out

    def depth(self, x, y, z, yaw, out: torch.Tensor | None = None) -> torch.Tensor:
        """Depth images. x, y: (N,) camera positions (m, already CAMERA_FORWARD ahead of the body);
        z: (N,) camera heights above floor 0 (body z + CAMERA_HEIGHT); yaw: (N,) rad -> (N, S, S)
        float32 z-depth in m on ``device``, 0 beyond ``depth_far`` or where nothing is hit; written
        into ``out`` when given (a buffer kept across steps spares the fresh pages of a new image)."""
        x, y, z, yaw = self._pose(x, y, z, yaw)
        img = self._out(out, (self.num_envs, self.size, self.size), torch.float32)
        if self.exact:
            return self._exact_image(x, y, z, yaw, False, img)
        t = self._cast(x, y, z, yaw, False, t_max=self.depth_far)[0]
        return img.copy_(t.masked_fill_(~(t <= self.depth_far), 0.0))

    def depth_mm(self, x, y, z, yaw, out: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`depth` as the env's observation: (N, S, S, 1) int16 mm, ``rint(depth * 1000)`` (into
        ``out`` when given)."""
        img = self._out(out, (self.num_envs, self.size, self.size, 1), torch.int16)
        if self.exact:
            self._exact_image(*self._pose(x, y, z, yaw), True, img[..., 0])
            return img
        return img.copy_(torch.round(self.depth(x, y, z, yaw) * 1000.0)[..., None])

    def rgb(self, x, y, z, yaw, goal=None) -> torch.Tensor:
        """Flat-shaded colour images of the per-pixel cast (not SAPIEN's renderer): walls WALL_COLOUR, a
        floor its room's colour (ROOM_COLOURS[k % 9] for rooms, CORRIDOR_COLOUR otherwise, as
        room_scene.build_plan), slab undersides their room's, ramps RAMP_COLOUR, the goal post
        GOAL_COLOUR where ``goal`` ((N, 3) x, y, floor) is given and the post is nearer than the scene;
        black where nothing is hit; colours darken with distance. Same poses as :meth:`depth` ->
        (N, S, S, 3) uint8 on ``device``."""
        x, y, z, yaw = self._pose(x, y, z, yaw)
        if goal is not None:
            goal = torch.as_tensor(goal, device=self.device)
            if goal.shape != (self.num_envs, 3):
                raise ValueError(f"goal must have shape ({self.num_envs}, 3) (x, y, floor), got {tuple(goal.shape)}")
        t, pal, post = self._cast(x, y, z, yaw, True, goal)
        if post is not None:
            seen = post < t
            pal, t = torch.where(seen, GOAL, pal), torch.where(seen, post, t)
        n, s = self.num_envs, self.size
        colour = self._t["palette"].gather(1, pal.reshape(n, -1, 1).expand(n, s * s, 3)).view(n, s, s, 3)
        shade = (1.0 - 0.05 * t.nan_to_num(posinf=0.0)).clamp_(min=0.4)  # a cue of distance, no lighting
        return (colour.float() * shade[..., None]).round_().to(torch.uint8)
