"""Fog of war and wall raycasts in torch on the env device: all N envs in one batched call.

The same coverage as the numpy/open3d reference (:class:`~cvm_bench.coverage.fog.ReferenceCoverage`,
which stays the oracle the tests hold this against), computed from tensors; what
:func:`~cvm_bench.coverage.backend.make_coverage` gives for a device:

- walls: each floor's walls are axis-aligned boxes, so a ray's wall distance is a batched 2-D
  ray-vs-box (slab) test against the (N, M) boxes of the pose's floor, ``min`` over boxes;
- visible cells: the bearing bins and distance-sorted cell lists of :class:`~cvm_bench.coverage.grid.PolarTable`
  (the reference's): a cell of bin b is visible when its distance is at most bin b's wall distance.
  On CUDA every (pose, bin) is padded to the longest list (fixed shapes, no host sync); on the
  CPU the visible prefixes are enumerated exactly (a running sum of steps), which reads ~7x fewer
  cells (the CPU has no sync to avoid);
- marking: the fog is uint8 per cell (2 unseen floor, 1 unseen stairwell, 0 seen or nothing to
  see); the visible cells are cleared with one ``index_fill_`` (padded entries point at one
  spare cell past the maps) and newly seen floor cells (v = 2) counted per env.
- on the CPU, the C kernels of :mod:`~cvm_bench.coverage.native` (when they build) do a reveal
  in one pass per pose (``torch_reveal``: bins, rays, wall cast, clip, search-clear-count of the
  visible cells, counters; a pose's work stays in the cache) and the other casts against each
  pose's own floor (``floor_cast``), with the same float32 / float64 operations: the same cells and
  distances as the torch code, several times faster (benchmarks/coverage_speed.py);
- ``compile=True``: ``torch.compile`` the wall cast and the per-bin counts (fixed shapes per N),
  where the C kernels do not run (``native=False``, or an accelerator); opt-in, as the one-off
  compile takes ~15-50 s per N.

Poses must be inside their plan's walls (the room-coverage robot always is): a ray that meets
no wall sees nothing. On CUDA nothing is checked that would need the values on the host
(floors are clamped to the plan's floors); on the CPU bad values raise like the reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from cvm_bench.coverage.grid import polar_table, rasterise, wall_table
from cvm_bench.coverage.kernels import slab_distances, visible_counts
from cvm_bench.coverage.native import load as load_native
from cvm_bench.coverage.parts import CellClass
from cvm_bench.devices import host_reads_free

__all__ = ["TorchCoverage"]


class TorchCoverage:
    """N coverage maps on ``device``; the torch path of ``make_coverage(..., device=...)``.

    plans, cell_size, fov_deg, max_range, sensor_height: as the reference. State (torch on
    ``device``): ``classes`` (N, F, H, W) uint8 CellClass, ``floor_mask`` (N, F, H, W) bool,
    ``fog`` (N, F, H, W) uint8, ``total_cells`` / ``revealed_cells`` (N, F) int64. Host
    metadata (numpy): ``origins`` (N, 2), ``shapes`` (N, 2), ``num_floors`` (N,). Metrics are
    float32 tensors on ``device``. dense: pad every bin to its longest cell list (default: on
    non-CPU devices; the CPU default enumerates the visible cells exactly). native: on the CPU (not
    dense), the wall cast and the cell marking in one C pass each (:mod:`~cvm_bench.coverage.native`,
    the same float32 operations: the same cells and distances) when it can be built; False: torch only.
    """

    def __init__(self, plans: Sequence, cell_size: float = 0.05, fov_deg: float = 90.0, max_range: float = 5.0,
                 sensor_height: float = 0.5, device="cpu", dense: bool | None = None, compile: bool = False,
                 native: bool = True):
        self.device = torch.device(device)
        self.dense = not host_reads_free(self.device) if dense is None else bool(dense)
        # the C kernels work on host memory: on the CPU they replace the cast and the exact enumeration
        self._native = load_native() if native and host_reads_free(self.device) else None
        self._slab = slab_distances
        self._counts = visible_counts
        if compile:
            self._slab = torch.compile(slab_distances, dynamic=False)
            self._counts = torch.compile(visible_counts, dynamic=False)
        self.cell_size, self.fov_deg, self.max_range = float(cell_size), float(fov_deg), float(max_range)
        self.sensor_height = float(sensor_height)
        self._tables: dict = {}
        self._constants: dict = {}
        self._raycaster = None
        self.set_plans(plans)

    # ------------------------------------------------------------------ plans (host work, once per layout)
    def set_plans(self, plans: Sequence, env_idx=None) -> None:
        """New plans for envs ``env_idx`` (None: all, then len(plans) == N); their maps are cleared."""
        plans = list(plans)
        if env_idx is not None:
            idx = torch.as_tensor(env_idx, device="cpu").reshape(-1).long().tolist()  # once per layout change
            if len(plans) != len(idx):
                raise ValueError(f"got {len(plans)} plans for {len(idx)} envs")
            new = list(self.plans)
            for k, i in enumerate(idx):
                new[i] = plans[k]
            plans = new
        for i, p in enumerate(plans):
            if not 0.0 < self.sensor_height < p.wall_height:
                raise ValueError(f"sensor_height {self.sensor_height} m must lie in (0, wall height "
                                 f"{p.wall_height} m) of plans[{i}]")
        old = getattr(self, "fog", None)
        dev = self.device
        self.plans = plans
        self.origins, self.shapes, self.num_floors, classes = rasterise(plans, self.cell_size)
        n, f, h, w = classes.shape
        self.classes = torch.from_numpy(classes).to(dev)
        self.floor_mask = self.classes == CellClass.FLOOR
        self.seeable = self.floor_mask | (self.classes == CellClass.RAMP)
        self.walls = torch.from_numpy(wall_table(plans)).to(dev)  # (N, F, M, 4)
        self._origin = torch.from_numpy(self.origins).to(dev)  # (N, 2) float64
        self._hw = torch.from_numpy(self.shapes).to(dev)  # (N, 2)
        self._nf = torch.from_numpy(self.num_floors).to(dev)
        self._env_base = torch.arange(n, device=dev) * (f * h * w)
        self._arange = torch.arange(n, device=dev)
        # the maps, plus one spare cell at the end that padded entries of the dense path point at
        self._fog_flat = torch.zeros(n * f * h * w + 1, dtype=torch.uint8, device=dev)
        self.fog = self._fog_flat[:-1].view(n, f, h, w)
        self.fog.copy_(self._unseen_state())
        if old is not None and env_idx is not None:  # keep the maps of the envs whose plan stays
            keep = torch.ones(n, dtype=torch.bool, device=dev)
            keep[torch.as_tensor(idx, device=dev)] = False
            fo, ho, wo = (min(a, b) for a, b in zip(old.shape[1:], (f, h, w)))
            self.fog[keep, :fo, :ho, :wo] = old[keep, :fo, :ho, :wo]
        self.total_cells = self.floor_mask.sum((2, 3))
        self._recount()
        self._raycaster = None

    def _unseen_state(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """The fog of fresh maps (2 floor, 1 stairwell, 0 else): all N, or the rows ``idx`` alone."""
        fm, se = (self.floor_mask, self.seeable) if idx is None else (self.floor_mask[idx], self.seeable[idx])
        return fm.to(torch.uint8) + se.to(torch.uint8)

    def _recount(self) -> None:
        self.revealed_cells = (self.floor_mask & (self.fog == 0)).sum((2, 3))

    @property
    def num_envs(self) -> int:
        return len(self.plans)

    def reset(self, env_idx=None) -> None:
        """Clear the maps of envs ``env_idx`` ((k,) long or (N,) bool tensor, or None for all)."""
        if env_idx is None:
            self.fog.copy_(self._unseen_state())
            self.revealed_cells.zero_()
            return
        idx = torch.as_tensor(env_idx, device=self.device)
        self.fog[idx] = self._unseen_state(idx)  # the idx rows only: no full-N temporaries
        self.revealed_cells[idx] = 0

    @property
    def raycaster(self):
        """The host open3d :class:`PlanRaycaster` of the plans (for depth images; built on first use)."""
        if self._raycaster is None:
            from cvm_bench.coverage.raycast import PlanRaycaster

            self._raycaster = PlanRaycaster(self.plans, sensor_height=self.sensor_height)
        return self._raycaster

    # ------------------------------------------------------------------ tables on the device
    def _table(self, rng: float):
        key = (rng, self.fog.shape)
        t = self._tables.get(key)
        if t is None:
            tab = polar_table(rng, self.cell_size)
            _, _, h, w = self.fog.shape
            dev = self.device
            off = (tab.di.astype(np.int64) * w + tab.dj).astype(np.int32)  # |offset| < (2 range + 5) * W
            counts = np.diff(tab.group_start)
            groups = np.repeat(np.arange(len(counts)), counts)
            dist = tab.keys - groups * tab.key_stride
            t = {"tab": tab, "dist": torch.from_numpy(dist).to(dev, torch.float32),
                 "search_steps": int(counts.max()).bit_length(),
                 "start": torch.from_numpy(tab.group_start).to(dev), "off": torch.from_numpy(off).to(dev),
                 "cos": torch.from_numpy(tab.cos).to(dev, torch.float32),
                 "sin": torch.from_numpy(tab.sin).to(dev, torch.float32)}
            if self._native is not None:  # the table's arguments of the fused reveal, bound once
                t["torch_reveal"] = self._native.torch_reveal.bind(
                    nb=tab.num_bins, dtheta=tab.dtheta, cos_t=t["cos"], sin_t=t["sin"], inv_cell=1.0 / self.cell_size,
                    q=tab.SUB, rng=rng, dist=t["dist"], start=t["start"], off=t["off"])
            if self.dense:
                length = int(counts.max())
                slot = np.arange(len(groups)) - tab.group_start[groups]
                o = np.zeros((len(counts), length), np.int64)
                o[groups, slot] = off
                t["dense_off"] = torch.from_numpy(o).to(dev)
            self._tables = {k: v for k, v in self._tables.items() if k[1] == self.fog.shape}
            self._tables[key] = t
        return t

    def _constant(self, key, make) -> torch.Tensor:
        """A small numpy constant (``make()``) on the device, copied there once (a copy per step would sync)."""
        c = self._constants.get(key)
        if c is None:
            c = self._constants[key] = torch.as_tensor(make(), device=self.device)
        return c

    # ------------------------------------------------------------------ inputs
    def _pose(self, x, y, yaw, floor):
        n, dev = self.num_envs, self.device
        xs, ys, yaws = (torch.as_tensor(v, device=dev).reshape(-1).double() for v in (x, y, yaw))
        fl = (torch.zeros(n, dtype=torch.long, device=dev) if floor is None
              else torch.as_tensor(floor, device=dev).reshape(-1).long())
        if not (xs.shape == ys.shape == yaws.shape == fl.shape == (n,)):
            raise ValueError(f"x, y, yaw, floor must have shape ({n},); got {tuple(xs.shape)}, {tuple(ys.shape)}, "
                             f"{tuple(yaws.shape)}, {tuple(fl.shape)}")
        if host_reads_free(dev):  # free on the CPU; on an accelerator these checks would sync every step
            if not bool(torch.isfinite(xs + ys + yaws).all()):
                raise ValueError("reveal got a non-finite x, y or yaw")
            bad = (fl < 0) | (fl >= self._nf)
            if bool(bad.any()):
                k = int(torch.nonzero(bad)[0])
                raise ValueError(f"env {k}: floor {int(fl[k])} is not in 0..{int(self._nf[k]) - 1}")
        else:
            fl = torch.minimum(fl.clamp(min=0), self._nf - 1)
        return xs, ys, yaws, fl

    def _cast(self, xs, ys, fl, cos, sin) -> torch.Tensor:
        """(N, R) float32 wall distances of rays (cos, sin (N, R)) from (xs, ys) on floors fl."""
        if self._native is not None:  # each pose against its own floor of the wall table: no gathered copy
            px, py = xs.float().contiguous(), ys.float().contiguous()
            cos, sin = cos.float().contiguous(), sin.float().contiguous()
            out = torch.empty_like(cos)
            n, r = cos.shape
            _, f, m, _ = self.walls.shape
            work = torch.empty(2 * r, dtype=torch.float32)
            self._native.floor_cast(P=n, R=r, F=f, M=m, px=px, py=py, fl=fl.contiguous(), cs=cos, sn=sin,
                                    walls=self.walls, out=out, work=work)
            return out
        return self._slab(xs.float(), ys.float(), cos.float(), sin.float(), self.walls[self._arange, fl],
                          per_box=None if self._slab is slab_distances else False)

    # ------------------------------------------------------------------ reveal
    def reveal(self, x, y, yaw, floor=None, fov_deg: float | None = None, max_range: float | None = None):
        """Reveal what each env's sensor sees now; x, y, yaw, floor: (N,) tensors (or array-likes) ->
        (N,) float32 newly revealed floor area in m^2 on the device."""
        return self._reveal(x, y, yaw, floor, fov_deg, max_range, None)[0]

    def reveal_and_scan(self, x, y, yaw, floor=None, num_rays: int = 32, scan_fov_deg: float = 360.0,
                        scan_max_range: float | None = None):
        """:meth:`reveal` and a depth scan in one wall cast -> (new_area (N,) float32 m^2, scan (N, num_rays)
        float32 metres clipped to scan_max_range, default max_range); tensors on the device."""
        rng = self.max_range if scan_max_range is None else float(scan_max_range)
        if num_rays < 1 or not 0 < scan_fov_deg <= 360 or not 0 < rng < math.inf:
            raise ValueError(f"scan needs num_rays >= 1, 0 < scan_fov_deg <= 360, scan_max_range > 0; got "
                             f"{num_rays}, {scan_fov_deg}, {rng}")
        new, scan = self._reveal(x, y, yaw, floor, None, None, (num_rays, scan_fov_deg))
        return new, scan.clamp(max=rng)

    def scan(self, x, y, yaw, floor=None, num_rays: int = 32, fov_deg: float = 360.0, max_range: float | None = None):
        """(N, num_rays) float32 horizontal wall distances clipped to max_range (rays as PlanRaycaster.scan)."""
        from cvm_bench.coverage.raycast import scan_offsets

        rng = self.max_range if max_range is None else float(max_range)
        if num_rays < 1 or not 0 < fov_deg <= 360 or not 0 < rng < math.inf:
            raise ValueError(f"scan needs num_rays >= 1, 0 < fov_deg <= 360, max_range > 0; got "
                             f"{num_rays}, {fov_deg}, {rng}")
        xs, ys, yaws, fl = self._pose(x, y, yaw, floor)
        off = self._constant(("scan", (num_rays, fov_deg)), lambda: scan_offsets(num_rays, fov_deg).copy())
        ang = yaws[:, None] + off[None]
        return self._cast(xs, ys, fl, torch.cos(ang), torch.sin(ang)).clamp(max=rng)

    def _reveal(self, x, y, yaw, floor, fov_deg, max_range, scan):
        from cvm_bench.coverage.raycast import scan_offsets

        fov = math.radians(self.fov_deg if fov_deg is None else fov_deg)
        rng = self.max_range if max_range is None else float(max_range)
        if not (0 < fov <= 2 * math.pi + 1e-12 and 0 < rng < math.inf):
            raise ValueError(f"fov_deg must be in (0, 360] and max_range finite > 0, got {math.degrees(fov)}, {rng}")
        xs, ys, yaws, fl = self._pose(x, y, yaw, floor)
        t = self._table(rng)
        tab = t["tab"]
        dev, n = self.device, self.num_envs
        sector = self._constant(("sector", fov), lambda: tab.sector(fov))
        if self._native is not None and not self.dense:  # everything in one C pass per pose
            done = self._reveal_native(t, xs, ys, yaws, fl, sector, scan)
            if done is not None:
                return done
        centre = torch.remainder(torch.round(yaws / tab.dtheta), tab.num_bins).long()  # (N,)
        bins = centre[:, None] + sector[None]  # in (-num_bins, 2 num_bins): wrap without an integer division
        bins = torch.where(bins < 0, bins + tab.num_bins, torch.where(bins >= tab.num_bins, bins - tab.num_bins, bins))
        nb = bins.shape[1]
        cos, sin = t["cos"][bins], t["sin"][bins]
        if scan is not None:
            ang = yaws[:, None] + self._constant(("scan", scan), lambda: scan_offsets(*scan).copy())[None]
            cos, sin = torch.cat([cos, torch.cos(ang)], 1), torch.cat([sin, torch.sin(ang)], 1)
        hit = self._cast(xs, ys, fl, cos, sin)  # (N, B [+ K])
        scan_hit = hit[:, nb:] if scan is not None else None
        hit = hit[:, :nb]
        hit = torch.where(torch.isfinite(hit), hit, torch.zeros_like(hit)).clamp(max=rng)  # no wall: outside
        # the sensor's cell and quarter-cell sub-position, as the reference (float64 like its numpy)
        u = (xs - self._origin[:, 0]) * (1.0 / self.cell_size)
        v = (ys - self._origin[:, 1]) * (1.0 / self.cell_size)
        uf, vf = torch.floor(u), torch.floor(v)
        q = tab.SUB
        sub = ((v - vf) * q).long() * (q * tab.num_bins) + ((u - uf) * q).long() * tab.num_bins
        inside = (u >= 0) & (v >= 0) & (u < self._hw[:, 1]) & (v < self._hw[:, 0])
        hit = hit * inside[:, None]  # a sensor off its grid sees nothing
        _, f, h, w = self.fog.shape
        base = self._env_base + fl * (h * w) + vf.long().clamp(0, h - 1) * w + uf.long().clamp(0, w - 1)  # (N,)
        group = (sub[:, None] + bins).reshape(-1)  # (N * B,) table group of each (pose, bin)
        start = t["start"][group]
        counts = self._counts(t["dist"], start, t["start"][group + 1], hit.reshape(-1), t["search_steps"])  # (N*B,)
        dummy = self._fog_flat.numel() - 1  # one spare cell past the maps: what padded entries point at
        base_k = base[:, None].expand(n, nb).reshape(-1)  # (N * B,) the sensor cell of each (pose, bin)
        if self.dense:  # fixed shapes (N, B, L): no host sync
            length = t["dense_off"].shape[1]
            seen = torch.arange(length, device=dev)[None] < counts[:, None]  # (N * B, L)
            flat = (base_k[:, None] + t["dense_off"][group]).masked_fill_(~seen, dummy)
            flat = flat.reshape(n, -1)
        else:  # the visible prefixes, enumerated exactly (their total length is a host number)
            flat = self._enumerate(t, start, counts, base_k)
        state = self._fog_flat.index_select(0, flat.reshape(-1)).view(flat.shape)  # what each visible cell adds
        if self.dense:
            self._fog_flat.index_fill_(0, flat.reshape(-1), 0)
            self._fog_flat[dummy] = 0
            new_cells = (state == 2).sum(1)  # newly seen floor cells
        else:  # most visible cells were seen before: work on the few new ones only
            fresh = torch.nonzero(state).reshape(-1)
            cells = flat.index_select(0, fresh).long()
            self._fog_flat.index_fill_(0, cells, 0)
            floor_cells = cells[state.index_select(0, fresh) == 2]
            env = torch.div(floor_cells, self._env_base[1] if n > 1 else floor_cells.numel() + 1, rounding_mode="floor")
            new_cells = torch.bincount(env, minlength=n) if n > 1 else floor_cells.numel() * torch.ones(1, dtype=torch.long)
        self.revealed_cells.view(-1).index_add_(0, self._arange * f + fl, new_cells)
        return (new_cells * self.cell_area_m2).float(), scan_hit

    def _reveal_native(self, t, xs, ys, yaws, fl, sector, scan):
        """The torch code below :meth:`_reveal`'s call of this, in C (``torch_reveal``: the same operations, the
        same cells, areas and scan); None when a pose is too far out for it (then the torch code runs)."""
        from cvm_bench.coverage.raycast import scan_offsets

        n = self.num_envs
        if scan is not None:
            ang = yaws[:, None] + self._constant(("scan", scan), lambda: scan_offsets(*scan).copy())[None]
            scan_cs, scan_sn = torch.cos(ang).float(), torch.sin(ang).float()
        else:
            scan_cs = scan_sn = torch.zeros((n, 0), dtype=torch.float32)
        k = scan_cs.shape[1]
        b = sector.numel()
        _, f, h, w = self.fog.shape
        new_cells = torch.empty(n, dtype=torch.long)
        scan_hit = torch.empty((n, k), dtype=torch.float32)
        work = torch.empty(5 * (b + k), dtype=torch.float32)
        code = t["torch_reveal"](P=n, B=b, K=k, x=xs.contiguous(), y=ys.contiguous(), yaw=yaws.contiguous(),
                                 fl=fl.contiguous(), origin=self._origin, shape=self._hw, env_base=self._env_base, F=f,
                                 h=h, w=w, M=self.walls.shape[2], walls=self.walls, sector=sector, scan_cs=scan_cs,
                                 scan_sn=scan_sn, fog=self._fog_flat, fog_len=self._fog_flat.numel(),
                                 new_cells=new_cells, revealed=self.revealed_cells, scan=scan_hit, work=work)
        if code != 0:
            return None
        return (new_cells * self.cell_area_m2).float(), (scan_hit if scan is not None else None)

    def _enumerate(self, t, start, counts, base) -> torch.Tensor:
        """Flat cell indices of entries start[k] .. start[k] + counts[k] - 1 of every (pose, bin) k, shifted by
        base[k], concatenated: a running sum of steps (1 inside a run, a jump at each run's start)."""
        keep = torch.nonzero(counts).reshape(-1)
        start, counts, base = start[keep], counts[keep], base[keep]
        ends = torch.cumsum(counts, 0)
        total = int(ends[-1]) if len(ends) else 0
        if total == 0:
            return torch.zeros(0, dtype=torch.long, device=self.device)
        i32 = torch.int32  # table entries and cell indices of one call fit; int32 halves the memory traffic
        step = torch.ones(total, dtype=i32, device=self.device)
        step[0] = start[0]
        step[ends[:-1]] = (start[1:] - (start[:-1] + counts[:-1] - 1)).to(i32)
        entry = torch.cumsum(step, 0, dtype=i32)
        wide = torch.long if self._fog_flat.numel() >= 2**31 else i32
        jump = torch.zeros(total, dtype=wide, device=self.device)
        jump[0] = base[0]
        jump[ends[:-1]] = (base[1:] - base[:-1]).to(wide)
        return t["off"].index_select(0, entry) + torch.cumsum(jump, 0, dtype=wide)

    # ------------------------------------------------------------------ goal visibility
    def goal_visible(self, gx, gy, gfloor, x, y, yaw, floor=None, fov_deg: float | None = None,
                     max_range: float | None = None):
        """Whether point (gx, gy) on floor gfloor of env i is seen by env i's sensor at (x, y, yaw, floor):
        on the same floor, within max_range and the field of view, and no wall in between.

        All inputs (N,) tensors -> (visible (N,) bool, bearing (N,) float32 radians in [-pi, pi] of the
        point from the heading (counter-clockwise positive), distance (N,) float32 metres); on the device.
        """
        fov = math.radians(self.fov_deg if fov_deg is None else fov_deg)
        rng = self.max_range if max_range is None else float(max_range)
        xs, ys, yaws, fl = self._pose(x, y, yaw, floor)
        gxs, gys, _, gfl = self._pose(gx, gy, torch.zeros_like(xs), gfloor)
        dx, dy = gxs - xs, gys - ys
        dist = torch.hypot(dx, dy)
        ang = torch.atan2(dy, dx)
        bearing = torch.remainder(ang - yaws + math.pi, 2 * math.pi) - math.pi
        wall = self._cast(xs, ys, fl, torch.cos(ang)[:, None], torch.sin(ang)[:, None])[:, 0].double()
        visible = (gfl == fl) & (dist <= rng) & (bearing.abs() <= fov / 2 + 1e-9) & (wall >= dist)
        return visible, bearing.float(), dist.float()

    # ------------------------------------------------------------------ metrics (float32 on the device)
    @property
    def cell_area_m2(self) -> float:
        return self.cell_size * self.cell_size

    @property
    def revealed(self) -> torch.Tensor:
        """(N, F, H, W) bool, True where a floor or stairwell cell has been seen."""
        return self.seeable & (self.fog == 0)

    @property
    def unseen(self) -> torch.Tensor:
        return self.fog > 0

    @property
    def fraction(self) -> torch.Tensor:
        """(N,) float32 coverage in [0, 1] (eq. 28) over all floors."""
        return (self.revealed_cells.sum(1) / self.total_cells.sum(1).clamp(min=1)).float()

    @property
    def fraction_per_floor(self) -> torch.Tensor:
        """(N, F) float32; NaN for floors a plan does not have."""
        frac = self.revealed_cells / self.total_cells.clamp(min=1)
        return torch.where(self.total_cells > 0, frac, torch.full_like(frac, math.nan)).float()

    @property
    def revealed_area_m2(self) -> torch.Tensor:
        return (self.revealed_cells.sum(1) * self.cell_area_m2).float()

    @property
    def total_area_m2(self) -> torch.Tensor:
        return (self.total_cells.sum(1) * self.cell_area_m2).float()

    @property
    def revealed_area_per_floor_m2(self) -> torch.Tensor:
        return (self.revealed_cells * self.cell_area_m2).float()

    @property
    def total_area_per_floor_m2(self) -> torch.Tensor:
        return (self.total_cells * self.cell_area_m2).float()
