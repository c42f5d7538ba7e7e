"""Multi-room navigation and coverage: CVM-RoomCoverage-{Easy,Medium,Hard}-v1 (paper Sec. 4.1, App. C.1).

The ``cvm_rover`` (see :mod:`cvm_bench.tasks.rover`) drives through a procedural
floor plan (:class:`cvm_bench.coverage.FloorPlan`) of the tier's room and floor
counts; walls, floor slabs and ramps are PhysX static boxes built from the plan,
and the goal is a red post (visual only: the rover drives through it).
A fog-of-war map (:func:`cvm_bench.coverage.backend.make_coverage`, paper eq. 28)
records the floor the robot's 90-degree, 5 m sensor has seen; ``info`` reports
it every step; ``coverage_device`` picks its implementation ("auto": the torch path on the
env device with the GPU sim, the numpy/open3d reference with the CPU sim; None: the
reference; a device string: the torch path there). The observation modes, reward modes
and layouts are documented on :class:`RoomCoverageEnv`; the protocol behind them is in
docs/protocol.md.

Episode records: ``env.unwrapped.last_episode_records()`` returns per env the
record of its last finished episode (see docs/architecture.md): plan,
trajectory ([x, y, yaw, floor] per control step, the start pose first), start,
goal, final coverage, revealed area and success.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

from cvm_bench.coverage.backend import Coverage, make_coverage
from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.devices import host_reads_free
from cvm_bench.tasks import restore_lazy_specs
from cvm_bench.tasks.common import check_action, check_reconfiguration, check_robot_uids
from cvm_bench.tasks.env_api import check_reset_args, check_state_dict
from cvm_bench.tasks.room_records import EpisodeRecords
from cvm_bench.tasks.room_scene import (
    build_goal_marker,
    build_plan,
)
from cvm_bench.tasks.room_task import (
    DENSE_SUCCESS_REWARD,
    EasyTier,
    HardTier,
    MediumTier,
    RoomTier,
    SpawnTables,
    check_room_options,
    dense_reward,
    layout_arguments,
    sample_episodes,
    subscene_spacing,
)
from cvm_bench.tasks.rover import CAMERA_HEIGHT, Rover
from cvm_bench.tasks.rover_sensing import CAMERA_FORWARD, ColumnDepth

__all__ = ["RoomCoverageEnv", "RoomCoverageEasyEnv", "RoomCoverageMediumEnv", "RoomCoverageHardEnv"]


class RoomCoverageEnv(EpisodeRecords, RoomTier, BaseEnv):
    """**Task Description:**
    Drive the rover from a random room of a multi-room floor plan to a goal point (a red
    post) in another room (a far one in Hard, often on the other floor), exploring the
    plan on the way; coverage of the plan's floor is reported every step.

    **Randomizations:**
    - the floor plan of each sub-scene, drawn only when the scene is (re)configured (the
      first reset, ``reset(options={"reconfigure": True})``, or every ``reconfiguration_freq``
      resets): from ``layout_pool`` (layout seeds or plans) with the episode RNG, else
      generated from the sub-scene's episode seed (``FloorPlan.generate(tier, seed)``), unless
      fixed by ``layout_seed`` (one plan) or ``floor_plan`` (one, or one per env). Any other
      reset keeps the scene. ``reconfiguration_freq`` defaults as in ManiSkill's object-set
      tasks: 1 for one env with varied layouts (a new layout every episode), else 0 (each
      sub-scene keeps its draw; a fixed layout is never rebuilt).
    - the start room, point (at least 0.35 m + half a wall from its walls) and heading
    - the goal room (another room; in Hard at least half the start room's door
      eccentricity away) and point

    **Success Conditions:**
    - the robot is on the goal's floor within ``success_radius`` (0.5 m) of the goal for
      ``success_hold_steps`` (5) consecutive control steps

    **Observations** (``obs_mode``; ManiSkill's convention: the state modes are the
    privileged ground truth, the visual modes hold only what the robot senses):

    - ``"state"`` / ``"state_dict"`` (privileged; the CPU default): ``agent.pose`` (x, y, z,
      cos yaw, sin yaw), ``agent.velocity`` (forward, left, up m/s, yaw rate rad/s),
      ``extra.goal`` (goal x, y in the robot frame, distance in m, goal floor - robot floor),
      ``extra.floor`` (robot floor), ``extra.scan`` (``scan_rays`` wall distances over
      ``scan_fov_deg``, default 360, divided by ``max_range``: in [0, 1]).
    - ``"depth"``, ``"rgb"``, ``"rgbd"`` (egocentric): ``agent.velocity`` (odometry, as
      above), ``extra.scan`` (``scan_rays`` wall distances / ``max_range`` over the
      camera's 90-degree FOV only), ``extra.goal_seen`` ((N, 1) 1.0 while the goal is in
      the camera's FOV, within ``max_range`` and not hidden by a wall, else 0.0),
      ``extra.goal`` ((N, 2) bearing in rad (left positive) and distance in m from the
      camera while seen, zeros otherwise), and the forward camera ``rover_camera``:
      ``depth`` (N, S, S, 1) int16 mm z-depth raycast against the plan mesh (0 beyond
      ``depth_far``, 10 m by default and at most 16.38 m; ManiSkill's depth convention; the goal post is not in it) and/or
      ``rgb`` (N, S, S, 3) uint8 (SAPIEN; slow on CPU: lavapipe), S = ``image_size``.
      ``sensor_param`` holds the camera intrinsics only. No global pose, floor index, map,
      unseen goal or 360-degree scan.

    **Rewards** (``reward_mode``): ``"sparse"`` (default) 1.0 at success, else 0.0;
    ``"dense"``: newly revealed floor area over the area one turn step can reveal
    (clipped to [0, 1]) plus closeness to the goal, ``1 - tanh(d / max_range)`` of the
    straight-line distance d while on the goal's floor (ManiSkill's reaching shape); 3.0
    at success; ``"normalized_dense"``: dense / 3, in [0, 1]; ``"none"``: zeros.

    **Actions** (``control_mode``): ``"se2_discrete"`` (default; ``Discrete(7)``: stop,
    forward, backward, turn left, turn right, forward-left, forward-right) or
    ``"se2_vel"`` (``Box(-1, 1, (2,))`` scaled to (v, omega), 1 m/s and pi/2 rad/s);
    NaN/inf, out-of-range indices and wrong shapes are refused. 10 Hz control on 50 Hz
    physics.
    """

    SUPPORTED_ROBOTS = ["cvm_rover"]
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "rgb", "depth", "rgbd")
    SUPPORTED_REWARD_MODES = ("sparse", "dense", "normalized_dense", "none")
    agent: Rover
    DENSE_SUCCESS_REWARD = DENSE_SUCCESS_REWARD
    """The dense reward at success: its maximum (each dense term is at most 1 per step)."""

    def __init__(
        self,
        *args,
        robot_uids: str = "cvm_rover",
        layout_seed: int | None = None,
        floor_plan: Any = None,
        layout_pool: Sequence[Any] | None = None,
        cell_size: float = 0.05,
        fov_deg: float = 90.0,
        max_range: float = 5.0,
        scan_rays: int = 32,
        scan_fov_deg: float = 360.0,
        image_size: int = 128,
        depth_far: float = 10.0,
        success_radius: float = 0.5,
        success_hold_steps: int = 5,
        coverage_device: str | None = "auto",
        **kwargs,
    ):
        robot_uids = check_robot_uids(type(self).__name__, robot_uids, self.SUPPORTED_ROBOTS)
        self._fixed_plans, self._layout_pool, varied = layout_arguments(
            self.TIER, kwargs.get("num_envs", 1), layout_seed, floor_plan, layout_pool)
        num_envs = kwargs.get("num_envs", 1)
        check_reconfiguration(type(self).__name__, num_envs, kwargs.get("reconfiguration_freq"))
        if kwargs.get("reconfiguration_freq") is None:
            # as ManiSkill's object-set tasks (e.g. PickSingleYCB): one env redraws its layout at every
            # reset, a batch keeps its per-sub-scene draw; a fixed layout never rebuilds
            kwargs["reconfiguration_freq"] = 1 if varied and num_envs == 1 else 0
        check_room_options(cell_size, fov_deg, max_range, scan_rays, scan_fov_deg, image_size, depth_far,
                           success_radius, success_hold_steps)
        self.layout_seed = layout_seed
        if coverage_device not in ("auto", None) and not isinstance(coverage_device, str):
            raise ValueError(f"coverage_device must be 'auto', None or a torch device string, got {coverage_device!r}")
        self._coverage_device = coverage_device
        # ManiSkill's guard of privileged extras: only the state modes see the ground truth
        self._egocentric = "state" not in str(kwargs.get("obs_mode") or self.SUPPORTED_OBS_MODES[0])
        self.cell_size, self.fov_deg, self.max_range = float(cell_size), float(fov_deg), float(max_range)
        self.scan_rays, self.scan_fov_deg = int(scan_rays), float(scan_fov_deg)
        # the egocentric scan stays inside the camera's field of view
        self._obs_scan_fov = min(self.scan_fov_deg, Rover.camera_fov_deg) if self._egocentric else self.scan_fov_deg
        self.image_size, self.depth_far = int(image_size), float(depth_far)
        self.success_radius, self.success_hold_steps = float(success_radius), int(success_hold_steps)
        if self.image_size != Rover.camera_size:
            sc = dict(kwargs.pop("sensor_configs", None) or {})
            sc.setdefault("width", self.image_size)
            sc.setdefault("height", self.image_size)
            kwargs["sensor_configs"] = sc
        self._plans: list[FloorPlan] = []
        self.num_scene_builds = 0
        """How often the PhysX scene was built (reconfigurations), for checks that resets keep it."""
        self._coverage: Coverage | None = None
        self._depth_camera = None  # the torch depth cast off the CPU (built on first use, see _raycast_depth)
        self._plan_history: dict[int, list[FloorPlan]] = {}
        self._plan_version = -1
        # the GPU sim's sub-scenes sit `spacing` apart in one PhysX scene (ManiSkill's default 5 m would put
        # other envs' walls inside a plan): the largest extent of this env's plans plus a margin
        given = [p for p in (self._fixed_plans or []) + [q for q in (self._layout_pool or []) if isinstance(q, FloorPlan)]]
        self._subscene_spacing = subscene_spacing(self.MAX_PLAN_EXTENT_M, given)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ config
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=50, control_freq=10, spacing=self._subscene_spacing)

    @property
    def _default_sensor_configs(self):
        return []

    @property
    def _default_human_render_camera_configs(self):
        if not self._plans:
            return []
        x0, y0, x1, y1 = self._plans[0].bounds()
        cx, cy, half = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0) / 2
        top = self._plans[0].num_floors * self._plans[0].floor_height + half / math.tan(math.radians(35)) + 1.0
        pose = sapien_utils.look_at(eye=[cx, cy - 0.01, top], target=[cx, cy, 0.0])
        return CameraConfig("top_down", pose=pose, width=512, height=512, fov=math.radians(75), near=0.1, far=100)

    # ------------------------------------------------------------------ layouts
    def reset(self, seed=None, options=None):
        check_reset_args(type(self).__name__, self.num_envs, seed, options)
        if self._coverage is not None:  # keep the finished episodes' records (auto-reset vector envs too)
            self._save_records((options or {}).get("env_idx"))
        # a seeded reset plays the episodes of ManiSkill's per-env episode seeds; an unseeded one draws fresh
        # seeds from torch's generator (see _episode_seeds)
        self._reset_seeded = seed is not None
        return super().reset(seed=seed, options=options)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose([*Rover.ROOT_XY, 0.0]))  # clear of every wall (see rover.py)

    def _draw_plans(self) -> list[FloorPlan]:
        """The N plans of a (re)configuration: fixed, drawn from the pool with the episode RNG
        (ManiSkill's ``_batched_episode_rng``: the same seed draws the same layouts), or
        generated from each sub-scene's episode seed."""
        if self._fixed_plans is not None:
            return self._fixed_plans * self.num_envs if len(self._fixed_plans) == 1 else list(self._fixed_plans)
        if self._layout_pool is not None:
            picks = np.asarray(self._batched_episode_rng.randint(0, len(self._layout_pool))).reshape(-1)
            out = [self._layout_pool[int(k)] for k in picks]
            return [FloorPlan.generate(self.TIER, p) if isinstance(p, int) else p for p in out]
        return [FloorPlan.generate(self.TIER, int(s)) for s in np.asarray(self._episode_seed).reshape(-1)]

    def _load_scene(self, options: dict):
        plans = self._draw_plans()
        self.num_scene_builds += 1
        self._plans = plans
        self._plan_version += 1
        self._plan_history[self._plan_version] = plans
        if len(self._plan_history) > 8 and getattr(self, "_last", None) is not None:
            # forget layouts no record refers to any more (a host read, once per layout change)
            used = set(self._last["version"].cpu().tolist()) | {self._plan_version}
            self._plan_history = {v: p for v, p in self._plan_history.items() if v in used}
        materials: dict = {}  # one RenderMaterial per colour for the whole build (tasks.common.render_material)
        for i, plan in enumerate(plans):  # scene building: once per reconfiguration
            build_plan(self.scene, i, plan, materials)
        self._goal_marker = build_goal_marker(self.scene, materials)
        if self._coverage is None:
            # "auto": the torch path on the env device with the GPU sim (no host sync per step), the
            # numpy/open3d reference with the CPU sim (fastest for one env there); the project's one switch
            # (cvm_bench.devices), so that emulate_accelerator() makes the CPU sim take the GPU sim's path
            dev = self._coverage_device
            if dev == "auto":
                dev = None if host_reads_free(self.device) else self.device
            self._coverage = make_coverage(plans, cell_size=self.cell_size, fov_deg=self.fov_deg,
                                           max_range=self.max_range, device=dev)
        else:
            self._coverage.set_plans(plans)
        self._build_spawn_tables(plans)
        self._alloc_buffers()
        self._column_depth = ColumnDepth(plans, self.image_size, Rover.camera_fov_deg, self.depth_far)
        if self._depth_camera is not None:
            self._depth_camera.set_plans(plans)

    def _build_spawn_tables(self, plans: list[FloorPlan]) -> None:
        """Per env: candidate points of every room, room floors, valid mask and door hops (shared code:
        :class:`cvm_bench.tasks.room_task.SpawnTables`)."""
        if not hasattr(self, "_spawn_cache"):
            self._spawn_cache = {}
        self._spawn = SpawnTables.build(plans, self.device, cache=self._spawn_cache)
        self._floor_height, self._num_floors = self._spawn.floor_height, self._spawn.num_floors

    # ------------------------------------------------------------------ episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            ep = sample_episodes(self._spawn, env_idx, self._episode_seeds(env_idx), self.GOAL_MIN_HOP_FRAC)
            start_xy, start_f, yaw = ep["start_xy"], ep["start_floor"], ep["yaw"]
            goal_xy, goal_f = ep["goal_xy"], ep["goal_floor"]
            fh = self._floor_height[env_idx]
            # the body rests on the slab of an upper floor, its collision 5 mm above the link origin
            z = start_f.float() * fh - torch.where(start_f > 0, 0.005, 0.0)
            self.agent.set_base_pose(torch.stack([start_xy[:, 0], start_xy[:, 1], z, yaw], 1))
            self._start[env_idx] = torch.cat([start_xy, start_f[:, None].float()], 1)
            self._goal[env_idx] = torch.cat([goal_xy, goal_f[:, None].float()], 1)
            self._place_marker(self._goal[env_idx], fh)  # the reset mask selects rows env_idx
            self._at_goal_steps[env_idx] = 0
            self._success_once[env_idx] = False
            self._traj_len[env_idx] = 0
            if len(env_idx) == self.num_envs:
                self._max_traj_len = 1
            self._coverage.reset(env_idx)
            # reveal the first view: the reset envs from their new pose, the others from theirs
            pose = self._pose.clone() if getattr(self, "_pose", None) is not None else self._pose_floor()
            pose[env_idx] = torch.stack([start_xy[:, 0], start_xy[:, 1], yaw, start_f.float()], 1)
            self._pose = pose
            self._update_coverage(pose)
            self._record_pose(pose, env_idx)

    def _episode_seeds(self, env_idx: torch.Tensor) -> torch.Tensor:
        """(b,) int64 episode seeds of the envs being reset: ManiSkill's ``_episode_seed`` rows after a seeded
        reset (so a seed fixes the episode, as on the torch simulator), else fresh draws of torch's generator."""
        if getattr(self, "_reset_seeded", False):
            rows = np.asarray(self._episode_seed, dtype=np.int64).reshape(-1)[env_idx.cpu().numpy()]
            return torch.from_numpy(rows).to(self.device)
        return torch.randint(0, 2**31, (len(env_idx),), dtype=torch.int64, device=self.device)

    def _place_marker(self, goal: torch.Tensor, floor_height: torch.Tensor) -> None:
        """Move the goal posts of the envs the scene's reset mask selects (goal rows (k, 3) x, y, floor)."""
        p = torch.stack([goal[:, 0], goal[:, 1], goal[:, 2] * floor_height], 1)
        q = torch.tensor([[1.0, 0.0, 0.0, 0.0]], device=p.device).expand(len(p), 4)
        self._goal_marker.set_pose(Pose.create_from_pq(p, q))

    def _apply_poses(self) -> None:
        """Poses set outside a reset (the goal marker) reach the GPU sim's buffers only when applied: push them
        and fetch the state back (ManiSkill does this itself inside reset only). A no-op on the CPU sim."""
        if self.gpu_sim_enabled:
            self.scene._gpu_apply_all()
            self.scene._gpu_fetch_all()

    def set_goal(self, goal: torch.Tensor) -> None:
        """Put every env's goal at ``goal`` ((N, 3) float32 x, y, floor on the env device): the success
        test, the marker post and the observations follow at once. For tests and scripted curricula."""
        goal = torch.as_tensor(goal, dtype=torch.float32, device=self.device).reshape(self.num_envs, 3)
        self._goal = goal.clone()
        self._place_marker(self._goal, self._floor_height)
        self._apply_poses()
        self._at_goal_steps = torch.zeros_like(self._at_goal_steps)
        self._goal_obs = self._detect_goal(self._pose)

    def _goal_distance(self, pose: torch.Tensor) -> torch.Tensor:
        """(N,) straight-line xy distance (m) from the body to the goal."""
        return torch.linalg.norm(pose[:, :2] - self._goal[:, :2], dim=1)

    def _detect_goal(self, pose: torch.Tensor) -> torch.Tensor:
        """(N, 3) float32 on the env device: seen flag, bearing (rad, left positive) and distance (m) of the
        goal from the camera; seen while it is on the robot's floor, inside the camera's horizontal FOV,
        within ``max_range`` and no wall is nearer along the ray (the coverage maps' batched
        ``goal_visible``: on the device with the torch path); zeros when not seen."""
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        cx, cy = pose[:, 0] + CAMERA_FORWARD * c, pose[:, 1] + CAMERA_FORWARD * s
        seen, bearing, dist = self._coverage.goal_visible(
            self._goal[:, 0], self._goal[:, 1], self._goal[:, 2].long(), cx, cy, pose[:, 2], pose[:, 3].long(),
            fov_deg=Rover.camera_fov_deg, max_range=self.max_range)
        seen, bearing, dist = (torch.as_tensor(v, device=self.device) for v in (seen, bearing, dist))
        out = torch.stack([torch.ones_like(dist), bearing.float(), dist.float()], 1)
        return torch.where(seen.reshape(-1, 1), out, torch.zeros_like(out))

    def _pose_floor(self) -> torch.Tensor:
        """(N, 4) float32 on the env device: x, y, yaw, floor (the nearest floor to the body's height)."""
        p = self.agent.base_pose()
        fl = torch.round(p[:, 2] / self._floor_height).clamp(min=0)
        fl = torch.minimum(fl, (self._num_floors - 1).float())
        return torch.stack([p[:, 0], p[:, 1], p[:, 3], fl], 1)

    def _update_coverage(self, pose: torch.Tensor) -> None:
        """Reveal every env's current view and take its depth scan (pose (N, 4) x, y, yaw, floor):
        the coverage rays and the scan rays of all envs go in one raycast call."""
        kw = dict(num_rays=self.scan_rays, scan_fov_deg=self._obs_scan_fov, scan_max_range=self.max_range)
        if self._coverage.device is None:  # a host backend (numpy state): one host copy of the poses
            p = np.array(pose.detach().cpu().numpy().T, dtype=np.float64, order="C")  # (4, N) rows x, y, yaw, floor
            out = self._coverage.reveal_and_scan(p[0], p[1], p[2], p[3].astype(np.int64), **kw)
            new_area, scan = (torch.from_numpy(v).to(self.device) for v in out)  # no copy on the CPU
        else:
            new_area, scan = self._coverage.reveal_and_scan(pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3].long(), **kw)
        self._new_area, self._scan = new_area, scan / self.max_range
        if self._egocentric:
            self._goal_obs = self._detect_goal(pose)

    def _after_step(self):
        """Per control step, after the physics (and, on GPU, after ManiSkill fetched the new state)."""
        self._max_traj_len += 1  # host-side bound on every env's trajectory length: no device sync
        if self._max_traj_len >= self._traj.shape[1]:
            self._bound_or_grow_trajectories()
        pose = self._pose = self._pose_floor()  # read once per step; evaluate() and the obs reuse it
        self._update_coverage(pose)
        self._record_pose(pose)
        dist = self._goal_distance(pose)
        near = (dist < self.success_radius) & (pose[:, 3] == self._goal[:, 2])
        self._at_goal_steps = torch.where(near, self._at_goal_steps + 1, torch.zeros_like(self._at_goal_steps))
        self._success_once |= self._at_goal_steps >= self.success_hold_steps

    def _step_action(self, action):
        check_action(self, action)  # the shared hook (cvm_bench.tasks.common): shape, NaN/inf, range
        if action is not None and not isinstance(action, dict) and self.agent.controller.config.discrete:
            a = action if isinstance(action, torch.Tensor) else torch.as_tensor(np.asarray(action))
            action = a.reshape(-1)  # (N,): the controller maps indices to (v, omega)
        out = super()._step_action(action)
        self._after_step()
        return out

    def get_state_dict(self) -> dict:
        """ManiSkill's sim state plus ``task``: the goal (N, 3) and the success hold counter (N, 1)."""
        state = super().get_state_dict()
        state["task"] = dict(goal=self._goal.clone(), at_goal_steps=self._at_goal_steps[:, None].float())
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        """Set the sim state (and the goal, when ``state`` has ``task``); rows of ``state`` are the envs
        ``env_idx`` (default all). The fog-of-war map is not part of the state: it keeps what it has seen."""
        expected = self.get_state_dict()
        if not isinstance(state, dict) or "task" not in state:  # the goal is optional
            expected.pop("task")
        check_state_dict(type(self).__name__, expected, state, None if env_idx is None else len(torch.as_tensor(
            env_idx).reshape(-1)))
        sim = {k: v for k, v in state.items() if k != "task"}
        super().set_state_dict(sim, env_idx)
        rows = torch.arange(self.num_envs, device=self.device) if env_idx is None else torch.as_tensor(
            env_idx, device=self.device).long()
        task = state.get("task")
        pose = self._pose = self._pose_floor()
        if task is not None:
            goal = self._goal.clone()
            goal[rows] = torch.as_tensor(task["goal"], dtype=torch.float32, device=self.device).reshape(-1, 3)
            hold = torch.as_tensor(task["at_goal_steps"], device=self.device).reshape(-1).round().long()
            self._at_goal_steps[rows] = hold
            self._goal = goal
            self._place_marker(goal, self._floor_height)
            self._apply_poses()
        self._scan = self._depth_scan(pose)
        if self._egocentric:
            self._goal_obs = self._detect_goal(pose)

    def set_state(self, state, env_idx: torch.Tensor = None):
        """Flat ``get_state()`` vectors back into :meth:`set_state_dict`. ManiSkill's own
        ``BaseEnv.set_state`` reads its layout from ``_init_raw_state``, which has no ``actors`` entry
        (KeyError) in a scene without dynamic actors; this reads it from the live state instead."""
        state = torch.as_tensor(state, dtype=torch.float32, device=self.device)
        template = self.get_state_dict()
        out, start = {}, 0
        for group, entries in template.items():
            out[group] = {}
            for name, value in entries.items():
                size = value.shape[-1] if value.dim() > 1 else 1
                out[group][name] = state[:, start: start + size]
                start += size
        if start != state.shape[-1]:
            raise ValueError(f"state vectors have {state.shape[-1]} entries; this env's state has {start}")
        self.set_state_dict(out, env_idx)

    def evaluate(self) -> dict:
        pose = self._pose
        dev = self.device
        return dict(
            success=self._at_goal_steps >= self.success_hold_steps,
            distance_to_goal=self._goal_distance(pose),
            same_floor=pose[:, 3] == self._goal[:, 2],
            coverage=torch.as_tensor(self._coverage.fraction, dtype=torch.float32, device=dev),
            revealed_area_m2=torch.as_tensor(self._coverage.revealed_area_m2, dtype=torch.float32, device=dev),
        )

    # ------------------------------------------------------------------ rewards
    def compute_sparse_reward(self, obs, action, info: dict) -> torch.Tensor:
        """(N,) float32: 1.0 at success, else 0.0 (a float, as ManiSkill's sparse rewards are)."""
        return info["success"].to(torch.float32)

    def compute_dense_reward(self, obs, action, info: dict) -> torch.Tensor:
        """(N,) float32 in [0, 2], DENSE_SUCCESS_REWARD at success (see the class docstring): non-negative
        and largest at success, as ManiSkill's dense rewards are, so normalized_dense lies in [0, 1]."""
        return dense_reward(self._new_area, info["distance_to_goal"], info["same_floor"], info["success"],
                            self.max_range, self.control_freq)

    def compute_normalized_dense_reward(self, obs, action, info: dict) -> torch.Tensor:
        """(N,) float32: the dense reward / DENSE_SUCCESS_REWARD (1.0 at success)."""
        return self.compute_dense_reward(obs, action, info) / self.DENSE_SUCCESS_REWARD

    # ------------------------------------------------------------------ observations
    def _depth_scan(self, pose: torch.Tensor) -> torch.Tensor:
        """(N, scan_rays) float32 wall distances / max_range in [0, 1] from ``pose``, on the env device
        (the per-step scan comes with the coverage update; this one is for a state set from outside)."""
        d = self._coverage.scan(pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3].long(), num_rays=self.scan_rays,
                                fov_deg=self._obs_scan_fov, max_range=self.max_range)
        return torch.as_tensor(d, device=self.device) / self.max_range

    def _get_obs_agent(self):
        if self._egocentric:  # odometry only: no global pose outside the state modes
            return dict(velocity=self.agent.body_velocity())
        return super()._get_obs_agent()

    def _get_obs_extra(self, info: dict):
        if self._egocentric:
            return dict(scan=self._scan, goal_seen=self._goal_obs[:, :1], goal=self._goal_obs[:, 1:])
        pose = self._pose
        d = self._goal[:, :2] - pose[:, :2]
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        goal = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], torch.linalg.norm(d, dim=1),
                            self._goal[:, 2] - pose[:, 3]], 1)
        return dict(goal=goal, floor=pose[:, 3:4], scan=self._scan)

    def _raycast_depth(self) -> torch.Tensor:
        """(N, S, S, 1) int16 z-depth in mm of the forward camera against the plan meshes (0 beyond
        ``depth_far``): by columns on single-floor plans without ramps, else one ray per pixel. On the CPU
        open3d casts on the host (:meth:`_host_depth`); elsewhere the same images are cast in torch on the
        env device with no host read (:meth:`_device_depth`)."""
        if not host_reads_free(self.device):
            return self._device_depth()
        # mm on the host (numpy: the raycasts are host arrays; torch's elementwise round here cost
        # more than the raycast itself on a loaded 2-core CPU), then one copy to the env device
        mm = np.rint(self._host_depth() * 1000.0).astype(np.int16)[..., None]
        return torch.from_numpy(mm).to(self.device)

    def _host_depth(self) -> np.ndarray:
        """(N, S, S) float32 z-depth in m by open3d on the host (ColumnDepth where it is exact, else
        PlanRaycaster.depth_image): the CPU sim's depth, the reference of :meth:`_device_depth`."""
        p = self.agent.base_pose().cpu()  # the open3d raycasts run on the host
        x = p[:, 0] + CAMERA_FORWARD * torch.cos(p[:, 3])
        y = p[:, 1] + CAMERA_FORWARD * torch.sin(p[:, 3])
        if self._column_depth.exact:
            d = self._column_depth(self._coverage.raycaster, x, y, p[:, 2] + CAMERA_HEIGHT, p[:, 3])
        else:
            d = self._coverage.raycaster.depth_image(x, y, p[:, 2] + CAMERA_HEIGHT, p[:, 3], width=self.image_size,
                                                     height=self.image_size, hfov_deg=Rover.camera_fov_deg,
                                                     max_range=self.depth_far)
        return np.asarray(d, dtype=np.float32)

    def _device_depth(self, mm: bool = True) -> torch.Tensor:
        """:meth:`_raycast_depth` off the CPU, on the env device: :class:`cvm_bench.sim.camera.TorchCamera` (the
        torch simulator's camera), ColumnDepth's column scheme where that is exact, else one ray per pixel
        against the plans' boxes and ramp wedges (what the mesh holds). mm=False: (N, S, S) float32 m, the
        values the int16 mm image rounds (docs/architecture.md: within micrometres of :meth:`_host_depth`)."""
        cam = self._depth_camera
        if cam is None:  # host work once (the plans' tables); _load_scene passes it every new layout
            from cvm_bench.sim.camera import TorchCamera

            cam = self._depth_camera = TorchCamera(self._plans, image_size=self.image_size,
                                                   hfov_deg=Rover.camera_fov_deg, depth_far=self.depth_far,
                                                   device=self.device)
        p = self.agent.base_pose()
        x = p[:, 0] + CAMERA_FORWARD * torch.cos(p[:, 3])
        y = p[:, 1] + CAMERA_FORWARD * torch.sin(p[:, 3])
        return (cam.depth_mm if mm else cam.depth)(x, y, p[:, 2] + CAMERA_HEIGHT, p[:, 3])

    def get_sensor_params(self) -> dict:
        """Camera parameters; outside the state modes the intrinsics only (the extrinsics are the
        camera's global pose, privileged)."""
        params = super().get_sensor_params()
        if not self._egocentric:
            return params
        return {name: {k: v for k, v in p.items() if k == "intrinsic_cv"} for name, p in params.items()}

    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict:
        vis = self.obs_mode_struct.visual
        # the state modes render both (render_mode="sensors", get_sensor_images), as ManiSkill does
        rgb, depth = (vis.rgb, vis.depth) if self._egocentric else (True, True)
        data = {}
        if rgb:
            self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
            cam = self.scene.sensors["rover_camera"]
            cam.capture()
            data.update(cam.get_obs(rgb=True, depth=False, position=False, segmentation=False,
                                    apply_texture_transforms=apply_texture_transforms))
        if depth:
            data["depth"] = self._raycast_depth()
        return {"rover_camera": data}

    @property
    def plans(self) -> list[FloorPlan]:
        """The N floor plans of the current layout."""
        return list(self._plans)

    @property
    def coverage_map(self) -> Coverage:
        """The live fog-of-war maps of the N envs: the numpy reference in host memory (CPU sim default), or
        the torch path on ``coverage_device`` (GPU sim default)."""
        return self._coverage

    @property
    def goal(self) -> torch.Tensor:
        """(N, 3) float32 goal x, y, floor."""
        return self._goal


@register_env(EasyTier.UID, max_episode_steps=EasyTier.MAX_EPISODE_STEPS)
class RoomCoverageEasyEnv(EasyTier, RoomCoverageEnv):
    __doc__ = RoomCoverageEnv.__doc__ + "\n    Easy: 1 floor, 6 rooms (tier 1F6R-easy).\n"


@register_env(MediumTier.UID, max_episode_steps=MediumTier.MAX_EPISODE_STEPS)
class RoomCoverageMediumEnv(MediumTier, RoomCoverageEnv):
    __doc__ = RoomCoverageEnv.__doc__ + "\n    Medium: 1 floor, 9 rooms (tier 1F9R-medium).\n"


@register_env(HardTier.UID, max_episode_steps=HardTier.MAX_EPISODE_STEPS)
class RoomCoverageHardEnv(HardTier, RoomCoverageEnv):
    __doc__ = RoomCoverageEnv.__doc__ + "\n    Hard: 2 floors, 18 rooms, narrow corridors, a ramp (tier 2F18R-hard).\n"


# gym.make(id, sim_backend="torch") builds the torch simulator, however this module was imported
restore_lazy_specs([RoomCoverageEasyEnv.UID, RoomCoverageMediumEnv.UID, RoomCoverageHardEnv.UID])
