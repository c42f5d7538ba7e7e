"""Shared scene of the manipulation tasks: a table, two Panda arms facing each other, a pepper, clutter.

``BimanualPepperEnv`` builds the scene, randomises episodes (batched: ``_initialize_episode(env_idx)``
writes only rows ``env_idx``), validates actions and provides the observations and sub-conditions
the three tasks share. The tasks (grasp.py, handover.py, targeted_handover.py) add their success
condition and staged dense reward.

World frame: table top at z = 0, the left arm's base at y = -ROBOT_Y (facing +y), the right arm's
base at y = +ROBOT_Y (facing -y). The pepper spawns on the left half of the table.

Object shapes (pepper variant, distractor variants) are drawn per sub-scene from the episode seed
when the scene is (re)configured: the first reset, ``reset(options={"reconfigure": True})``, or every
``reconfiguration_freq`` resets. Each episode then draws positions, yaw, robot joint noise, how many
distractors are on the table and which of the sub-scene's ``MAX_DISTRACTORS`` pool they are; unused
distractors are parked on the floor far from the table.

Observations (``obs_mode``), following ManiSkill's convention that only ``state``-named modes are
privileged:

- ``"rgb"`` (the paper's protocol: multi-view RGB + proprio): ``sensor_data`` holds three
  ``camera_size`` x ``camera_size`` uint8 RGB images (``top_camera`` high above the table's near edge,
  ``panda_wristcam-0-hand_camera`` and ``panda_wristcam-1-hand_camera`` on the wrists) with their
  ``sensor_param`` (intrinsics/extrinsics); ``agent`` holds each arm's ``qpos`` (9: 7 joints + 2
  gripper fingers) and ``qvel`` (``proprio="qpos"``: ``qpos`` alone, the paper's proprio); ``extra`` holds
  only ``left_tcp_pose``/``right_tcp_pose`` (forward kinematics of ``qpos``). ``"depth"``, ``"rgbd"``,
  ``"rgb+depth"`` add/replace the images with depth. No pose of the pepper or the distractors, nor which
  object is the target, is in any of them.
- ``"state"``/``"state_dict"`` (privileged ground truth): as above without images, plus
  ``extra.object_poses`` (pepper and distractors in a per-episode random order), ``object_present``,
  ``target_onehot`` and the TCP-to-pepper vectors. ``state_objects="target"`` keeps the pepper's pose alone
  (a scene without distractors' layout: CVM-TargetedHandover-v1's 144-d state becomes Handover's 65-d one).

Camera size: ``camera_size=128`` by default; the paper's manipulation runs use 224 (``camera_size=224``).
On a CPU the cost is the number of cameras, not their size (lavapipe, `benchmarks/task_speed.py --groups
cameras`: 2.7 steps/s with three 128x128 cameras, 2.9 at 32x32, 20 with the top camera alone):
``robot_uids=("panda", "panda")`` drops the wrist cameras (same arms, same proprio and state);
``("panda_wristcam", "panda")`` keeps the left (grasping) hand's.

Actions (``control_mode``): a Dict with one ``Box(-1, 1, (8,))`` per arm (7 joints + gripper). The
suites use ``"pd_joint_pos"`` (absolute joint position targets, 2 x 8 = 16-d over both arms: the
paper's "absolute joint position" action space; the paper's 6-DoF ALOHA arms make it 14-d there);
ManiSkill's Panda default ``"pd_joint_delta_pos"`` and ``"pd_ee_delta_pose"`` are available too. Wrap
the env in ``mani_skill.utils.wrappers.FlattenActionSpaceWrapper`` for one flat array. Every action is
checked by :func:`cvm_bench.tasks.common.check_action` (ValueError on a wrong shape, NaN or inf).
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.agents.multi_agent import MultiAgent
from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.link import Link
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import GPUMemoryConfig, SimConfig

from cvm_bench.metrics import SUCCESS_METRICS
from cvm_bench.tasks.common import (
    ARM_BASE_Y,
    arm_base_poses,
    check_action,
    check_reconfiguration,
    check_robot_uids,
    render_material,
)
from cvm_bench.tasks.env_api import check_reset_args, check_state_dict
from cvm_bench.tasks.objects import ObjectAsset, distractor_asset, pepper_asset

_BASE_ENV_KWARGS = frozenset(inspect.signature(BaseEnv.__init__).parameters) - {"self"}


def _one_of(name: str, value, valid) -> str:
    """``value`` if it is one of ``valid`` (a tuple, or a dict's keys), else a ValueError naming both."""
    if value not in valid:
        raise ValueError(f"{name} must be one of {list(valid)}, got {value!r}")
    return value


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """(B,) yaw angles -> (B, 4) wxyz quaternions about +z (same device)."""
    q = torch.zeros((len(yaw), 4), device=yaw.device)
    q[:, 0] = torch.cos(yaw / 2)
    q[:, 3] = torch.sin(yaw / 2)
    return q


def contact_pairs(fingers: list, actors: list, num_envs: int) -> list[tuple[Any, Any]]:
    """(finger body, actor body) pairs, one per finger, sub-scene and actor, ordered [finger][sub-scene][actor].

    ``fingers`` and ``actors`` are ManiSkill structs (``Link``/``Actor``: ``_bodies`` with their sub-scene
    in ``_scene_idxs``), each with exactly one body in every sub-scene 0..num_envs-1; the two bodies of a
    pair are those of the same sub-scene. This is the pair list of ``px.gpu_create_contact_pair_impulse_query``
    (as ManiSkill's ``scene.get_pairwise_contact_impulses``: the finger first, so an impulse is the one on
    the finger), whose ``cuda_impulses`` (len(pairs), 3) then reshape to (len(fingers), num_envs,
    len(actors), 3).
    """

    def by_scene(struct) -> list:
        idxs = [int(i) for i in struct._scene_idxs.tolist()]
        if sorted(idxs) != list(range(num_envs)) or len(idxs) != len(struct._bodies):
            raise ValueError(
                f"{struct.name!r}: needs one body in each of the {num_envs} sub-scenes, has sub-scenes {idxs}"
            )
        out = [None] * num_envs
        for i, body in zip(idxs, struct._bodies):
            out[i] = body
        return out

    finger_bodies = [by_scene(f) for f in fingers]
    actor_bodies = [by_scene(a) for a in actors]
    return [(fb[n], ab[n]) for fb in finger_bodies for n in range(num_envs) for ab in actor_bodies]


def grasp_from_forces(
    forces: torch.Tensor, finger_dirs: torch.Tensor, min_force: float = 0.5, max_angle_deg: float = 85.0
) -> torch.Tensor:
    """Panda.is_grasping's criterion for two grippers, batched: (2, N, A) bool, [left, right].

    forces (4, N, A, 3): the contact force (N) on each finger [left 1, left 2, right 1, right 2] from each
    of A objects in each of N sub-scenes; finger_dirs (4, N, 3): each finger's opening direction (world).
    A finger pushes on an object when the force is >= min_force and within max_angle_deg of that direction;
    a gripper grasps it when both its fingers do. Pure torch on the tensors' device (no host sync).
    """
    if forces.ndim != 4 or forces.shape[0] != 4 or forces.shape[3] != 3:
        raise ValueError(f"forces must be (4, N, A, 3), got {tuple(forces.shape)}")
    if tuple(finger_dirs.shape) != (4, forces.shape[1], 3):
        raise ValueError(f"finger_dirs must be (4, {forces.shape[1]}, 3), got {tuple(finger_dirs.shape)}")
    norm = torch.linalg.norm(forces, dim=3)  # (4, N, A)
    cos = (forces * finger_dirs[:, :, None, :]).sum(3) / (
        norm * torch.linalg.norm(finger_dirs, dim=2)[:, :, None]
    ).clamp(min=1e-9)
    angle = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    ok = (norm >= min_force) & (angle <= max_angle_deg)  # (4, N, A)
    return torch.stack([ok[0] & ok[1], ok[2] & ok[3]])


PARK_ROW_X0, PARK_ROW_DX, PARK_ROW_Y = -1.0, 0.3, 2.5
"""The parking row on the floor, far behind the right arm: distractor slot s at (X0 + s DX, Y), the pepper (slot -1)
before it. Unused distractors wait there; every object is built there (the GPU sim initialises before the first
episode places them)."""


def parked_xy(slot: int) -> tuple[float, float]:
    """(x, y) of parking place ``slot`` (the pepper: -1) in a sub-scene's frame, 0.3 m apart: more than any two
    objects' radii (a pepper reaches 0.10 m from its centre, a distractor 0.04 m; a test measures every variant)."""
    return PARK_ROW_X0 + PARK_ROW_DX * slot, PARK_ROW_Y


class BimanualPepperEnv(BaseEnv):
    """Base class of CVM-Grasp-v1, CVM-Handover-v1 and CVM-TargetedHandover-v1 (not registered itself).

    Keyword arguments (beyond ManiSkill's ``BaseEnv`` ones):
        robot_init_qpos_noise: std (rad) of the Gaussian noise on both arms' initial joint positions.
        num_distractors: int or (min, max) inclusive range of distractors on the table per episode,
            0 <= min <= max <= MAX_DISTRACTORS.
        camera_size: width = height in pixels of every camera (top-down + two wrist cameras); 128 by
            default, 224 in the paper's manipulation protocol.
        robot_uids: ``("panda_wristcam", "panda_wristcam")`` (the default: top + two wrist cameras) or
            ``("panda", "panda")`` (the same arms without wrist cameras: the top camera alone, the CPU
            camera option, about 7x the steps/s of three cameras on lavapipe) or ``("panda_wristcam", "panda")``
            (the top camera and the left hand's: the grasping hand's view, at about a third of the top camera's
            steps/s); a list is accepted; anything else is a ValueError.
        camera_view: where the top camera looks from (``CAMERA_VIEWS``): ``"table"`` (the default: high above the
            table's near edge, the whole table in view) or ``"close"`` (nearer and narrower, over where the task's
            hands work: Grasp's pick-up area; the handovers' pick-up area and hand-over point), so the pepper
            covers several times the pixels; the same scene, state and rewards either way.
        state_objects: which objects the ``state`` observations describe: ``"all"`` (the default: the pepper
            and every distractor slot, in a per-episode random order behind a one-hot, plus the target's own
            pose where there are distractors) or ``"target"`` (the pepper alone: the layout of a scene without
            distractors, CVM-Handover-v1's layout; the scripted solvers never read the distractors,
            so their demos are a function of this state). Privileged either way; no effect on images.
        proprio: what each arm's proprioception holds (the ``agent`` observations, in every obs mode):
            ``"qpos+qvel"`` (the default, ManiSkill's: joint positions and velocities) or ``"qpos"`` (joint positions
            alone, as the paper's ALOHA proprio vector; the TCP poses stay in ``extra``). With velocities an image
            policy can read where the arm is heading off them instead of off the pixels.
    """

    STATE_OBJECTS = ("all", "target")
    PROPRIO = ("qpos+qvel", "qpos")
    CAMERA_VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
        # (eye, target, vertical fov in rad) of the top camera. "table": high above the near edge, looking down at the
        # shared workspace (as ALOHA's high camera); straight down from above the centre, the left hand at rest hid
        # the pepper in many episodes.
        "table": ((0.6, 0.0, 0.8), (-0.05, 0.0, 0.0), 0.9),
        "close": ((0.4, -0.06, 0.55), (-0.06, -0.08, 0.06), 0.8),  # pick-up area and hand-over point
    }
    SUPPORTED_ROBOTS = [("panda_wristcam", "panda_wristcam"), ("panda", "panda"), ("panda_wristcam", "panda")]
    agent: MultiAgent[tuple[PandaWristCam, PandaWristCam]]

    ROBOT_Y = ARM_BASE_Y
    """Distance (m) of each arm's base from the table centre line y = 0 (``common.ARM_BASE_Y``)."""
    LIFT_HEIGHT = 0.10
    """The pepper counts as lifted when raised this much (m) above its resting height."""
    MAX_DISTRACTORS = 8
    """Size of each sub-scene's distractor pool (actors built at load time)."""
    PEPPER_VARIANTS = 256
    DISTRACTOR_VARIANTS = 1024
    PEPPER_XY_LOW = (-0.08, -0.32)
    PEPPER_XY_HIGH = (0.08, -0.18)
    HANDOVER_POINT = (0.0, 0.0, 0.25)
    """Where the scripted solver passes the pepper over (the dense rewards of the handovers use it)."""
    REST_QPOS = (0.0, np.pi / 8, 0.0, -np.pi * 5 / 8, 0.0, np.pi * 3 / 4, np.pi / 4, 0.04, 0.04)
    DEFAULT_NUM_DISTRACTORS: tuple[int, int] = (0, 0)
    MAX_DENSE_REWARD: float = 1.0
    EPISODE_METRICS = SUCCESS_METRICS
    """The episode metrics (``cvm_bench.metrics``): success at some step, and at the last step."""

    def __init__(
        self,
        *args,
        robot_uids=("panda_wristcam", "panda_wristcam"),
        robot_init_qpos_noise: float = 0.02,
        num_distractors: int | tuple[int, int] | list[int] | None = None,
        camera_size: int = 128,
        camera_view: str = "table",
        state_objects: str = "all",
        proprio: str = "qpos+qvel",
        **kwargs,
    ):
        unknown = sorted(set(kwargs) - _BASE_ENV_KWARGS)
        if unknown:
            own = set(inspect.signature(BimanualPepperEnv.__init__).parameters) - {"self", "args", "kwargs"}
            valid = sorted(_BASE_ENV_KWARGS | own)
            raise TypeError(f"{type(self).__name__}: unknown keyword argument(s) {unknown}; valid: {valid}")
        if not isinstance(robot_init_qpos_noise, (int, float)) or not 0 <= robot_init_qpos_noise <= 0.5:
            raise ValueError(
                f"robot_init_qpos_noise must be a number in [0, 0.5], got {robot_init_qpos_noise!r}"
            )
        robot_uids = check_robot_uids(type(self).__name__, robot_uids, self.SUPPORTED_ROBOTS)
        check_reconfiguration(type(self).__name__, kwargs.get("num_envs", 1), kwargs.get("reconfiguration_freq"))
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.num_distractors_range = self._parse_num_distractors(num_distractors)
        if isinstance(camera_size, bool) or not isinstance(camera_size, int) or not 16 <= camera_size <= 1024:
            raise ValueError(f"camera_size must be an int in [16, 1024], got {camera_size!r}")
        self.camera_size = camera_size
        self.camera_view = _one_of("camera_view", camera_view, self.CAMERA_VIEWS)
        self.state_objects = _one_of("state_objects", state_objects, self.STATE_OBJECTS)
        self.proprio = _one_of("proprio", proprio, self.PROPRIO)
        # width/height given without a camera name apply to every camera, the agents' wrist cameras too.
        sensor_configs = dict(kwargs.pop("sensor_configs", None) or {})
        sensor_configs.setdefault("width", camera_size)
        sensor_configs.setdefault("height", camera_size)
        super().__init__(*args, robot_uids=robot_uids, sensor_configs=sensor_configs, **kwargs)

    def _parse_num_distractors(self, value) -> tuple[int, int]:
        if value is None:
            return tuple(self.DEFAULT_NUM_DISTRACTORS)
        lo_hi = (
            (value, value) if isinstance(value, (int, np.integer)) and not isinstance(value, bool) else value
        )
        ok = (
            isinstance(lo_hi, (tuple, list))
            and len(lo_hi) == 2
            and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in lo_hi)
            and 0 <= lo_hi[0] <= lo_hi[1] <= self.MAX_DISTRACTORS
        )
        if not ok:
            raise ValueError(
                f"num_distractors must be an int or a (min, max) pair with 0 <= min <= max <= "
                f"{self.MAX_DISTRACTORS}, got {value!r}"
            )
        return int(lo_hi[0]), int(lo_hi[1])

    # ------------------------------------------------------------------ scene
    @property
    def _default_sim_config(self):
        return SimConfig(
            gpu_memory_config=GPUMemoryConfig(
                found_lost_pairs_capacity=2**25, max_rigid_patch_count=2**19, max_rigid_contact_count=2**21
            )
        )

    @property
    def _default_sensor_configs(self):
        eye, target, fov = self.CAMERA_VIEWS[self.camera_view]
        pose = sapien_utils.look_at(eye=list(eye), target=list(target))
        return [CameraConfig("top_camera", pose, self.camera_size, self.camera_size, fov, 0.01, 10)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.75, 0.0, 0.55], [0.0, 0.0, 0.12])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, list(arm_base_poses()))

    def reset(self, seed=None, options=None):
        check_reset_args(type(self).__name__, self.num_envs, seed, options)
        return super().reset(seed=seed, options=options)

    def _velocity_cleared(self) -> list:
        """What a reset zeroes the velocities of: the merged (all-env) objects and the two arms, a count that does
        not grow with N (ManiSkill's own loop goes over every per-env actor: 2 masked writes, i.e. host syncs on
        the GPU sim, per object per env)."""
        return [self.pepper, *self.distractors, *self.scene.articulations.values()]

    def _clear_sim_state(self):
        """ManiSkill's, through the merged actors and the articulations only (see ``_velocity_cleared``)."""
        n = self.num_envs
        zeros3 = torch.zeros((n, 3), device=self.device)
        for obj in self._velocity_cleared():
            if isinstance(obj, Actor):
                obj.set_linear_velocity(zeros3)
                obj.set_angular_velocity(zeros3)
            else:
                obj.set_qvel(torch.zeros((n, obj.max_dof), device=self.device))
                obj.set_root_linear_velocity(zeros3)
                obj.set_root_angular_velocity(zeros3)
        if self.gpu_sim_enabled:
            self.scene._gpu_apply_all()
            self.scene._gpu_fetch_all()

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        """ManiSkill's, after checking that ``state`` has ``get_state_dict()``'s keys and shapes (a named error)."""
        check_state_dict(type(self).__name__, self.get_state_dict(), state,
                         None if env_idx is None else len(torch.as_tensor(env_idx).reshape(-1)))
        super().set_state_dict(state, env_idx)

    @property
    def left_agent(self) -> PandaWristCam:
        return self.agent.agents[0]

    @property
    def right_agent(self) -> PandaWristCam:
        return self.agent.agents[1]

    def _build_object(self, asset: ObjectAsset, scene_idx: int, name: str, density: float, slot: int) -> Actor:
        """One sub-scene's object, built at its place in the parking row on the floor (``parked_xy(slot)``; the
        pepper is slot -1): no two objects, and no object and arm or table, overlap when the GPU sim initialises,
        before the first episode places them."""
        builder = self.scene.create_actor_builder()
        material = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        for f in asset.collision_files:
            builder.add_convex_collision_from_file(f, material=material, density=density)
        for f, rgba in asset.visual:
            builder.add_visual_from_file(f, material=render_material(self._materials, rgba))
        builder.set_scene_idxs([scene_idx])
        x, y = parked_xy(slot)
        builder.initial_pose = sapien.Pose(p=[x, y, asset.rest_z - self.table_scene.table_height])
        actor = builder.build(name=f"{name}-{scene_idx}")
        self.remove_from_state_dict_registry(actor)
        return actor

    def _load_scene(self, options: dict):
        self._grasp_queries: dict = {}  # a new scene: the old GPU contact queries are stale (see _grasp_query)
        self._grasp_query_builds = getattr(self, "_grasp_query_builds", 0)
        self._materials: dict = {}  # one RenderMaterial per colour for this build (tasks.common.render_material)
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        n = self.num_envs
        pepper_variants = np.asarray(self._batched_episode_rng.randint(0, self.PEPPER_VARIANTS)).reshape(n)
        self.pepper_assets = [pepper_asset(int(v)) for v in pepper_variants]
        self.pepper = Actor.merge(
            [self._build_object(a, i, "pepper", density=400.0, slot=-1) for i, a in enumerate(self.pepper_assets)],
            name="pepper",
        )
        self.add_to_state_dict_registry(self.pepper)
        self.distractors: list[Actor] = []
        self.distractor_assets: list[list[ObjectAsset]] = []  # [slot][env]
        num_slots = self.MAX_DISTRACTORS if self.num_distractors_range[1] > 0 else 0
        if num_slots:
            variants = np.asarray(
                self._batched_episode_rng.randint(0, self.DISTRACTOR_VARIANTS, size=(num_slots,))
            ).reshape(n, num_slots)
            for s in range(num_slots):
                assets = [distractor_asset(int(variants[i, s])) for i in range(n)]
                self.distractor_assets.append(assets)
                actor = Actor.merge(
                    [self._build_object(a, i, f"distractor{s}", density=300.0, slot=s) for i, a in enumerate(assets)],
                    name=f"distractor{s}",
                )
                self.add_to_state_dict_registry(actor)
                self.distractors.append(actor)

    def _after_reconfigure(self, options: dict):
        with torch.device(self.device):
            self.pepper_rest_z = torch.tensor([a.rest_z for a in self.pepper_assets], dtype=torch.float32)
            self.pepper_half_length = torch.tensor(
                [a.meta["length"] / 2 for a in self.pepper_assets], dtype=torch.float32
            )
            d = len(self.distractors)
            self.distractor_rest_z = (
                torch.tensor(
                    [[a.rest_z for a in slot] for slot in self.distractor_assets], dtype=torch.float32
                )
                .reshape(d, self.num_envs)
                .T.contiguous()
            )  # (N, D)
            self.distractor_radius = (
                torch.tensor(
                    [[a.radius_xy for a in slot] for slot in self.distractor_assets], dtype=torch.float32
                )
                .reshape(d, self.num_envs)
                .T.contiguous()
            )  # (N, D)
            self.distractor_active = torch.zeros((self.num_envs, d), dtype=torch.bool)
            self.object_order = torch.arange(1 + d).repeat(self.num_envs, 1)  # (N, 1+D), see _get_obs_extra
            self.handover_point = torch.tensor(self.HANDOVER_POINT, dtype=torch.float32)
        if self.gpu_sim_enabled:  # the GPU is set up now: build the grasp flags' contact query once
            self._grasp_query(self._contact_actors())

    # ---------------------------------------------------------------- episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)  # table pose (and a robot pose we overwrite below)
            rest = torch.tensor(self.REST_QPOS, dtype=torch.float32)
            for agent, base in zip((self.left_agent, self.right_agent), arm_base_poses()):
                qpos = rest + torch.randn((b, len(rest))) * self.robot_init_qpos_noise
                qpos[:, -2:] = 0.04
                agent.reset(qpos)
                agent.robot.set_pose(base)

            low, high = torch.tensor(self.PEPPER_XY_LOW), torch.tensor(self.PEPPER_XY_HIGH)
            xyz = torch.zeros((b, 3))
            xyz[:, :2] = low + torch.rand((b, 2)) * (high - low)
            xyz[:, 2] = self.pepper_rest_z[env_idx]
            yaw = (torch.rand(b) * 2 - 1) * np.pi
            self.pepper.set_pose(Pose.create_from_pq(p=xyz, q=_yaw_quat(yaw)))
            d = len(self.distractors)
            if d:
                self._place_distractors(env_idx, xyz, yaw)
            order = torch.argsort(torch.rand((b, 1 + d)), dim=1)
            self.object_order[env_idx] = order

    def _place_distractors(self, env_idx: torch.Tensor, pepper_xyz: torch.Tensor, pepper_yaw: torch.Tensor):
        """Pile distractors around the pepper (rows ``env_idx``); pepper_xyz (B, 3), pepper_yaw (B,).

        k ~ U{min..max} distractors per env, a random subset of the pool, spread over k angular sectors
        around the pepper. Their gap to the pepper's outline is 3.5-5 cm beside the body, where the
        gripper fingers come down, and 0.5-3 cm off its ends. With probability 1/2 (when k >= 1) the
        first one instead rests partly over the stem end of the pepper.
        """
        b, d = len(env_idx), len(self.distractors)
        lo, hi = self.num_distractors_range
        k = torch.randint(lo, hi + 1, (b,))
        rank = torch.argsort(torch.argsort(torch.rand((b, d)), dim=1), dim=1)  # (B, D) random ranks
        active = rank < k[:, None]
        self.distractor_active[env_idx] = active
        radius = self.distractor_radius[env_idx]  # (B, D)
        rest_z = self.distractor_rest_z[env_idx]
        sector = 2 * np.pi / k.clamp(min=1).float()
        theta = torch.rand((b, 1)) * 2 * np.pi + rank.float() * sector[:, None]
        theta = theta + (torch.rand((b, d)) - 0.5) * 0.5 * sector[:, None]  # angle in the pepper frame
        half_len = self.pepper_half_length[env_idx][:, None] + 0.02  # stem included
        half_wid = self.pepper_rest_z[env_idx][:, None] + 0.005
        # distance from the pepper centre to its outline (ellipse) in direction theta
        outline = (
            half_len
            * half_wid
            / torch.sqrt((half_wid * torch.cos(theta)) ** 2 + (half_len * torch.sin(theta)) ** 2)
        )
        side = torch.sin(theta).abs()  # 1 beside the body, 0 off the ends
        gap = side * (0.035 + 0.015 * torch.rand((b, d))) + (1 - side) * (0.005 + 0.025 * torch.rand((b, d)))
        dist = outline + radius + gap
        world = theta + pepper_yaw[:, None]
        xyz = torch.zeros((b, d, 3))
        xyz[..., 0] = pepper_xyz[:, None, 0] + dist * torch.cos(world)
        xyz[..., 1] = pepper_xyz[:, None, 1] + dist * torch.sin(world)
        xyz[..., 2] = rest_z
        # one distractor partly over the stem end: centred just beyond the body's end, resting on it
        over = (rank == 0) & active & (torch.rand((b, 1)) < 0.5)
        end = -(self.pepper_half_length[env_idx] + 0.01)
        over_xy = pepper_xyz[:, :2] + end[:, None] * torch.stack(
            [torch.cos(pepper_yaw), torch.sin(pepper_yaw)], 1
        )
        xyz[..., :2] = torch.where(over[..., None], over_xy[:, None, :], xyz[..., :2])
        xyz[..., 2] = torch.where(
            over, 2 * self.pepper_rest_z[env_idx][:, None] + rest_z + 0.003, xyz[..., 2]
        )
        # inactive ones: parked on the floor, in a row far behind the right arm
        slot = torch.arange(d).float()  # parked_xy(slot), in float32
        parked = (
            torch.stack([PARK_ROW_DX * slot + PARK_ROW_X0, torch.full_like(slot, PARK_ROW_Y), torch.zeros_like(slot)],
                        dim=1)
            .expand(b, d, 3)
            .clone()
        )
        parked[..., 2] = rest_z - self.table_scene.table_height
        xyz = torch.where(active[..., None], xyz, parked)
        yaw = (torch.rand((b, d)) * 2 - 1) * np.pi
        for s, actor in enumerate(self.distractors):  # loop over pool slots (actors), batched over envs
            actor.set_pose(Pose.create_from_pq(p=xyz[:, s], q=_yaw_quat(yaw[:, s])))

    # ---------------------------------------------------------------- actions
    def _step_action(self, action):
        check_action(self, action)  # the hook both task families share (cvm_bench.tasks.common)
        return super()._step_action(action)

    # ----------------------------------------------------------- observations
    def _object_poses(self) -> torch.Tensor:
        """(N, 1+D, 7) raw poses of [pepper, distractor 0..D-1] on the env device."""
        return torch.stack([self.pepper.pose.raw_pose] + [d.pose.raw_pose for d in self.distractors], dim=1)

    def _get_obs_agent(self):
        obs = super()._get_obs_agent()  # {agent uid: {qpos, qvel}}
        if self.proprio == "qpos":
            obs = {uid: {k: v for k, v in arm.items() if k != "qvel"} for uid, arm in obs.items()}
        return obs

    def _get_obs_extra(self, info: dict):
        left_tcp, right_tcp = self.left_agent.tcp.pose, self.right_agent.tcp.pose
        obs = dict(left_tcp_pose=left_tcp.raw_pose, right_tcp_pose=right_tcp.raw_pose)
        if "state" in self.obs_mode:
            n = self.num_envs
            if self.state_objects == "target":  # the pepper alone: a scene without distractors' layout
                ones = torch.ones((n, 1), device=self.device)
                poses, present, onehot = self.pepper.pose.raw_pose, ones, ones
            else:  # objects in a per-episode random order, so the target's identity is carried by the one-hot
                m, order = 1 + len(self.distractors), self.object_order
                poses = torch.gather(self._object_poses(), 1, order[..., None].expand(n, m, 7)).reshape(n, m * 7)
                present = torch.cat(
                    [torch.ones((n, 1), dtype=torch.bool, device=self.device), self.distractor_active], 1
                )
                present, onehot = torch.gather(present, 1, order).float(), (order == 0).float()
            obs.update(
                object_poses=poses,
                object_present=present,
                target_onehot=onehot,
                left_tcp_to_target=self.pepper.pose.p - left_tcp.p,
                right_tcp_to_target=self.pepper.pose.p - right_tcp.p,
            )
            if self.distractors and self.state_objects == "all":  # the target's pose itself, as ManiSkill's states give the task's object (its
                # orientation is otherwise only in the shuffled object_poses, behind the one-hot)
                obs["target_pose"] = self.pepper.pose.raw_pose
        return obs

    # ------------------------------------------------------------- evaluation
    def _common_conditions(self) -> dict[str, torch.Tensor]:
        """Sub-conditions shared by the tasks, each (N,) on the env device."""
        grasped = self._grasp_flags([self.pepper] + self.distractors)  # (2, N, 1+D): [left, right]
        is_grasped_left, is_grasped_right = grasped[0, :, 0], grasped[1, :, 0]
        height = self.pepper.pose.p[:, 2] - self.pepper_rest_z
        out = dict(
            is_grasped_left=is_grasped_left,
            is_grasped_right=is_grasped_right,
            lifted=height >= self.LIFT_HEIGHT,
            pepper_height=height,
        )
        if self.distractors:
            out["grasped_distractor"] = grasped[:, :, 1:].any(dim=2).any(dim=0)
        return out

    GRASP_MIN_FORCE = 0.5
    GRASP_MAX_ANGLE_DEG = 85.0

    def _grasp_fingers(self) -> list[Link]:
        """The four finger links, [left finger1, left finger2, right finger1, right finger2] (the rows of
        ``_grasp_from_forces``'s forces)."""
        return [link for a in (self.left_agent, self.right_agent) for link in (a.finger1_link, a.finger2_link)]

    def _grasp_from_forces(self, forces: torch.Tensor, finger_dirs: torch.Tensor) -> torch.Tensor:
        """``grasp_from_forces`` with this env's thresholds (the criterion of both sim backends)."""
        return grasp_from_forces(forces, finger_dirs, self.GRASP_MIN_FORCE, self.GRASP_MAX_ANGLE_DEG)

    def _contact_pairs(self, actors: list[Actor] | None = None) -> list[tuple[Any, Any]]:
        """(finger body, actor body) pairs of the GPU contact query (``contact_pairs``); actors default to
        [pepper, distractor 0..D-1]."""
        actors = self._contact_actors() if actors is None else actors
        return contact_pairs(self._grasp_fingers(), actors, self.num_envs)

    def _contact_actors(self) -> list[Actor]:
        return [self.pepper, *self.distractors]

    def _grasp_query(self, actors: list[Actor]):
        """The GPU contact-pair impulse query of all (finger, actor, sub-scene) pairs, built once per scene.

        Cached by the identity of the finger links and actors (the structs that own the bodies; the entry keeps
        them alive, so an id is not reused while cached), not by their names: both Pandas' finger links are
        named alike, which makes ``scene.get_pairwise_contact_forces``'s name-keyed cache rebuild its query
        every time the other arm asks. ``_load_scene`` empties the cache at every reconfiguration (a new
        scene, new bodies); ``_after_reconfigure`` builds the query of [pepper, distractors] right away.
        """
        fingers = self._grasp_fingers()
        key = tuple(id(s) for s in (*fingers, *actors))
        entry = self._grasp_queries.get(key)
        if entry is None:
            pairs = contact_pairs(fingers, actors, self.num_envs)
            entry = ((*fingers, *actors), self.scene.px.gpu_create_contact_pair_impulse_query(pairs))
            self._grasp_queries[key] = entry
            self._grasp_query_builds += 1
        return entry[1]

    def _gpu_grasp_forces(self, actors: list[Actor]) -> torch.Tensor:
        """(4, N, A, 3) contact forces of the fingers on ``actors`` from one GPU query (no host sync)."""
        query = self._grasp_query(actors)
        self.scene.px.gpu_query_contact_pair_impulses(query)
        impulses = query.cuda_impulses.torch()  # (4 * N * A, 3) in contact_pairs' order; divided below (a copy)
        return impulses.reshape(4, self.num_envs, len(actors), 3) / self.scene.px.timestep

    def _grasp_flags(self, actors: list[Actor]) -> torch.Tensor:
        """(2, N, len(actors)) bool on the env device: does the [left, right] gripper grasp each actor?

        Same criterion as ManiSkill's ``Panda.is_grasping`` (both fingers push on the object with
        >= 0.5 N, within 85 deg of the finger's closing direction), computed by ``_grasp_from_forces`` on
        both backends. On the GPU sim the forces of every (finger, actor, sub-scene) pair come from one
        contact-pair impulse query per step (``_grasp_query``; a subset of [pepper, distractors] reads
        that query's columns). On the CPU sim one pass over the contact list serves all fingers and
        objects (``is_grasping`` fetches the whole contact list twice per call, which dominated the step
        time with clutter).
        """
        fingers = self._grasp_fingers()
        # opening direction of each finger: +y of finger 1, -y of finger 2 (link frames)
        dirs = torch.stack(
            [
                sign * link.pose.to_transformation_matrix()[..., :3, 1]
                for link, sign in zip(fingers, (1.0, -1.0, 1.0, -1.0))
            ]
        )  # (4, N, 3)
        if self.gpu_sim_enabled:
            full = self._contact_actors()
            cols = [next((j for j, o in enumerate(full) if o is a), None) for a in actors]
            if None in cols:  # not all among the env's objects: a query of their own
                return self._grasp_from_forces(self._gpu_grasp_forces(actors), dirs)
            forces = self._gpu_grasp_forces(full)
            if cols != list(range(len(full))):
                forces = forces[:, :, cols]
            return self._grasp_from_forces(forces, dirs)
        finger_idx = {link._bodies[0].entity: i for i, link in enumerate(fingers)}
        actor_idx = {o._bodies[0].entity: j for j, o in enumerate(actors)}
        impulse = np.zeros((len(fingers), len(actors), 3))
        for contact in self.scene.px.get_contacts():
            e0, e1 = contact.bodies[0].entity, contact.bodies[1].entity
            if e0 in finger_idx and e1 in actor_idx:
                i, j, sign = finger_idx[e0], actor_idx[e1], 1.0  # impulse acts on the first body
            elif e1 in finger_idx and e0 in actor_idx:
                i, j, sign = finger_idx[e1], actor_idx[e0], -1.0
            else:
                continue
            impulse[i, j] += sign * np.sum([pt.impulse for pt in contact.points], axis=0)
        force = torch.as_tensor(impulse / self.scene.px.timestep, dtype=torch.float32, device=self.device)
        return self._grasp_from_forces(force[:, None], dirs)  # N = 1 on the CPU sim

    def _reach(self, tcp_p: torch.Tensor) -> torch.Tensor:
        """(N,) in [0, 1]: 1 - tanh(5 * distance from a TCP position (N, 3) to the pepper)."""
        return 1 - torch.tanh(5 * torch.linalg.norm(self.pepper.pose.p - tcp_p, dim=1))

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """(N,) float32: 1.0 on success, else 0.0 (ManiSkill's default would return the bool success)."""
        return info["success"].float()

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs=obs, action=action, info=info) / self.MAX_DENSE_REWARD
