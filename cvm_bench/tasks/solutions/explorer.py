"""Scripted explorer for CVM-RoomCoverage-*: frontier exploration, then the goal.

An oracle row, not a learner: it plans on the floor plan's free space (privileged)
and explores what the env's own fog-of-war map has not revealed yet:

1. Planning grid: the coverage map's cell classes pooled to ``PLAN_CELL`` (0.1 m) on
   every floor; a cell is traversable when no wall or outside cell lies within
   ``CLEARANCE`` of it.
   Ramp cells belong to the floor the robot counts as on there (the low floor
   below half the climb, the high floor above) and join the two floors.
2. Frontier targets: traversable cells with at least ``MIN_UNSEEN`` unrevealed
   floor cells within ``VIEW_RADIUS``; the cheapest one (geodesic metres from
   Dijkstra on scipy.sparse.csgraph, plus the turn toward it) is the next target,
   kept until another is ``SWITCH_MARGIN`` cheaper; a reached (or stalled-at) spot
   is blacklisted. The robot sees the unseen floor on its way there (turning in
   place to look around at each spot cost more steps than it revealed). The goal
   disk is kept out of the way while exploring (entering it for
   ``success_hold_steps`` steps would end the episode).
3. When no target is left, coverage reaches ``DONE_COVERAGE`` or the remaining
   steps only just suffice to reach the goal, it drives to the goal and stops there.

Discrete SE(2) actions: turn in place when the waypoint bearing is off by more
than ``TURN_IN_PLACE`` (~52 degrees), forward-left/right when off by more than ~10,
else forward; a stall against a wall backs off and replans.
"""

from __future__ import annotations

import math

import numpy as np

from cvm_bench.coverage.floorplan import CellClass
from cvm_bench.tasks.rover_spec import MAX_ANGULAR, MAX_LINEAR, ROVER_RADIUS

PLAN_CELL = 0.1
CLEARANCE = ROVER_RADIUS + 0.08
VIEW_RADIUS = 1.2
MIN_UNSEEN = 4
DONE_COVERAGE = 0.985
REPLAN_EVERY = 8
SWITCH_MARGIN = 1.5
"""Metres a new frontier target must save before the explorer abandons the current one."""
TURN_IN_PLACE = 0.9
"""Bearing error (rad) above which the robot turns in place instead of arcing forward."""
TURN_COST = MAX_LINEAR / MAX_ANGULAR
"""Metres of travel one radian of turning in place costs (both take the same number of control steps)."""
STOP, FORWARD, BACKWARD, LEFT, RIGHT, FORWARD_LEFT, FORWARD_RIGHT = range(7)


class _Planner:
    """Traversability graph of one plan on a ``PLAN_CELL`` grid aligned with the coverage map."""

    def __init__(self, plan, cov):
        import scipy.sparse as sp

        self.plan = plan
        ox, oy = cov.origins[0]
        h0, w0 = cov.shapes[0]
        self.ratio = max(1, int(round(PLAN_CELL / cov.cell_size)))
        self.cell = cov.cell_size * self.ratio
        self.origin = (float(ox), float(oy))
        self.shape = (int(math.ceil(h0 / self.ratio)), int(math.ceil(w0 / self.ratio)))
        f_n, (h, w) = plan.num_floors, self.shape
        # classes from the coverage map's finer grid (cell centres never sit on a wall face there), pooled:
        # a planning cell is free only if all its fine cells are, and takes the class of its first fine cell
        fine = np.full((f_n, h * self.ratio, w * self.ratio), CellClass.OUTSIDE, dtype=np.uint8)
        fine[:, :h0, :w0] = _host(cov.classes[0, :f_n, :h0, :w0])
        blocks = fine.reshape(f_n, h, self.ratio, w, self.ratio).transpose(0, 1, 3, 2, 4).reshape(f_n, h, w, -1)
        fine_free = (blocks == CellClass.FLOOR) | (blocks == CellClass.RAMP)
        cls = np.where((blocks == CellClass.WALL).any(-1), CellClass.WALL, blocks[..., 0]).astype(np.uint8)
        self.classes = cls
        xs = self.origin[0] + (np.arange(w) + 0.5) * self.cell
        ys = self.origin[1] + (np.arange(h) + 0.5) * self.cell
        self.xs, self.ys = xs, ys
        gx, gy = np.meshgrid(xs, ys)
        free = fine_free.all(-1)
        obstacle = ~free
        r = int(math.ceil(CLEARANCE / self.cell))
        blocked = obstacle.copy()
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                if di * di + dj * dj > (CLEARANCE / self.cell) ** 2 + 1e-9:
                    continue
                blocked |= _shift(obstacle, di, dj)
        trav = free & ~blocked
        # ramp cells: the floor the env reports there (nearest floor to the body's height)
        self.ramp_floor = np.full((f_n, h, w), -1, dtype=np.int64)
        for rp in plan.ramps:
            on = rp.contains(gx, gy)
            p = rp.progress(gx, gy)
            rf = np.where(p < 0.5, rp.floor_low, rp.floor_high)
            for f in (rp.floor_low, rp.floor_high):
                m = on & (cls[f] == CellClass.RAMP)
                self.ramp_floor[f][m] = rf[m]
                trav[f] &= ~(m & (rf != f))
        self.trav = trav
        n = f_n * h * w
        ids = np.arange(n).reshape(f_n, h, w)
        rows, cols, wts = [], [], []
        for di, dj, cost in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))):
            a = trav & _shift(trav, di, dj)  # cell and its (di, dj) neighbour are traversable
            if di and dj:  # no corner cutting
                a &= _shift(trav, di, 0) & _shift(trav, 0, dj)
            f, i, j = np.nonzero(a)
            rows.append(ids[f, i, j])
            cols.append(ids[f, i + di, j + dj])
            wts.append(np.full(len(f), cost * self.cell))
        # across floors on a ramp: 4-neighbours whose reported floors differ
        for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            for fa in range(f_n):
                for fb in range(f_n):
                    if fa == fb:
                        continue
                    a = trav[fa] & (self.ramp_floor[fa] >= 0) & _shift(trav[fb] & (self.ramp_floor[fb] >= 0), di, dj)
                    i, j = np.nonzero(a)
                    rows.append(ids[fa, i, j])
                    cols.append(ids[fb, i + di, j + dj])
                    wts.append(np.full(len(i), self.cell))
        r_, c_, w_ = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
        self.graph = sp.coo_matrix((np.concatenate([w_, w_]), (np.concatenate([r_, c_]), np.concatenate([c_, r_]))),
                                   shape=(n, n)).tocsr()
        self.ids = ids

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        return int((y - self.origin[1]) // self.cell), int((x - self.origin[0]) // self.cell)

    def node_of(self, x: float, y: float, floor: int) -> int | None:
        """Traversable graph node nearest to (x, y) on ``floor`` (within 0.6 m) that no wall
        separates from it (a robot pressed against a wall stands in a non-traversable cell); None if none."""
        i, j = self.cell_of(x, y)
        f_n, h, w = self.trav.shape
        if 0 <= i < h and 0 <= j < w and self.ramp_floor[floor, i, j] >= 0:
            floor = int(self.ramp_floor[floor, i, j])
        r = int(0.6 / self.cell)
        i0, i1, j0, j1 = max(i - r, 0), min(i + r + 1, h), max(j - r, 0), min(j + r + 1, w)
        ii, jj = np.nonzero(self.trav[floor, i0:i1, j0:j1])
        if len(ii) == 0:
            return None
        ii, jj = ii + i0, jj + j0
        for k in np.argsort((self.xs[jj] - x) ** 2 + (self.ys[ii] - y) ** 2)[:40]:
            if self._clear(x, y, self.xs[jj[k]], self.ys[ii[k]], floor):
                return int(self.ids[floor, ii[k], jj[k]])
        return None

    def _clear(self, x0: float, y0: float, x1: float, y1: float, floor: int) -> bool:
        """No wall cell on the segment (sampled every half cell)."""
        n = max(2, int(math.hypot(x1 - x0, y1 - y0) / (self.cell / 2)) + 1)
        t = np.linspace(0.0, 1.0, n)
        i = ((y0 + t * (y1 - y0) - self.origin[1]) // self.cell).astype(np.int64)
        j = ((x0 + t * (x1 - x0) - self.origin[0]) // self.cell).astype(np.int64)
        h, w = self.shape
        ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        return bool(ok.all()) and not bool((self.classes[floor, i, j] == CellClass.WALL).any())

    def xyf(self, node: int) -> tuple[float, float, int]:
        f, i, j = np.unravel_index(node, self.trav.shape)
        return float(self.xs[j]), float(self.ys[i]), int(f)

    def unseen(self, cov) -> np.ndarray:
        """(F, H, W) bool planning cells holding an unrevealed floor cell of the coverage map."""
        f_n = self.plan.num_floors
        h0, w0 = cov.shapes[0]
        m = _host(cov.fog[0, :f_n, :h0, :w0]) == 2  # unseen floor (the Coverage protocol's fog; any backend)
        h, w = self.shape
        pad = np.zeros((f_n, h * self.ratio, w * self.ratio), dtype=bool)
        pad[:, :h0, :w0] = m
        return pad.reshape(f_n, h, self.ratio, w, self.ratio).any(axis=(2, 4))


def _host(a) -> np.ndarray:
    """A coverage map's array as a host numpy array (the torch backend's tensors are copied once per plan/replan)."""
    return a.cpu().numpy() if hasattr(a, "cpu") else np.asarray(a)


def _shift(a: np.ndarray, di: int, dj: int) -> np.ndarray:
    """out[..., i, j] = a[..., i + di, j + dj] (False outside)."""
    out = np.zeros_like(a)
    h, w = a.shape[-2:]
    si0, si1 = max(0, -di), min(h, h - di)
    sj0, sj1 = max(0, -dj), min(w, w - dj)
    if si1 > si0 and sj1 > sj0:
        out[..., si0:si1, sj0:sj1] = a[..., si0 + di:si1 + di, sj0 + dj:sj1 + dj]
    return out


def _box_count(m: np.ndarray, r: int) -> np.ndarray:
    """Per cell, the number of True cells of m (F, H, W) in the (2r+1)^2 square around it."""
    f_n, h, w = m.shape
    c = np.zeros((f_n, h + 1, w + 1), dtype=np.int64)
    c[:, 1:, 1:] = m.astype(np.int64).cumsum(1).cumsum(2)
    i0 = np.clip(np.arange(h) - r, 0, h)
    i1 = np.clip(np.arange(h) + r + 1, 0, h)
    j0 = np.clip(np.arange(w) - r, 0, w)
    j1 = np.clip(np.arange(w) + r + 1, 0, w)
    return (c[:, i1][:, :, j1] - c[:, i0][:, :, j1] - c[:, i1][:, :, j0] + c[:, i0][:, :, j0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _steer(x: float, y: float, yaw: float, tx: float, ty: float) -> int:
    err = _wrap(math.atan2(ty - y, tx - x) - yaw)
    if abs(err) > TURN_IN_PLACE:
        return LEFT if err > 0 else RIGHT
    if abs(err) > 0.18:
        return FORWARD_LEFT if err > 0 else FORWARD_RIGHT
    return FORWARD


def episode_limit(env, default: int = 3000) -> int:
    """The env's time limit in control steps: ManiSkill's ``TimeLimitWrapper`` (``_max_episode_steps``) or the torch
    simulator's own ``max_episode_steps``, else the registration's, else ``default`` (the tiers' 3000)."""
    e = env
    while e is not None:
        limit = getattr(e, "_max_episode_steps", None)
        if limit:
            return int(limit)
        e = getattr(e, "env", None)
    limit = getattr(env.unwrapped, "max_episode_steps", None) or getattr(getattr(env, "spec", None),
                                                                        "max_episode_steps", None)
    return int(limit or default)


class Explorer:
    """Frontier explorer for one env (``num_envs=1``); see the module docstring."""

    def __init__(self, env):
        self.env = env
        self.u = env.unwrapped
        self.cov = self.u.coverage_map
        self.plan = self.u.plans[0]
        self.p = _Planner(self.plan, self.cov)
        self.horizon = episode_limit(env)
        gx, gy, gf = (float(v) for v in self.u.goal[0].tolist())
        gf = int(gf)
        self.goal = (gx, gy, gf)
        f_n, h, w = self.p.trav.shape
        gi, gj = self.p.cell_of(gx, gy)
        ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        self.goal_disk = np.zeros((f_n, h, w), dtype=bool)
        self.goal_disk[gf] = np.hypot(ii - gi, jj - gj) * self.p.cell < self.u.success_radius + 0.25
        self.blacklist = np.zeros((f_n, h, w), dtype=bool)
        self.steps = 0
        self.path: list[tuple[float, float, int]] = []
        self.target: int | None = None
        self.phase = "explore"
        self.history: list[tuple[float, float]] = []
        self.backing = 0

    def pose(self) -> tuple[float, float, float, int]:
        x, y, yaw, f = self.u._pose[0].tolist()
        return x, y, yaw, int(f)

    def _dijkstra(self, src: int, avoid_goal: bool):
        """Geodesic metres from node ``src`` (N_nodes,) and predecessors; optionally around the goal disk."""
        from scipy.sparse.csgraph import dijkstra

        g = self.p.graph
        if avoid_goal and self.goal_disk.any():
            if getattr(self, "_graph_avoid", None) is None:
                import scipy.sparse as sp

                keep = sp.diags((~self.goal_disk.reshape(-1)).astype(np.float64))
                self._graph_avoid = (keep @ g @ keep).tocsr()
                self._graph_avoid.eliminate_zeros()  # csgraph reads explicit zeros as free edges
            g = self._graph_avoid
        return dijkstra(g, directed=False, indices=src, return_predecessors=True)

    def _path_to(self, pred: np.ndarray, src: int, dst: int) -> list[tuple[float, float, int]]:
        nodes = [dst]
        while nodes[-1] != src and pred[nodes[-1]] >= 0:
            nodes.append(int(pred[nodes[-1]]))
        return [self.p.xyf(n) for n in reversed(nodes)]

    def _src(self) -> int | None:
        x, y, _, f = self.pose()
        return self.p.node_of(x, y, f)

    def plan_explore(self) -> bool:
        """Pick the nearest frontier target; False when none is reachable."""
        src = self._src()
        if src is None:
            return False
        unseen = self.p.unseen(self.cov)
        r = int(round(VIEW_RADIUS / self.p.cell))
        cand = self.p.trav & (_box_count(unseen, r) >= MIN_UNSEEN) & ~self.blacklist & ~self.goal_disk
        if not cand.any():
            return False
        # around the goal disk, unless the robot already stands in it (then it drives out on the full graph)
        dist, pred = self._dijkstra(src, not self.goal_disk.reshape(-1)[src])
        # cost: geodesic metres plus the turn toward the target (turning in place costs TURN_COST m per radian)
        x, y, yaw, _ = self.pose()
        f_i, i_i, j_i = np.unravel_index(np.arange(dist.size), self.p.trav.shape)
        turn = np.abs(np.mod(np.arctan2(self.p.ys[i_i] - y, self.p.xs[j_i] - x) - yaw + np.pi, 2 * np.pi) - np.pi)
        cost = np.where(cand.reshape(-1), dist + TURN_COST * turn, np.inf)
        best = int(np.argmin(cost))
        if not np.isfinite(cost[best]):
            return False
        # hysteresis: keep the current target while it is still worth it and not much dearer (no dithering)
        if self.target is not None and np.isfinite(cost[self.target]) and cost[self.target] < cost[best] + SWITCH_MARGIN:
            best = self.target
        self.target = best
        self.path = self._path_to(pred, src, best)
        self.dist_to_goal = self._goal_distance(src)
        return True

    def _goal_distance(self, src: int) -> float:
        """Geodesic metres from node ``src`` to the goal."""
        dst = self.p.node_of(*self.goal)
        if dst is None:
            return float("inf")
        dist, _ = self._dijkstra(src, False)
        return float(dist[dst])

    def plan_goal(self) -> None:
        src = self._src()
        dst = self.p.node_of(*self.goal)
        if src is None or dst is None:
            self.path = [self.goal]
            return
        _, pred = self._dijkstra(src, False)
        self.path = self._path_to(pred, src, dst) + [self.goal]

    def follow(self) -> int:
        """Action toward a waypoint ~0.5 m ahead on the path (path consumed as the robot advances)."""
        x, y, yaw, f = self.pose()
        while len(self.path) > 1 and math.hypot(self.path[0][0] - x, self.path[0][1] - y) < 0.45:
            self.path.pop(0)
        if not self.path:
            return STOP
        tx, ty, _ = self.path[0]
        return _steer(x, y, yaw, tx, ty)

    def plan_floor(self, x: float, y: float, f: int) -> int:
        """The planner's floor for a robot the env reports on floor f (on a ramp they may differ by the
        body's tilt-free rim height near the half-way line)."""
        i, j = self.p.cell_of(x, y)
        h, w = self.p.shape
        if 0 <= i < h and 0 <= j < w and self.p.ramp_floor[f, i, j] >= 0:
            return int(self.p.ramp_floor[f, i, j])
        return f

    def goal_dist(self, x: float, y: float, f: int) -> float:
        gx, gy, gf = self.goal
        return math.hypot(gx - x, gy - y) if gf == f else float("inf")

    def replan(self) -> None:
        if self.phase == "goal":
            self.plan_goal()
        elif not self.plan_explore():
            self.target = None
            self.path = []

    def mark_visited(self, node: int) -> None:
        f, i, j = np.unravel_index(node, self.p.trav.shape)
        r = int(0.6 / self.p.cell)
        h, w = self.p.trav.shape[1:]
        ii, jj = np.meshgrid(np.arange(max(0, i - r), min(h, i + r + 1)), np.arange(max(0, j - r), min(w, j + r + 1)),
                             indexing="ij")
        self.blacklist[f, ii, jj] |= np.hypot(ii - i, jj - j) <= r

    def act(self) -> int:
        left = self.horizon - self.steps
        x, y, yaw, f = self.pose()
        self.history.append((x, y))
        if self.phase == "explore" and self.goal_dist(x, y, f) < self.u.success_radius + 0.05:
            # never linger by the goal while exploring (success ends the episode): step straight away
            # from it, forward if it lies behind, backward if ahead
            gx, gy, _ = self.goal
            ahead = math.cos(yaw) * (gx - x) + math.sin(yaw) * (gy - y)
            return BACKWARD if ahead > 0 else FORWARD
        if self.backing > 0:  # recovering from a stall against a wall
            self.backing -= 1
            if self.backing == 0:
                self.replan()
            return BACKWARD
        if self.phase == "goal" and len(self.history) > 25 and self.goal_dist(x, y, f) > 0.3 and math.hypot(
                self.history[-25][0] - x, self.history[-25][1] - y) < 0.1:
            self.history.clear()
            self.backing = 4
            return BACKWARD
        if self.phase == "explore":
            frac = float(self.cov.fraction[0])
            reserve = 1.4 * getattr(self, "dist_to_goal", 0.0) / (MAX_LINEAR * 0.1) + 80
            if frac >= DONE_COVERAGE or left <= reserve:
                self.phase = "goal"
                self.plan_goal()
            else:
                stuck = len(self.history) > 20 and math.hypot(self.history[-20][0] - x, self.history[-20][1] - y) < 0.1
                if self.target is not None:
                    tx, ty, tf = self.p.xyf(self.target)
                    arrived = math.hypot(tx - x, ty - y) < 0.3 and tf == self.plan_floor(x, y, f)
                    if arrived or stuck:
                        self.mark_visited(self.target)
                        self.target = None
                        self.history.clear()
                        if stuck:
                            self.backing = 4
                            return BACKWARD
                if self.target is None or self.steps % REPLAN_EVERY == 0:
                    keep = self.target
                    if not self.plan_explore():
                        if keep is None:
                            self.phase = "goal"
                            self.plan_goal()
                if self.phase == "explore":
                    return self.follow()
        # goal phase
        if self.goal_dist(x, y, f) < 0.25:
            return STOP
        if self.steps % (REPLAN_EVERY * 4) == 0:
            self.plan_goal()
        return self.follow()


def solve_episode(env, seed: int) -> dict:
    """Reset ``env`` with ``seed`` and explore, then go to the goal; returns success and final coverage."""
    env.reset(seed=seed)
    ex = Explorer(env)
    info = {}
    success = False
    while True:
        a = ex.act()
        _, _, term, trunc, info = env.step(np.array([a]))
        ex.steps += 1
        success = success or bool(info["success"][0])
        if bool(term[0]) or bool(trunc[0]):
            break
    return {"success": success, "coverage": float(info["coverage"][0]),
            "revealed_area_m2": float(info["revealed_area_m2"][0]), "steps": ex.steps}

