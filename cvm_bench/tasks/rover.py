"""The small planar mobile robot of the room-coverage tasks (``cvm_rover``).

A cylinder body (radius ``ROVER_RADIUS`` = 0.18 m) on prismatic x / y / z and a
continuous yaw joint (``assets/rover.urdf``). The x, y and yaw joints carry
velocity drives with a bounded force, so the body is pushed by the drives and
stopped by PhysX contacts: it collides with walls and slides along them. At the
top 1 m/s and the room-coverage tasks' 50 Hz physics it moves 2 cm per physics
step, far less than a wall's thickness (10 cm), so it cannot tunnel. The z joint is passive: gravity holds the
body on the ground (its lower limit is the ground floor, z = 0) and a ramp's
slanted surface pushes the body up to the next floor.

Two controllers (``control_mode``), both ego-centric unicycle commands
(forward speed ``v``, turn rate ``omega``; no sideways motion):

- ``"se2_discrete"``: one integer per env in ``range(7)``, the paper's discrete
  SE(2) velocity commands ``DISCRETE_ACTIONS`` (stop, forward, backward, turn
  left, turn right, forward-left, forward-right).
- ``"se2_vel"``: ``(N, 2)`` float in [-1, 1], scaled to ``(v, omega)`` in
  ``[-MAX_LINEAR, MAX_LINEAR] x [-MAX_ANGULAR, MAX_ANGULAR]``.

The fixed root, where the planar joints start (qpos = 0), sits at the agent's initial pose. The room tasks build it
at ``ROOT_XY``, outside every floor plan's walls (plans lie in x, y >= -0.05 m) and inside the margin between two
GPU sub-scenes (``room_task.SUBSCENE_MARGIN_M``): the body touches no wall when the GPU sim initialises, before the
first episode places it (ManiSkill's advice for an agent's initial pose). The joints' qpos is the body's pose
relative to the root: read and set the world pose through ``base_pose`` / ``set_base_pose`` / ``world_qpos``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sapien
import torch
from gymnasium import spaces
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers.base_controller import BaseController, ControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.sensors.camera import CameraConfig

from cvm_bench.tasks.rover_spec import (  # re-exported: the constants live SAPIEN-free
    CAMERA_FOV_DEG,
    CAMERA_HEIGHT,
    CAMERA_SIZE,
    DISCRETE_ACTION_NAMES,
    DISCRETE_ACTIONS,
    MAX_ANGULAR,
    MAX_LINEAR,
    ROVER_HEIGHT,
    ROVER_RADIUS,
)

ASSET_DIR = Path(__file__).resolve().parent / "assets"

__all__ = ["CAMERA_HEIGHT", "DISCRETE_ACTIONS", "DISCRETE_ACTION_NAMES", "MAX_ANGULAR", "MAX_LINEAR", "ROVER_HEIGHT",
           "ROVER_RADIUS", "Rover", "RoverVelController", "RoverVelControllerConfig"]


class RoverVelController(BaseController):
    """Ego-centric (v, omega) velocity control of the rover's x, y and yaw joints.

    ``set_action(action)``: ``(N,)`` int64 action indices (discrete) or ``(N, 2)``
    float32 in [-1, 1] (continuous), on the env device. The commanded body-frame
    velocity is rotated into the world frame with the current yaw and sent as
    joint-velocity targets; PhysX's velocity drives (bounded force) do the rest.
    """

    config: RoverVelControllerConfig
    sets_target_qpos = False
    sets_target_qvel = True

    def _initialize_action_space(self):
        assert len(self.joints) == 3, [j.name for j in self.joints]
        if self.config.discrete:
            self.single_action_space = spaces.Discrete(len(DISCRETE_ACTIONS))
        else:
            self.single_action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._scale = torch.tensor([self.config.max_linear, self.config.max_angular], device=self.device)
        self._table = torch.tensor(DISCRETE_ACTIONS, dtype=torch.float32, device=self.device) * self._scale

    def set_drive_property(self):
        for joint in self.joints:
            joint.set_drive_properties(0.0, self.config.damping, force_limit=self.config.force_limit, mode="force")
            joint.set_friction(0.0)

    def command(self, action: torch.Tensor) -> torch.Tensor:
        """Body-frame command ``(N, 2)`` float32 ``(v m/s, omega rad/s)`` for a batched action."""
        if self.config.discrete:
            action = torch.as_tensor(action, device=self.device)
            if action.is_floating_point():
                action = action.round()
            idx = action.reshape(-1).long()
            # out-of-range indices are rejected by the env's step (a host check only on CPU);
            # clamping here keeps a GPU batch from reading out of bounds.
            return self._table[idx.clamp(0, len(DISCRETE_ACTIONS) - 1)]
        action = torch.as_tensor(action, dtype=torch.float32, device=self.device).reshape(-1, 2)
        return action.clamp(-1.0, 1.0) * self._scale

    def set_action(self, action):
        cmd = self.command(action)
        yaw = self.qpos[:, 2]
        target = torch.stack([cmd[:, 0] * torch.cos(yaw), cmd[:, 0] * torch.sin(yaw), cmd[:, 1]], dim=1)
        self.articulation.set_joint_drive_velocity_targets(target, self.joints, self.active_joint_indices)


@dataclass
class RoverVelControllerConfig(ControllerConfig):
    discrete: bool = False
    max_linear: float = MAX_LINEAR
    max_angular: float = MAX_ANGULAR
    damping: float = 2000.0
    """Velocity-drive damping (N s/m): ~3 ms time constant for the 5.6 kg rover."""
    force_limit: float = 300.0
    """Drive force bound (N): enough to climb a 20-degree ramp, small enough for walls to stop it."""
    controller_cls = RoverVelController


@register_agent()
class Rover(BaseAgent):
    """``cvm_rover``: cylinder base on planar joints with a forward 128x128 RGB camera (90 deg FOV)."""

    uid = "cvm_rover"
    urdf_path = str(ASSET_DIR / "rover.urdf")
    urdf_config = dict(
        # frictionless body: drives, not wheel contacts, move it, and it slides along walls
        _materials=dict(body=dict(static_friction=0.0, dynamic_friction=0.0, restitution=0.0)),
        link=dict(base_link=dict(material="body")),
    )
    fix_root_link = True
    ROOT_XY = (-1.0, -1.0)
    """Where the room tasks build the fixed root (qpos = 0): 0.77 m clear of any plan's walls, 1 m clear of the
    previous GPU sub-scene's (see the module docstring)."""
    keyframes = dict(rest=Keyframe(pose=sapien.Pose([*ROOT_XY, 0.0]), qpos=np.zeros(4, dtype=np.float32)))
    base_joint_names = ("root_x_joint", "root_y_joint", "root_yaw_joint")
    camera_fov_deg = CAMERA_FOV_DEG
    camera_size = CAMERA_SIZE

    @property
    def _sensor_configs(self):
        return [
            CameraConfig(
                uid="rover_camera",
                pose=sapien.Pose(),
                width=self.camera_size,
                height=self.camera_size,
                fov=math.radians(self.camera_fov_deg),
                near=0.01,
                far=20.0,
                entity_uid="camera_link",
            )
        ]

    @property
    def _controller_configs(self):
        joints = list(self.base_joint_names)
        return dict(
            se2_discrete=RoverVelControllerConfig(joints, discrete=True),
            se2_vel=RoverVelControllerConfig(joints, discrete=False),
        )

    def set_control_mode(self, control_mode=None):
        super().set_control_mode(control_mode)
        # BaseAgent switches gravity off for every link (it emulates "balance passive force" for
        # arms). The rover needs gravity: it is what holds the body on the floor (passive z joint).
        if not self.scene._gpu_sim_initialized:
            for link in self.robot.links:
                link.disable_gravity = False

    def base_pose(self) -> torch.Tensor:
        """``(N, 4)`` float32 on the env device: world ``x, y, z, yaw`` (yaw wrapped to [-pi, pi))."""
        q = self.world_qpos()
        yaw = torch.remainder(q[:, 3] + math.pi, 2 * math.pi) - math.pi
        return torch.cat([q[:, :3], yaw[:, None]], dim=1)

    def _load_articulation(self, initial_pose=None):
        """ManiSkill's, remembering where the root is (x, y; the same in every sub-scene's frame)."""
        p = np.zeros((1, 3)) if initial_pose is None else np.asarray(
            initial_pose.p if isinstance(initial_pose, sapien.Pose) else initial_pose.p.cpu(), np.float64).reshape(-1, 3)
        if not np.allclose(p, p[:1]) or abs(p[0, 2]) > 1e-9:
            raise ValueError(f"cvm_rover: the root must sit at one (x, y, 0) in every sub-scene, got {p.tolist()}")
        self.root_xy = (float(p[0, 0]), float(p[0, 1]))
        super()._load_articulation(initial_pose)

    def _root(self, like: torch.Tensor) -> torch.Tensor:
        """(4,) the root's x, y, 0, 0 on ``like``'s device (built once per device: no copy per step)."""
        cached = getattr(self, "_root_cache", None)
        if cached is None or cached.device != like.device or cached.dtype != like.dtype:
            cached = self._root_cache = torch.tensor([*self.root_xy, 0.0, 0.0], dtype=like.dtype, device=like.device)
        return cached

    def world_qpos(self) -> torch.Tensor:
        """``(N, 4)`` float32: the joints' qpos in world coordinates (x, y offset by the root's; z; yaw unwrapped):
        the torch simulator's ``qpos``."""
        q = self.robot.get_qpos()
        return q + self._root(q)

    def body_velocity(self) -> torch.Tensor:
        """``(N, 4)`` float32: forward, leftward, upward speed (m/s) and turn rate (rad/s) in the body frame."""
        q, dq = self.robot.get_qpos(), self.robot.get_qvel()
        c, s = torch.cos(q[:, 3]), torch.sin(q[:, 3])
        return torch.stack([c * dq[:, 0] + s * dq[:, 1], -s * dq[:, 0] + c * dq[:, 1], dq[:, 2], dq[:, 3]], dim=1)

    def get_proprioception(self):
        """``pose``: (N, 5) ``x, y, z, cos yaw, sin yaw``; ``velocity``: (N, 4) body-frame, see ``body_velocity``."""
        p = self.base_pose()
        pose = torch.stack([p[:, 0], p[:, 1], p[:, 2], torch.cos(p[:, 3]), torch.sin(p[:, 3])], dim=1)
        return dict(pose=pose, velocity=self.body_velocity())

    def set_base_pose(self, xyz_yaw: torch.Tensor) -> None:
        """Teleport the bases being reset: ``xyz_yaw`` (len(env_idx), 4) float32 on the env device.

        Inside ``_initialize_episode`` ManiSkill writes only the rows of the envs being reset.
        """
        self.robot.set_qpos(xyz_yaw - self._root(xyz_yaw))
        self.robot.set_qvel(torch.zeros_like(xyz_yaw))
