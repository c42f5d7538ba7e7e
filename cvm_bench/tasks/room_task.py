"""The room-coverage task without a simulator: tiers, episode sampling and rewards, shared by both backends.

The ManiSkill task (:mod:`cvm_bench.tasks.room_coverage`) and the batched torch simulator
(:mod:`cvm_bench.sim.room_env`) both import this module (it imports torch, numpy and
:mod:`cvm_bench.coverage` only), so the two play the same task:

- :class:`RoomTier` and its three subclasses carry each tier's facts as class attributes (task id,
  plan tier, goal distance rule, horizon); both backends' task classes inherit them;
- :class:`SpawnTables` (candidate start / goal points per room, built once per layout) and
  :func:`sample_episodes`: the start room, point and heading and the goal room and point of an
  episode, a pure function of the plan and the episode seed (counter-based draws,
  :func:`cvm_bench.seeding.uniforms`): env i's episode with seed s is the same whichever envs reset
  with it, on either backend and on any device;
- :func:`dense_reward`: the dense reward of both backends;
- :func:`as_plan` / :func:`as_seed` / :func:`as_pool`: the checks of the ``floor_plan`` / ``layout_seed`` /
  ``layout_pool`` arguments.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.seeding import uniforms
from cvm_bench.tasks.rover_spec import MAX_ANGULAR, ROVER_RADIUS

__all__ = ["DENSE_SUCCESS_REWARD", "ROOM_TIERS", "SPAWN_POINTS", "RoomTier", "SpawnTables", "as_plan", "as_pool", "as_seed",
           "dense_reward", "layout_arguments", "sample_episodes"]

SPAWN_POINTS = 32
"""Candidate start / goal points per room, drawn once per layout."""
SPAWN_MARGIN = ROVER_RADIUS + 0.17
"""Least distance (m) of a spawn point from its room's walls' centre lines (0.35 m: the body plus half a wall)."""
DENSE_SUCCESS_REWARD = 3.0
"""The dense reward at success: its maximum (each dense term is at most 1 per step)."""


class RoomTier:
    """Facts of one room-coverage tier, as class attributes both backends' task classes inherit."""

    UID: str = ""
    """The task id registered with gymnasium / ManiSkill."""
    TIER: str = ""
    """The FloorPlan tier of generated layouts (``FloorPlan.generate(TIER, seed)``)."""
    GOAL_MIN_HOP_FRAC = 0.0
    """The goal room is at least ceil(frac * eccentricity of the start room) door hops away (at least 1)."""
    MAX_EPISODE_STEPS = 3000
    """The registered horizon (control steps; the paper's 3000-step episodes)."""
    domain = "navigation"
    """Task family, read by the trainer's VecEnv into ``EnvSpec.domain``."""
    EPISODE_METRICS = (  # cvm_bench.metrics.Metric fields as plain data (both backends' task classes inherit it)
        dict(name="success_once", key="success", aggregate="any", doc="episodes that reached the goal"),
        dict(name="success_at_end", key="success", aggregate="final", table=False, doc="episodes at the goal at the end"),
        dict(name="coverage", aggregate="final", doc="fraction of the plan's floor revealed by the episode's end"),
        dict(name="revealed_area_m2", aggregate="final", table=False, doc="floor area revealed by the end (m^2)"),
    )
    MANISKILL_MODULE = "cvm_bench.tasks.room_coverage"
    """The module whose ``@register_env`` registers the ManiSkill task (:mod:`cvm_bench.tasks.facts`)."""
    PRESET = "habitat"
    """The ``TrainConfig`` preset of ``preset="auto"``: the paper's Table 5 (embodied navigation)."""
    # each tier sets DATASET_EPISODES (teleoperated trajectories, the paper's Table 6) and LEADERBOARD_COLUMN
    MAX_PLAN_EXTENT_M = 16.0
    """An upper bound of a generated plan's longest side with its walls (metres; tests/tasks check it over many
    seeds): what the GPU sim's sub-scene spacing is built from (:func:`subscene_spacing`)."""
    SOLVER = "cvm_bench.tasks.solutions.explorer:solve_episode"
    """The scripted solver (frontier exploration, then the goal)."""
    SOLVER_KWARGS = {"control_mode": "se2_discrete"}
    """The ``gym.make`` kwargs the solver needs."""


class EasyTier(RoomTier):
    UID, TIER = "CVM-RoomCoverage-Easy-v1", "1F6R-easy"
    DATASET_EPISODES, LEADERBOARD_COLUMN = 150, "Nav-easy"


class MediumTier(RoomTier):
    UID, TIER = "CVM-RoomCoverage-Medium-v1", "1F9R-medium"
    MAX_PLAN_EXTENT_M = 19.5
    DATASET_EPISODES, LEADERBOARD_COLUMN = 170, "Nav-medium"


class HardTier(RoomTier):
    UID, TIER = "CVM-RoomCoverage-Hard-v1", "2F18R-hard"
    MAX_PLAN_EXTENT_M = 22.5
    GOAL_MIN_HOP_FRAC = 0.5
    DATASET_EPISODES, LEADERBOARD_COLUMN = 200, "Nav-hard"


ROOM_TIERS: dict[str, type[RoomTier]] = {t.UID: t for t in (EasyTier, MediumTier, HardTier)}
"""Task id -> tier class."""


# ------------------------------------------------------------------ layout arguments
def as_plan(p: Any) -> FloorPlan:
    """A FloorPlan from a FloorPlan, its ``to_dict()`` dict or a JSON path (ValueError otherwise)."""
    if isinstance(p, FloorPlan):
        return p
    if isinstance(p, dict):
        return FloorPlan.from_dict(p)
    if isinstance(p, (str, Path)):
        return FloorPlan.load(p)
    raise ValueError(f"floor_plan must be a FloorPlan, its to_dict() dict or a JSON path; got {type(p).__name__}")


def as_seed(name: str, v: Any) -> int:
    """A layout seed: a non-negative int (bools refused), else a ValueError naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 0:
        raise ValueError(f"{name} must be a non-negative int layout seed, got {v!r}")
    return int(v)


def as_pool(pool: Any) -> list[int | FloorPlan]:
    """Entries of ``layout_pool``: layout seeds (ints, generated lazily, cached) or plans."""
    if isinstance(pool, (str, bytes, dict, FloorPlan)) or not hasattr(pool, "__len__") or len(pool) == 0:
        raise ValueError(f"layout_pool must be a non-empty list of layout seeds (ints) or floor plans "
                         f"(FloorPlan, its dict, a JSON path); got {pool!r}")
    return [as_seed(f"layout_pool[{k}]", p) if isinstance(p, (int, np.integer, bool)) else as_plan(p)
            for k, p in enumerate(pool)]




SUBSCENE_MARGIN_M = 2.0  # free floor between two GPU sub-scenes' walls (more than the rover's diameter)


def plan_extent(plan: FloorPlan) -> float:
    """The longest side (metres) of ``plan``'s bounds, walls included."""
    x0, y0, x1, y1 = plan.bounds()
    return max(x1 - x0, y1 - y0)


def subscene_spacing(tier_max_extent: float, plans: Sequence[FloorPlan] | None = None) -> float:
    """ManiSkill's GPU sim puts sub-scene k at (col, row) x ``spacing`` (default 5 m): the spacing that keeps every
    env's walls apart, the largest plan extent (the tier's bound, or given plans larger than it) plus a margin."""
    extent = max([tier_max_extent, *(plan_extent(p) for p in plans or ())])
    return float(math.ceil(extent + SUBSCENE_MARGIN_M))


IMAGE_SIZE_RANGE = (8, 1024)  # the rover camera's image side in pixels (the manipulation cameras: 16-1024)


DEPTH_FAR_MAX_M = 16.38
"""The depth image is int16 millimetres on both backends; the device cast keeps 0x4000 (16.384 m) as its "nothing"
value, so no backend casts farther (the host cast would overflow int16 past 32.767 m)."""


def check_room_options(cell_size: Any, fov_deg: Any, max_range: Any, scan_rays: Any, scan_fov_deg: Any,
                       image_size: Any, depth_far: Any, success_radius: Any, success_hold_steps: Any) -> None:
    """The numeric options of a room task, checked the same way on both backends: ValueError naming the option,
    its value and what it must be (a float where an int is needed, e.g. ``image_size=64.7``, is refused, not cut)."""

    def real(name: str, v: Any, low: float, high: float = math.inf, low_open: bool = True) -> None:
        ok = not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v)
        ok = ok and (v > low if low_open else v >= low) and v <= high
        if not ok:
            bound = f"{'(' if low_open else '['}{low:g}, {high:g}]" if math.isfinite(high) else f"> {low:g}"
            raise ValueError(f"{name} must be a finite number {'in ' if math.isfinite(high) else ''}{bound}, got {v!r}")

    def integer(name: str, v: Any, low: int, high: int | None = None) -> None:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low or (high is not None and v > high):
            rng = f"in [{low}, {high}]" if high is not None else f">= {low}"
            raise ValueError(f"{name} must be an int {rng}, got {v!r}")

    for name, v in (("cell_size", cell_size), ("max_range", max_range), ("success_radius", success_radius)):
        real(name, v, 0.0)
    real("depth_far", depth_far, 0.0, DEPTH_FAR_MAX_M)
    real("fov_deg", fov_deg, 0.0, 360.0)
    real("scan_fov_deg", scan_fov_deg, 0.0, 360.0)
    integer("scan_rays", scan_rays, 1, 4096)
    integer("success_hold_steps", success_hold_steps, 1)
    integer("image_size", image_size, *IMAGE_SIZE_RANGE)


def layout_arguments(tier: str, num_envs: int, layout_seed=None, floor_plan=None, layout_pool=None):
    """The checked ``floor_plan`` / ``layout_seed`` / ``layout_pool`` arguments of a room task (at most one)
    -> (fixed plans: one or one per env, or None; the pool: layout seeds or plans, or None; varied: whether
    layouts are drawn at all). ValueError naming the bad argument."""
    given = [k for k, v in (("floor_plan", floor_plan), ("layout_seed", layout_seed),
                            ("layout_pool", layout_pool)) if v is not None]
    if len(given) > 1:
        raise ValueError(f"pass at most one of floor_plan, layout_seed, layout_pool; got {', '.join(given)}")
    fixed = pool = None
    if floor_plan is not None:
        fixed = [as_plan(p) for p in (floor_plan if isinstance(floor_plan, (list, tuple)) else [floor_plan])]
        if len(fixed) not in (1, num_envs):
            raise ValueError(f"floor_plan: got {len(fixed)} plans for num_envs={num_envs}; pass one plan or one per env")
    elif layout_seed is not None:
        fixed = [FloorPlan.generate(tier, as_seed("layout_seed", layout_seed))]
    elif layout_pool is not None:
        pool = as_pool(layout_pool)
    return fixed, pool, fixed is None and (pool is None or len(pool) > 1)

# ------------------------------------------------------------------ episodes
def _plan_spawn(plan: FloorPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One plan's rooms: spawn points (R, P, 2) float32, floors (R,) int64, door hops (R, R) int64."""
    idx = plan.room_indices(kind="room")
    rng = np.random.default_rng(0 if plan.seed is None else int(plan.seed))
    h = plan.room_hops()
    pts = np.array([[plan.sample_point(r, rng, margin=SPAWN_MARGIN) for _ in range(SPAWN_POINTS)] for r in idx],
                   dtype=np.float32).reshape(len(idx), SPAWN_POINTS, 2)
    floor = np.array([plan.rooms[r].floor for r in idx], dtype=np.int64)
    return pts, floor, h[np.ix_(idx, idx)].astype(np.int64)


@dataclass
class SpawnTables:
    """Per env, its plan's candidate points (N, R_max, P, 2) float32, room floors (N, R_max) int64, valid
    rooms (N, R_max) bool and door hops between rooms (N, R_max, R_max) int64, plus floor heights (N,)
    float32 and floor counts (N,) int64; all on one device. Built on the host once per layout."""

    pts: torch.Tensor
    floor: torch.Tensor
    valid: torch.Tensor
    hops: torch.Tensor
    floor_height: torch.Tensor
    num_floors: torch.Tensor

    @classmethod
    def build(cls, plans: Sequence[FloorPlan], device="cpu", cache: dict | None = None) -> SpawnTables:
        """Tables of ``plans`` (one per env). ``cache``: a dict kept by the caller, plan -> its arrays, so a
        layout change regenerates only the plans it has not seen."""
        per = []
        for plan in plans:  # host work, once per layout change
            hit = cache.get(plan) if cache is not None else None
            if hit is None:
                hit = _plan_spawn(plan)
                if cache is not None:
                    cache[plan] = hit
            per.append(hit)
        n, r_max = len(plans), max(len(p[1]) for p in per)
        pts = np.zeros((n, r_max, SPAWN_POINTS, 2), dtype=np.float32)
        floor = np.zeros((n, r_max), dtype=np.int64)
        valid = np.zeros((n, r_max), dtype=bool)
        hops = np.zeros((n, r_max, r_max), dtype=np.int64)
        for i, (p, f, h) in enumerate(per):
            r = len(f)
            pts[i, :r], floor[i, :r], valid[i, :r], hops[i, :r, :r] = p, f, True, h
        dev = torch.device(device)
        return cls(torch.from_numpy(pts).to(dev), torch.from_numpy(floor).to(dev), torch.from_numpy(valid).to(dev),
                   torch.from_numpy(hops).to(dev),
                   torch.tensor([p.floor_height for p in plans], dtype=torch.float32, device=dev),
                   torch.tensor([p.num_floors for p in plans], dtype=torch.long, device=dev))


def _nth_true(mask: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """(B,) column of the k-th (0-based) True of each row of ``mask`` (B, R) bool; k < row count."""
    rank = torch.cumsum(mask.long(), 1) - 1
    return torch.argmax((mask & (rank == k[:, None])).long(), 1)


def _pick(mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(B,) a column of ``mask``'s True entries, uniformly by ``u`` (B,) float64 in [0, 1)."""
    count = mask.sum(1)
    k = torch.minimum(torch.floor(u * count).long(), count - 1)
    return _nth_true(mask, k)


def sample_episodes(tables: SpawnTables, env_idx: torch.Tensor, seeds: torch.Tensor,
                    goal_min_hop_frac: float) -> dict[str, torch.Tensor]:
    """Start and goal of the episodes of envs ``env_idx`` (B,) long with episode seeds ``seeds`` (B,) int64.

    Returns (on the tables' device): ``start_xy`` (B, 2) float32, ``start_floor`` (B,) int64, ``yaw``
    (B,) float32 in [-pi, pi), ``goal_xy`` (B, 2) float32, ``goal_floor`` (B,) int64. The start room is
    uniform over the plan's rooms, the goal room uniform over the rooms at least
    ``ceil(goal_min_hop_frac * eccentricity)`` (at least 1) door hops away (any room of a one-room plan),
    the points uniform over the rooms' spawn points. No host sync.
    """
    dev = tables.pts.device
    env_idx = torch.as_tensor(env_idx, device=dev).long().reshape(-1)
    u = uniforms(torch.as_tensor(seeds, device=dev).reshape(-1), 5)
    valid = tables.valid[env_idx]  # (B, R)
    start_room = _pick(valid, u[:, 0])
    hops = tables.hops[env_idx, start_room]  # (B, R)
    ecc = torch.where(valid, hops, torch.zeros_like(hops)).amax(1)
    need = torch.clamp(torch.ceil(goal_min_hop_frac * ecc.float()).long(), min=1)
    ok = valid & (hops >= need[:, None])
    ok = torch.where(ok.any(1, keepdim=True), ok, valid)
    goal_room = _pick(ok, u[:, 1])
    p_s = torch.floor(u[:, 2] * SPAWN_POINTS).long().clamp(max=SPAWN_POINTS - 1)
    p_g = torch.floor(u[:, 3] * SPAWN_POINTS).long().clamp(max=SPAWN_POINTS - 1)
    return dict(
        start_xy=tables.pts[env_idx, start_room, p_s], start_floor=tables.floor[env_idx, start_room],
        yaw=((u[:, 4] * 2.0 - 1.0) * math.pi).float(),
        goal_xy=tables.pts[env_idx, goal_room, p_g], goal_floor=tables.floor[env_idx, goal_room],
    )


def dense_reward(new_area: torch.Tensor, distance: torch.Tensor, same_floor: torch.Tensor, success: torch.Tensor,
                 max_range: float, control_freq: float) -> torch.Tensor:
    """(N,) float32 dense reward in [0, 2], DENSE_SUCCESS_REWARD at success: newly revealed floor area over
    the area one turn step can reveal (clipped to [0, 1]) plus ``1 - tanh(d / max_range)`` of the goal
    distance d while on the goal's floor (ManiSkill's reaching shape). Inputs (N,) on one device."""
    turn_area = 0.5 * max_range ** 2 * MAX_ANGULAR / control_freq  # one turn step's new sector
    reveal = (new_area.float() / turn_area).clamp(0.0, 1.0)
    near = 1.0 - torch.tanh(distance / max_range)
    reward = reveal + torch.where(same_floor, near, torch.zeros_like(near))
    return torch.where(success, torch.full_like(reward, DENSE_SUCCESS_REWARD), reward)
