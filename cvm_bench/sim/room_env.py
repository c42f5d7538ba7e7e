"""Room coverage on a batched torch simulator: ``gym.make("CVM-RoomCoverage-<Tier>-v1", sim_backend="torch")``.

N envs in one process, every tensor on one torch device (CPU or CUDA), no SAPIEN or ManiSkill. The task
is the ManiSkill env's (:class:`cvm_bench.tasks.room_coverage.RoomCoverageEnv`), from the same code:
tiers, layouts, episode sampling and rewards (:mod:`cvm_bench.tasks.room_task`), the fog of war, scan and
goal detection (:class:`cvm_bench.coverage.fog_torch.TorchCoverage`), the episode records
(:class:`cvm_bench.tasks.room_records.EpisodeRecords`) and the rover's constants
(:mod:`cvm_bench.tasks.rover_spec`). Its own parts are the rover's motion
(:class:`cvm_bench.sim.rover_dynamics.RoverDynamics`, fitted to ManiSkill rollouts) and the camera
(:class:`cvm_bench.sim.camera.TorchCamera`: the depth cast in torch, RGB flat-shaded).

The API is ManiSkill's GPU batch with :class:`~mani_skill.vector.wrappers.gymnasium.ManiSkillVectorEnv` on
top: torch tensors in and out, ``reward`` / ``terminated`` / ``truncated`` (N,) and ``info`` values (N,);
with ``auto_reset`` (default) an env whose episode ended is reset inside ``step`` by masked writes (no
Python loop over envs, no host sync; ``info["final_observation"]`` / ``info["final_info"]`` hold the
finished step, ``info["_final_info"]`` the mask), else ``reset(options={"env_idx": ...})`` resets some.

Seeds: ``reset(seed=s)`` seeds episodes as ManiSkill does (an int: env 0 plays seed s, the others seeds
drawn from it; a list: one seed per env), so a ManiSkill env reset with env i's seed plays env i's
episode; later episodes chain seeds per env. ``reset(seed=run_seed, options={"purpose": "train"})``
follows the trainer's schedule instead: env i's k-th episode has seed
``cvm_bench.agents.env_worker.episode_seed(run_seed, purpose, i, k)``, as on the CPU vector envs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.fog_torch import TorchCoverage
from cvm_bench.devices import auto_uses_cuda, host_reads_free
from cvm_bench.seeding import episode_seed, hash31
from cvm_bench.sim.spaces import batch_action_space, flatten_obs, space_of
from cvm_bench.tasks.actions import check_array_action
from cvm_bench.tasks.env_api import check_reset_args
from cvm_bench.tasks.room_records import EpisodeRecords
from cvm_bench.tasks.room_task import (
    DENSE_SUCCESS_REWARD,
    RoomTier,
    SpawnTables,
    as_seed,
    check_room_options,
    dense_reward,
    layout_arguments,
    sample_episodes,
)
from cvm_bench.tasks.rover_spec import (
    CAMERA_FORWARD,
    CAMERA_FOV_DEG,
    CAMERA_HEIGHT,
    CONTROL_FREQ,
    DISCRETE_ACTIONS,
    MAX_ANGULAR,
    MAX_LINEAR,
    SIM_FREQ,
)

__all__ = ["TorchRoomCoverageEnv", "resolve_device"]

_OPTIONS = ("layout_seed", "floor_plan", "layout_pool", "cell_size", "fov_deg", "max_range", "scan_rays",
            "scan_fov_deg", "image_size", "depth_far", "success_radius", "success_hold_steps", "coverage_device",
            "robot_uids", "max_episode_steps", "auto_reset", "ignore_terminations", "reconfiguration_freq",
            "num_envs", "obs_mode", "reward_mode", "control_mode", "device", "sim_backend", "render_mode")


def resolve_device(device) -> torch.device:
    """``"auto"``/None -> cuda if available, else cpu; a device that does not exist -> ValueError naming the valid ones."""
    if device in (None, "auto"):
        return torch.device("cuda" if auto_uses_cuda() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device {device!r} is not a torch device ({e}); valid: 'auto', 'cpu', 'cuda', 'cuda:K'") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (dev.index or 0) >= count:
            have = ", ".join(["'cpu'"] + [f"'cuda:{k}'" for k in range(count)])
            raise ValueError(f"device {device!r} does not exist on this machine; valid: 'auto', {have}")
    elif dev.type != "cpu":
        try:
            torch.empty(0, device=dev)
        except (RuntimeError, AssertionError) as e:
            raise ValueError(f"device {device!r} cannot hold tensors here ({e}); valid: 'auto', 'cpu', 'cuda'") from None
    return dev


class TorchRoomCoverageEnv(EpisodeRecords, RoomTier, gym.Env):
    """The room-coverage task (see :class:`cvm_bench.tasks.room_coverage.RoomCoverageEnv`: task, randomizations,
    success, observations, rewards, actions) on the batched torch simulator; the tier subclasses are built by
    :mod:`cvm_bench.sim`. Observation modes ``state``, ``state_dict``, ``depth``, ``rgb``, ``rgbd``, ``none``:
    as ManiSkill's, except that ``rgb`` is a flat-shaded image of the same cast as the depth (walls, floors
    coloured per room, ramps, the goal post; no lighting), not SAPIEN's render. ``egocentric`` (this
    simulator only): the visual modes' vector part alone (odometry, the forward scan, the goal detection),
    no camera image.
    """

    SUPPORTED_ROBOTS = ["cvm_rover"]
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "rgb", "depth", "rgbd", "egocentric")
    SUPPORTED_REWARD_MODES = ("sparse", "dense", "normalized_dense", "none")
    SUPPORTED_CONTROL_MODES = ("se2_discrete", "se2_vel")
    DENSE_SUCCESS_REWARD = DENSE_SUCCESS_REWARD
    sim_backend = "torch"
    sim_freq, control_freq = SIM_FREQ, CONTROL_FREQ
    metadata: dict = {"render_modes": []}

    def __init__(self, num_envs: int = 1, obs_mode: str | None = None, reward_mode: str | None = None,
                 control_mode: str | None = None, device: Any = "auto", sim_backend: str = "torch",
                 max_episode_steps: int | None = None, auto_reset: bool = True, ignore_terminations: bool = False,
                 reconfiguration_freq: int | None = None, robot_uids: Any = "cvm_rover", layout_seed: int | None = None,
                 floor_plan: Any = None, layout_pool: Sequence[Any] | None = None, cell_size: float = 0.05,
                 fov_deg: float = 90.0, max_range: float = 5.0, scan_rays: int = 32, scan_fov_deg: float = 360.0,
                 image_size: int = 128, depth_far: float = 10.0, success_radius: float = 0.5,
                 success_hold_steps: int = 5, coverage_device: Any = "auto", render_mode: str | None = None,
                 **unsupported):
        name = type(self).__name__
        if unsupported:
            raise ValueError(f"{name}: unsupported argument(s) {', '.join(sorted(unsupported))} for sim_backend='torch'; "
                             f"valid: {', '.join(sorted(_OPTIONS))}")
        if sim_backend != "torch":
            raise ValueError(f"{name} is the torch simulator: sim_backend must be 'torch', got {sim_backend!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r}; must be an integer >= 1")
        choices = (("obs_mode", obs_mode, self.SUPPORTED_OBS_MODES), ("reward_mode", reward_mode,
                   self.SUPPORTED_REWARD_MODES), ("control_mode", control_mode, self.SUPPORTED_CONTROL_MODES))
        for what, value, valid in choices:
            if value is not None and value not in valid:
                raise ValueError(f"{name}: unknown {what} {value!r} for sim_backend='torch'; valid: {', '.join(valid)}")
        if robot_uids not in ("cvm_rover", ("cvm_rover",), ["cvm_rover"]):
            raise ValueError(f"{name}: unsupported robot_uids {robot_uids!r}; supported: 'cvm_rover'")
        if render_mode is not None:
            raise ValueError(f"{name}: the torch simulator does not render (render_mode={render_mode!r}); draw "
                             "coverage maps from the episode records (`cvm-bench coverage-map`)")
        self.device = resolve_device(device)
        if coverage_device not in ("auto", None) and resolve_device(coverage_device) != self.device:
            raise ValueError(f"{name}: coverage_device={coverage_device!r}; the torch simulator keeps coverage on its "
                             f"device ({self.device}); pass 'auto'")
        check_room_options(cell_size, fov_deg, max_range, scan_rays, scan_fov_deg, image_size, depth_far,
                           success_radius, success_hold_steps)  # as the ManiSkill env checks them
        self.num_envs = int(num_envs)
        self.obs_mode = obs_mode or "state"
        self.reward_mode = reward_mode or "sparse"
        self.control_mode = control_mode or "se2_discrete"
        self.max_episode_steps = int(self.MAX_EPISODE_STEPS if max_episode_steps is None else max_episode_steps)
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.auto_reset, self.ignore_terminations = bool(auto_reset), bool(ignore_terminations)
        self._fixed_plans, self._layout_pool, varied = layout_arguments(self.TIER, self.num_envs, layout_seed,
                                                                        floor_plan, layout_pool)
        if reconfiguration_freq is None:  # ManiSkill's object-set rule (see RoomCoverageEnv)
            reconfiguration_freq = 1 if varied and self.num_envs == 1 else 0
        self.reconfiguration_freq = int(reconfiguration_freq) if varied else 0
        self._egocentric = "state" not in self.obs_mode and self.obs_mode != "none"
        self.cell_size, self.fov_deg, self.max_range = float(cell_size), float(fov_deg), float(max_range)
        self.scan_rays, self.scan_fov_deg = int(scan_rays), float(scan_fov_deg)
        self._obs_scan_fov = min(self.scan_fov_deg, CAMERA_FOV_DEG) if self._egocentric else self.scan_fov_deg
        self.image_size, self.depth_far = int(image_size), float(depth_far)
        self.success_radius, self.success_hold_steps = float(success_radius), int(success_hold_steps)
        self.layout_seed = layout_seed
        self.single_action_space = (gym.spaces.Discrete(len(DISCRETE_ACTIONS)) if self.control_mode == "se2_discrete"
                                    else gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32))
        self.action_space = batch_action_space(self.single_action_space, self.num_envs)
        dev = self.device
        self._cmd_scale = torch.tensor([MAX_LINEAR, MAX_ANGULAR], device=dev)
        self._cmd_table = torch.tensor(DISCRETE_ACTIONS, dtype=torch.float32, device=dev) * self._cmd_scale
        self._plans: list[FloorPlan] = []
        self._plan_history: dict[int, list[FloorPlan]] = {}
        self._plan_version = -1
        self._coverage: TorchCoverage | None = None
        self._dyn = self._camera = None
        self._spawn_cache: dict = {}
        self._sync_free = host_reads_free(dev)  # a host read of a CPU tensor costs no device sync
        n = self.num_envs
        self._arange = torch.arange(n, device=dev)
        self._elapsed = torch.zeros(n, dtype=torch.long, device=dev)
        self._ep_seed = torch.zeros(n, dtype=torch.long, device=dev)
        self._ep_count = torch.zeros(n, dtype=torch.long, device=dev)
        self._schedule: tuple[int, int] | None = None  # (run seed, purpose code) of the trainer's seed schedule
        self._resets = 0
        self.num_scene_builds = 0
        super().__init__()
        # the spaces come from a first observation, as ManiSkill builds them (an unseeded first reset)
        self.reset()
        obs = self._get_obs()
        self.single_observation_space = space_of(obs, batched=False)
        self.observation_space = space_of(obs, batched=True)

    # ------------------------------------------------------------------ layouts
    def _draw_plan(self, i: int, seed: int) -> FloorPlan:
        """Env i's plan at a (re)configuration with episode seed ``seed``, as the ManiSkill env draws it (its
        ``_batched_episode_rng`` is a ``RandomState(seed)`` per env)."""
        if self._fixed_plans is not None:
            return self._fixed_plans[0 if len(self._fixed_plans) == 1 else i]
        if self._layout_pool is not None:
            p = self._layout_pool[int(np.random.RandomState(seed).randint(0, len(self._layout_pool)))]
            return FloorPlan.generate(self.TIER, p) if isinstance(p, int) else p
        return FloorPlan.generate(self.TIER, int(seed))

    def _set_plans(self, plans: list[FloorPlan], env_idx: torch.Tensor | None = None) -> None:
        """Host work of a layout change: every part's per-plan tables (all envs, or rows env_idx)."""
        from cvm_bench.sim.camera import TorchCamera
        from cvm_bench.sim.rover_dynamics import RoverDynamics

        self.num_scene_builds += 1
        if env_idx is None:
            self._plans = list(plans)
        else:
            new = list(self._plans)
            for k, i in enumerate(env_idx.tolist()):
                new[i] = plans[k]
            self._plans = new
        self._plan_version += 1
        self._plan_history[self._plan_version] = self._plans
        if len(self._plan_history) > 8 and getattr(self, "_last", None) is not None:
            used = set(self._last["version"].cpu().tolist()) | {self._plan_version}  # once per layout change
            self._plan_history = {v: p for v, p in self._plan_history.items() if v in used}
        if self._coverage is None:
            self._coverage = TorchCoverage(self._plans, cell_size=self.cell_size, fov_deg=self.fov_deg,
                                           max_range=self.max_range, device=self.device)
            self._dyn = RoverDynamics(self._plans, device=self.device)
            if self.obs_mode in ("depth", "rgb", "rgbd"):
                self._camera = TorchCamera(self._plans, image_size=self.image_size, hfov_deg=CAMERA_FOV_DEG,
                                           depth_far=self.depth_far, device=self.device)
        else:  # rows env_idx only: the other envs keep their maps and bodies
            self._coverage.set_plans(plans, env_idx)
            self._dyn.set_plans(plans, env_idx)
            if self._camera is not None:
                self._camera.set_plans(plans, env_idx)
        self._spawn = SpawnTables.build(self._plans, self.device, cache=self._spawn_cache)
        self._floor_height, self._num_floors = self._spawn.floor_height, self._spawn.num_floors
        self._alloc_buffers()
        if self.auto_reset and self._traj.shape[1] < self.max_episode_steps + 1:
            self._grow_trajectories()  # auto-reset bounds every episode by the time limit: no growth later

    # ------------------------------------------------------------------ seeds
    def _explicit_seeds(self, seed, count: int) -> torch.Tensor:
        """ManiSkill's episode seeds of ``reset(seed=...)``: an int seeds env 0 and draws the others from
        ``RandomState(seed)``; a list gives one per env being reset."""
        if np.iterable(seed) and not isinstance(seed, (str, bytes)):
            seeds = np.asarray(list(seed), dtype=np.int64).reshape(-1)
            if len(seeds) != count:
                raise ValueError(f"reset(seed=...): got {len(seeds)} seeds for {count} envs being reset")
        else:
            s = as_seed("seed", seed)
            seeds = np.array([s] + np.random.RandomState(s).randint(2**31, size=count - 1).tolist(), dtype=np.int64)
        return torch.from_numpy(seeds).to(self.device)

    def _next_seeds(self) -> torch.Tensor:
        """(N,) the seeds of every env's episode ``_ep_count`` (the schedule's, or a per-env chain)."""
        if self._schedule is not None:
            return episode_seed(self._schedule[0], self._schedule[1], self._arange, self._ep_count)
        return hash31(self._ep_seed, 0x5EED)

    # ------------------------------------------------------------------ reset
    def reset(self, seed=None, options: dict | None = None):
        """Reset all envs, or ``options["env_idx"]`` ((k,) indices); returns (obs, info).

        ``seed``: see the module docstring. ``options``: ``env_idx``; ``reconfigure`` (draw new layouts:
        whole batch only, as ManiSkill); ``purpose`` ("train"/"eval": seed episodes by the trainer's
        schedule with run seed ``seed``); ``episode`` ((N,) episode indices to start the schedule's
        counters at, for a resumed run).
        """
        check_reset_args(type(self).__name__, self.num_envs, seed, options)
        options = dict(options or {})
        n, dev = self.num_envs, self.device
        env_idx = options.get("env_idx")
        if env_idx is None:
            mask = torch.ones(n, dtype=torch.bool, device=dev)
        else:
            idx = torch.as_tensor(env_idx, device=dev).long().reshape(-1)
            mask = torch.zeros(n, dtype=torch.bool, device=dev).index_fill_(0, idx, True)
        first = self._coverage is None
        reconfigure = bool(options.get("reconfigure", False)) or first or (
            env_idx is None and self.reconfiguration_freq > 0 and self._resets % self.reconfiguration_freq == 0)
        if reconfigure and env_idx is not None and not first:
            raise RuntimeError("Cannot do a partial reset and reconfigure the environment. You must do one or the other.")
        if not first:
            self._save_records(None, mask=mask)
        if "purpose" in options:
            from cvm_bench.seeding import PURPOSE_CODES

            if options["purpose"] not in PURPOSE_CODES:
                raise ValueError(f"unknown purpose {options['purpose']!r}; valid: {', '.join(PURPOSE_CODES)}")
            self._schedule = (as_seed("seed", 0 if seed is None else seed), PURPOSE_CODES[options["purpose"]])
            start = torch.as_tensor(options.get("episode", 0), dtype=torch.long, device=dev).expand(n)
            self._ep_count = torch.where(mask, start, self._ep_count)
            self._ep_seed = torch.where(mask, self._next_seeds(), self._ep_seed)
        elif seed is not None:
            self._schedule = None
            count = n if env_idx is None else int(mask.sum())
            seeds = self._explicit_seeds(seed, count)
            full = self._ep_seed.clone()
            full[mask] = seeds  # a reset-time write (host-side index)
            self._ep_seed, self._ep_count = full, torch.where(mask, 0, self._ep_count)
        elif not first:
            self._ep_count = self._ep_count + mask.long()
            self._ep_seed = torch.where(mask, self._next_seeds(), self._ep_seed)
        else:  # never seeded: ManiSkill's fixed default main seeds (2022 + i)
            self._ep_seed = hash31(2022, self._arange)
        if env_idx is None:
            self._resets += 1
        if reconfigure:
            seeds = self._ep_seed.cpu().tolist()  # host work of a layout change
            self._set_plans([self._draw_plan(i, s) for i, s in enumerate(seeds)])
        self._begin_episodes(mask)
        info = self.evaluate()
        info["reconfigure"] = reconfigure
        return self._get_obs(), info

    def _begin_episodes(self, mask: torch.Tensor) -> None:
        """Start a new episode in every env where ``mask`` (N,) bool: start, goal, counters, fog, first view.
        Masked writes over all N envs (no Python loop over envs, no host sync)."""
        ep = sample_episodes(self._spawn, self._arange, self._ep_seed, self.GOAL_MIN_HOP_FRAC)
        m1 = mask[:, None]
        self._dyn.place(mask, ep["start_xy"][:, 0], ep["start_xy"][:, 1], ep["yaw"], ep["start_floor"])
        self._start = torch.where(m1, torch.cat([ep["start_xy"], ep["start_floor"][:, None].float()], 1), self._start)
        self._goal = torch.where(m1, torch.cat([ep["goal_xy"], ep["goal_floor"][:, None].float()], 1), self._goal)
        zero = torch.zeros_like(self._at_goal_steps)
        self._at_goal_steps = torch.where(mask, zero, self._at_goal_steps)
        self._success_once = self._success_once & ~mask
        self._traj_len = torch.where(mask, zero, self._traj_len)
        self._elapsed = torch.where(mask, zero, self._elapsed)
        if not self.auto_reset and bool(mask.all()):  # reset() only (a host read there, once per reset)
            self._max_traj_len = 1
        cov = self._coverage
        if self._sync_free:  # on the CPU the reset envs' indices are free: rewrite their maps alone
            idx = torch.nonzero(mask).reshape(-1)
            cov.fog[idx] = cov.floor_mask[idx].to(torch.uint8) + cov.seeable[idx].to(torch.uint8)
            cov.revealed_cells[idx] = 0
        else:  # the fog of a fresh map, by a masked write over all N maps (no host sync)
            unseen = cov.floor_mask.to(torch.uint8) + cov.seeable.to(torch.uint8)
            cov.fog.copy_(torch.where(mask[:, None, None, None], unseen, cov.fog))
            cov.revealed_cells = torch.where(m1, torch.zeros_like(cov.revealed_cells), cov.revealed_cells)
        # the first view: the reset envs from their start, the others again from where they are (nothing new)
        pose = self._pose = self._pose_floor()
        self._update_coverage(pose)
        self._record_masked(pose, mask)

    # ------------------------------------------------------------------ step
    def step(self, action):
        """One control step of all N envs -> (obs, reward (N,), terminated (N,), truncated (N,), info)."""
        cmd = self._command(action)
        self._dyn.step(cmd)
        self._elapsed = self._elapsed + 1
        if not self.auto_reset:
            self._max_traj_len += 1  # host-side bound of the trajectory rows
            if self._max_traj_len >= self._traj.shape[1]:
                self._bound_or_grow_trajectories()
        pose = self._pose = self._pose_floor()
        self._update_coverage(pose)
        self._record_masked(pose, None)
        near = (self._goal_distance(pose) < self.success_radius) & (pose[:, 3] == self._goal[:, 2])
        self._at_goal_steps = torch.where(near, self._at_goal_steps + 1, torch.zeros_like(self._at_goal_steps))
        self._success_once = self._success_once | (self._at_goal_steps >= self.success_hold_steps)
        info = self.evaluate()
        reward = self._reward(info)
        terminated = info["success"].clone() if not self.ignore_terminations else torch.zeros_like(info["success"])
        truncated = self._elapsed >= self.max_episode_steps
        obs = self._get_obs()
        if self.auto_reset:
            done = terminated | truncated
            info["final_info"], info["_final_info"] = dict(info), done
            info["final_observation"], info["_final_observation"] = obs, done
            if self._sync_free and not bool(done.any()):  # free on the CPU: skip the masked reset
                return obs, reward, terminated, truncated, info
            self._auto_reset(done)
            obs = self._get_obs()
        return obs, reward, terminated, truncated, info

    def _auto_reset(self, done: torch.Tensor) -> None:
        if self._sync_free:  # the CPU: copy the ended envs' records alone (the same rows as the masked copy)
            self._save_records(torch.nonzero(done).reshape(-1))
        else:
            self._save_records(None, mask=done)
        self._ep_count = self._ep_count + done.long()
        self._ep_seed = torch.where(done, self._next_seeds(), self._ep_seed)
        if self.reconfiguration_freq > 0:  # new layouts: host work (generation), so a host read here
            redraw = done & (self._ep_count % self.reconfiguration_freq == 0)
            idx = torch.nonzero(redraw).flatten()
            if len(idx):
                seeds = self._ep_seed[idx].cpu().tolist()
                self._set_plans([self._draw_plan(int(i), s) for i, s in zip(idx.tolist(), seeds)], idx)
        self._begin_episodes(done)

    def _command(self, action) -> torch.Tensor:
        """A checked batched action -> (N, 2) float32 (v m/s, omega rad/s) on the device."""
        check_array_action(f"{type(self).__name__} action", action, self.single_action_space, self.num_envs)
        a = action if isinstance(action, torch.Tensor) else torch.as_tensor(np.asarray(action))
        a = a.to(self.device)
        if self.control_mode == "se2_discrete":
            idx = (a.round() if a.is_floating_point() else a).long().reshape(-1).expand(self.num_envs)
            return self._cmd_table[idx.clamp(0, len(DISCRETE_ACTIONS) - 1)]  # a GPU batch is not value-checked
        return a.float().reshape(-1, 2).expand(self.num_envs, 2).clamp(-1.0, 1.0) * self._cmd_scale

    # ------------------------------------------------------------------ task state
    def _pose_floor(self) -> torch.Tensor:
        """(N, 4) float32: x, y, yaw, floor of every body (as the ManiSkill env's ``_pose_floor``)."""
        p = self._dyn.base_pose()
        return torch.stack([p[:, 0], p[:, 1], p[:, 3], self._dyn.floor().float()], 1)

    def _record_masked(self, pose: torch.Tensor, mask: torch.Tensor | None) -> None:
        """Append ``pose`` to the trajectory rows of the envs where ``mask`` (None: all), by masked writes."""
        row = self._traj_len.clamp(max=self._traj.shape[1] - 1)
        if mask is None:
            self._traj[self._arange, row] = pose
            self._traj_len = self._traj_len + 1
            return
        self._traj[self._arange, row] = torch.where(mask[:, None], pose, self._traj[self._arange, row])
        self._traj_len = self._traj_len + mask.long()

    def _update_coverage(self, pose: torch.Tensor) -> None:
        new_area, scan = self._coverage.reveal_and_scan(pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3].long(),
                                                        num_rays=self.scan_rays, scan_fov_deg=self._obs_scan_fov,
                                                        scan_max_range=self.max_range)
        self._new_area, self._scan = new_area, scan / self.max_range
        if self._egocentric:
            self._goal_obs = self._detect_goal(pose)

    def _goal_distance(self, pose: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(pose[:, :2] - self._goal[:, :2], dim=1)

    def _detect_goal(self, pose: torch.Tensor) -> torch.Tensor:
        """(N, 3) seen flag, bearing (rad, left positive), distance (m) of the goal from the camera (zeros unseen)."""
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        cx, cy = pose[:, 0] + CAMERA_FORWARD * c, pose[:, 1] + CAMERA_FORWARD * s
        seen, bearing, dist = self._coverage.goal_visible(
            self._goal[:, 0], self._goal[:, 1], self._goal[:, 2].long(), cx, cy, pose[:, 2], pose[:, 3].long(),
            fov_deg=CAMERA_FOV_DEG, max_range=self.max_range)
        out = torch.stack([torch.ones_like(dist), bearing.float(), dist.float()], 1)
        return torch.where(seen.reshape(-1, 1), out, torch.zeros_like(out))

    def set_goal(self, goal: torch.Tensor) -> None:
        """Put every env's goal at ``goal`` ((N, 3) x, y, floor); for tests and scripted curricula."""
        self._goal = torch.as_tensor(goal, dtype=torch.float32, device=self.device).reshape(self.num_envs, 3).clone()
        self._at_goal_steps = torch.zeros_like(self._at_goal_steps)
        if self._egocentric:
            self._goal_obs = self._detect_goal(self._pose)

    def evaluate(self) -> dict:
        """``success``, ``distance_to_goal``, ``same_floor``, ``coverage``, ``revealed_area_m2``, ``elapsed_steps``: (N,)."""
        pose, cov = self._pose, self._coverage
        return dict(success=self._at_goal_steps >= self.success_hold_steps, distance_to_goal=self._goal_distance(pose),
                    same_floor=pose[:, 3] == self._goal[:, 2], coverage=cov.fraction,
                    revealed_area_m2=cov.revealed_area_m2, elapsed_steps=self._elapsed.clone())

    def _reward(self, info: dict) -> torch.Tensor:
        if self.reward_mode == "sparse":
            return info["success"].float()
        if self.reward_mode == "none":
            return torch.zeros(self.num_envs, device=self.device)
        dense = dense_reward(self._new_area, info["distance_to_goal"], info["same_floor"], info["success"],
                             self.max_range, self.control_freq)
        return dense / self.DENSE_SUCCESS_REWARD if self.reward_mode == "normalized_dense" else dense

    # ------------------------------------------------------------------ observations
    def _get_obs(self):
        if self.obs_mode == "none":
            return {}
        vel = self._dyn.body_velocity()
        if not self._egocentric:
            p = self._dyn.base_pose()
            pose = self._pose
            d = self._goal[:, :2] - pose[:, :2]
            c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
            goal = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], torch.linalg.norm(d, dim=1),
                                self._goal[:, 2] - pose[:, 3]], 1)
            obs = dict(agent=dict(pose=torch.stack([p[:, 0], p[:, 1], p[:, 2], torch.cos(p[:, 3]), torch.sin(p[:, 3])], 1),
                                  velocity=vel),
                       extra=dict(goal=goal, floor=pose[:, 3:4], scan=self._scan))
            return flatten_obs(obs) if self.obs_mode == "state" else obs
        obs = dict(agent=dict(velocity=vel),
                   extra=dict(scan=self._scan, goal_seen=self._goal_obs[:, :1], goal=self._goal_obs[:, 1:]))
        if self.obs_mode != "egocentric":
            obs.update(sensor_param=dict(rover_camera=dict(intrinsic_cv=self._intrinsics())),
                       sensor_data=dict(rover_camera=self._images()))
        return obs

    def _intrinsics(self) -> torch.Tensor:
        """(N, 3, 3) float32 pinhole intrinsics of the forward camera (square pixels, 90-degree FOV)."""
        s = self.image_size
        f = (s / 2) / math.tan(math.radians(CAMERA_FOV_DEG) / 2)
        k = torch.tensor([[f, 0.0, s / 2], [0.0, f, s / 2], [0.0, 0.0, 1.0]], device=self.device)
        return k.expand(self.num_envs, 3, 3)

    def _images(self) -> dict:
        p = self._dyn.base_pose()
        x = p[:, 0] + CAMERA_FORWARD * torch.cos(p[:, 3])
        y = p[:, 1] + CAMERA_FORWARD * torch.sin(p[:, 3])
        z = p[:, 2] + CAMERA_HEIGHT
        out = {}
        if self.obs_mode in ("rgb", "rgbd"):
            out["rgb"] = self._camera.rgb(x, y, z, p[:, 3], goal=self._goal)
        if self.obs_mode in ("depth", "rgbd"):
            out["depth"] = self._camera.depth_mm(x, y, z, p[:, 3])
        return out

    # ------------------------------------------------------------------ state (exact resume)
    _STATE_KEYS = ("_goal", "_start", "_at_goal_steps", "_success_once", "_elapsed", "_ep_seed", "_ep_count", "_traj",
                   "_traj_len", "_new_area", "_scan", "_pose")

    def get_state_dict(self) -> dict:
        """Everything the next steps depend on, as CPU tensors and plain data (torch.save-able): the rover,
        the task tensors, the fog of war (bit-packed), the records, the layouts and the seed schedule.
        ``set_state_dict`` of it continues bit for bit."""
        cov = self._coverage
        state = {k: getattr(self, k).cpu().clone() for k in self._STATE_KEYS}
        state["goal_obs"] = self._goal_obs.cpu().clone() if self._egocentric else None
        state["rover"] = self._dyn.get_state().cpu().clone()
        fog = cov.fog.cpu().numpy()  # 2 unseen floor, 1 unseen stairwell, 0 seen: two bit planes
        state["fog"] = torch.from_numpy(np.packbits(fog > 0, axis=None))
        state["fog_floor"] = torch.from_numpy(np.packbits(fog == 2, axis=None))
        state["revealed_cells"] = cov.revealed_cells.cpu().clone()
        state["last"] = {k: v.cpu().clone() for k, v in self._last.items()}
        state["plans"] = [p.to_dict() for p in self._plans]
        used = set(self._last["version"].cpu().tolist())
        state["plan_history"] = {v: [p.to_dict() for p in ps] for v, ps in self._plan_history.items() if v in used}
        state["scalars"] = dict(schedule=self._schedule, resets=self._resets, max_traj_len=self._max_traj_len,
                                plan_version=self._plan_version, max_episode_steps=self.max_episode_steps)
        return state

    def set_state_dict(self, state: dict) -> None:
        """Restore a :meth:`get_state_dict` of an env with the same task, N and options."""
        name = type(self).__name__
        if not isinstance(state, dict):
            raise ValueError(f"{name}.set_state_dict: state must be a dict from get_state_dict(), got {type(state).__name__}")
        want = ("plans", *self._STATE_KEYS, "rover", "fog", "fog_floor", "revealed_cells", "last", "scalars",
                "plan_history", *(("goal_obs",) if self._egocentric else ()))
        missing = [k for k in want if k not in state]
        if missing:
            raise ValueError(f"{name}.set_state_dict: state lacks {missing} (not a get_state_dict() of this env)")
        for k in self._STATE_KEYS:  # per-env tensors: this env's shapes (the trajectory buffer's length may differ)
            have, got = tuple(getattr(self, k).shape), tuple(torch.as_tensor(state[k]).shape)
            if (got[:1] + got[2:] != have[:1] + have[2:]) if k == "_traj" else got != have:
                raise ValueError(f"{name}.set_state_dict: state[{k!r}] has shape {got}, expected {have}")
        plans = [FloorPlan.from_dict(d) for d in state["plans"]]
        if len(plans) != self.num_envs:
            raise ValueError(f"state holds {len(plans)} envs; this env has num_envs={self.num_envs}")
        if [p.to_dict() for p in self._plans] != state["plans"]:
            self._set_plans(plans)
        dev, cov = self.device, self._coverage
        for k in self._STATE_KEYS:
            setattr(self, k, state[k].to(dev).clone())
        if self._egocentric:
            self._goal_obs = state["goal_obs"].to(dev).clone()
        self._dyn.set_state(state["rover"].to(dev))
        shape = tuple(cov.fog.shape)
        size = int(np.prod(shape))
        seen_not = np.unpackbits(state["fog"].numpy(), count=size).reshape(shape).astype(bool)
        floor = np.unpackbits(state["fog_floor"].numpy(), count=size).reshape(shape).astype(bool)
        fog = np.where(floor, 2, np.where(seen_not, 1, 0)).astype(np.uint8)
        cov.fog.copy_(torch.from_numpy(fog).to(dev))
        cov.revealed_cells = state["revealed_cells"].to(dev).clone()
        self._last = {k: v.to(dev).clone() for k, v in state["last"].items()}
        sc = state["scalars"]
        self._schedule = None if sc["schedule"] is None else tuple(sc["schedule"])
        self._resets, self._max_traj_len = int(sc["resets"]), int(sc["max_traj_len"])
        self._plan_version = int(sc["plan_version"])
        self._plan_history = {int(v): [FloorPlan.from_dict(d) for d in ps] for v, ps in state["plan_history"].items()}
        self._plan_history[self._plan_version] = self._plans
        self.set_max_episode_steps(int(sc["max_episode_steps"]))

    def set_max_episode_steps(self, steps: int) -> None:
        """The time limit (control steps) at which ``step`` truncates an env (``gym.make(max_episode_steps=)``)."""
        if isinstance(steps, bool) or int(steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {steps!r}")
        self.max_episode_steps = int(steps)
        while self.auto_reset and self._traj.shape[1] < self.max_episode_steps + 1:
            self._grow_trajectories()

    # ------------------------------------------------------------------ views
    def _record_task_id(self) -> str:
        return self.UID

    @property
    def elapsed_steps(self) -> torch.Tensor:
        """(N,) int64 control steps of every env's running episode."""
        return self._elapsed

    @property
    def episode_counters(self) -> torch.Tensor:
        """(N,) int64 index of the episode each env plays (since the last seeded reset)."""
        return self._ep_count

    @property
    def episode_seeds(self) -> torch.Tensor:
        """(N,) int64 seed of the episode each env plays."""
        return self._ep_seed

    @property
    def plans(self) -> list[FloorPlan]:
        return list(self._plans)

    @property
    def coverage_map(self) -> TorchCoverage:
        """The live fog-of-war maps of the N envs (the torch path on the env device)."""
        return self._coverage

    @property
    def goal(self) -> torch.Tensor:
        return self._goal

    @property
    def rover(self):
        """The rover's motion model (:class:`cvm_bench.sim.rover_dynamics.RoverDynamics`)."""
        return self._dyn

    def render(self):
        raise NotImplementedError("the torch simulator does not render; draw coverage maps from the episode records")

    def close(self) -> None:
        pass
