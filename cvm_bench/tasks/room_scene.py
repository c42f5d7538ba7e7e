"""Room-coverage layouts and their static PhysX scene: layout arguments, and the actors built from a plan.

``as_plan`` / ``as_seed`` / ``as_pool`` validate the task's ``floor_plan`` / ``layout_seed`` /
``layout_pool`` arguments; ``build_plan`` builds one sub-scene's walls, floor slabs and ramps (static
boxes from :class:`cvm_bench.coverage.FloorPlan`), ``build_goal_marker`` the goal posts. Called by
:class:`cvm_bench.tasks.room_coverage.RoomCoverageEnv` at every (re)configuration only.
"""

from __future__ import annotations

import math

import numpy as np
import sapien

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.tasks.common import render_material
from cvm_bench.tasks.room_task import (  # re-exported: the layout arguments are SAPIEN-free
    as_plan,
    as_pool,
    as_seed,
)
from cvm_bench.tasks.rover_spec import (
    CORRIDOR_COLOUR,
    GOAL_COLOUR,
    GOAL_POST,
    RAMP_COLOUR,
    ROOM_COLOURS,
    WALL_COLOUR,
)

__all__ = ["GOAL_POST", "ROOM_COLOURS", "as_plan", "as_pool", "as_seed", "build_goal_marker", "build_plan"]


def build_goal_marker(scene, materials: dict | None = None):
    """One red post per sub-scene of ``scene`` (kinematic, no collision; the env moves it to the goal
    every episode) -> the merged Actor."""
    b = scene.create_actor_builder()
    red = render_material({} if materials is None else materials, [*GOAL_COLOUR, 1.0])
    b.add_box_visual(sapien.Pose([0, 0, GOAL_POST[2]]), list(GOAL_POST), material=red)
    b.initial_pose = sapien.Pose([0.0, 0.0, 0.0])
    return b.build_kinematic("goal_marker")


def build_plan(scene, i: int, plan: FloorPlan, materials: dict | None = None) -> None:
    """Static actors of sub-scene i: one for the walls, one for the floor slabs, one per ramp (every
    builder with an initial pose: ManiSkill warns about builders without one). ``materials``: the build's
    colour -> RenderMaterial cache (``tasks.common.render_material``), shared by every sub-scene."""
    materials = {} if materials is None else materials
    grey = render_material(materials, [*WALL_COLOUR, 1.0])
    walls = scene.create_actor_builder()
    for x0, y0, z0, x1, y1, z1 in plan.wall_boxes():
        pose = sapien.Pose([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2])
        half = [(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2]
        walls.add_box_collision(pose, half)
        walls.add_box_visual(pose, half, material=grey)
    walls.initial_pose = sapien.Pose()  # the boxes are placed in world coordinates
    walls.set_scene_idxs([i])
    walls.build_static(f"walls_{i}")

    floors = scene.create_actor_builder()
    upper_wells = {rp.rooms[1] for rp in plan.ramps}
    for k, room in enumerate(plan.rooms):
        if k in upper_wells:
            continue
        colour = ROOM_COLOURS[k % len(ROOM_COLOURS)] if room.kind == "room" else np.array(CORRIDOR_COLOUR)
        mat = render_material(materials, [*colour.tolist(), 1.0])
        z1 = room.floor * plan.floor_height
        for x0, y0, x1, y1 in room.rects:
            pose = sapien.Pose([(x0 + x1) / 2, (y0 + y1) / 2, z1 - plan.slab_thickness / 2])
            half = [(x1 - x0) / 2, (y1 - y0) / 2, plan.slab_thickness / 2]
            floors.add_box_visual(pose, half, material=mat)
            if room.floor > 0:  # the ground floor is the z joint's lower limit
                floors.add_box_collision(pose, half)
    floors.initial_pose = sapien.Pose()
    floors.set_scene_idxs([i])
    floors.build_static(f"floors_{i}")

    for k, rp in enumerate(plan.ramps):
        build_ramp(scene, i, k, plan, rp, materials)

def build_ramp(scene, i: int, k: int, plan: FloorPlan, rp, materials: dict | None = None) -> None:
    """A tilted box whose top face runs from the low floor at the ramp's low edge to the high floor."""
    (lx, ly), (hx, hy) = rp.end_points()
    zl, zh = rp.floor_low * plan.floor_height, rp.floor_high * plan.floor_height
    run = math.hypot(hx - lx, hy - ly)
    ang = math.atan2(zh - zl, run)
    x0, y0, x1, y1 = rp.rect
    width = (y1 - y0) if rp.axis == "x" else (x1 - x0)
    th = 0.1
    length = math.hypot(run, zh - zl)
    heading = math.atan2(hy - ly, hx - lx)
    # box local x along the climb: yaw by heading, then pitch up by ang (rotation about local -y)
    q_yaw = [math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)]
    q_pitch = [math.cos(-ang / 2), 0.0, math.sin(-ang / 2), 0.0]
    q = (sapien.Pose(q=q_yaw) * sapien.Pose(q=q_pitch)).q
    ux, uy = math.cos(heading), math.sin(heading)
    mid = np.array([(lx + hx) / 2, (ly + hy) / 2, (zl + zh) / 2])
    normal = np.array([-math.sin(ang) * ux, -math.sin(ang) * uy, math.cos(ang)])
    centre = mid - normal * th / 2
    b = scene.create_actor_builder()
    half = [length / 2, width / 2, th / 2]
    b.add_box_collision(sapien.Pose(), half)
    b.add_box_visual(sapien.Pose(), half, material=render_material({} if materials is None else materials,
                                                                    [*RAMP_COLOUR, 1]))
    b.initial_pose = sapien.Pose(centre.tolist(), q)
    b.set_scene_idxs([i])
    b.build_static(f"ramp_{i}_{k}")
