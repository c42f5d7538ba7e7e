"""The rover's and the room scene's constants, with no SAPIEN or ManiSkill import.

Both room-coverage backends read them: the ManiSkill task (:mod:`cvm_bench.tasks.rover`,
:mod:`cvm_bench.tasks.room_scene`, :mod:`cvm_bench.tasks.rover_sensing`) and the batched torch
simulator (:mod:`cvm_bench.sim`), which must import on a machine without SAPIEN.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CAMERA_FORWARD", "CAMERA_FOV_DEG", "CAMERA_HEIGHT", "CAMERA_SIZE", "CONTROL_FREQ", "DISCRETE_ACTIONS",
           "DISCRETE_ACTION_NAMES", "GOAL_POST", "MAX_ANGULAR", "MAX_LINEAR", "ROOM_COLOURS", "ROVER_HEIGHT",
           "ROVER_RADIUS", "SIM_FREQ"]

ROVER_RADIUS = 0.18
"""Collision radius of the body (m)."""
ROVER_HEIGHT = 0.30
"""Body height (m)."""
CAMERA_HEIGHT = 0.28
"""Height of the forward camera above the body's base (m)."""
CAMERA_FORWARD = 0.17
"""The forward camera's offset ahead of the body centre (m; camera_link in rover.urdf)."""
CAMERA_FOV_DEG = 90.0
"""Horizontal (and vertical) field of view of the forward camera (deg)."""
CAMERA_SIZE = 128
"""Default side of the forward camera's square image (pixels)."""
MAX_LINEAR = 1.0
"""Top forward / backward speed (m/s)."""
MAX_ANGULAR = math.pi / 2
"""Top turn rate (rad/s)."""
SIM_FREQ = 50
"""Physics steps per second of the room-coverage tasks."""
CONTROL_FREQ = 10
"""Control steps per second of the room-coverage tasks (one action holds for SIM_FREQ / CONTROL_FREQ physics steps)."""

DISCRETE_ACTION_NAMES = ("stop", "forward", "backward", "turn_left", "turn_right", "forward_left", "forward_right")
DISCRETE_ACTIONS = (  # (v / MAX_LINEAR, omega / MAX_ANGULAR) per discrete action
    (0.0, 0.0),
    (1.0, 0.0),
    (-1.0, 0.0),
    (0.0, 1.0),
    (0.0, -1.0),
    (1.0, 1.0),
    (1.0, -1.0),
)

ROOM_COLOURS = np.array([  # floor colours per room, so RGB observations tell rooms apart
    [0.76, 0.60, 0.42], [0.62, 0.66, 0.70], [0.55, 0.70, 0.55], [0.80, 0.72, 0.55], [0.70, 0.55, 0.55],
    [0.55, 0.60, 0.75], [0.75, 0.75, 0.65], [0.60, 0.50, 0.40], [0.65, 0.75, 0.75]])
WALL_COLOUR = (0.85, 0.85, 0.82)
"""Base colour of the walls (RGB in [0, 1])."""
CORRIDOR_COLOUR = (0.5, 0.5, 0.5)
"""Floor colour of corridors and stairwells."""
RAMP_COLOUR = (0.6, 0.45, 0.3)
"""Colour of the ramps."""
GOAL_COLOUR = (0.9, 0.08, 0.05)
"""Colour of the goal post."""
GOAL_POST = (0.08, 0.08, 0.35)
"""Half sizes (m) of the goal marker: a red post 0.7 m tall."""
