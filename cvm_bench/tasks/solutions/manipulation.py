"""Scripted IK solvers of CVM-Grasp-v1, CVM-Handover-v1 and CVM-TargetedHandover-v1.

Each arm moves its TCP along straight lines between hand-chosen waypoints (approach from above,
descend, lift, ...); SAPIEN's Pinocchio IK turns every waypoint into joint targets, with a joint-space
move to the nearest in-limits IK solution where a straight line would leave the joint limits. (mplib 0.1.1,
which ManiSkill's examples use, segfaults while loading the Panda model: ManiSkill issue #1359.)
The env runs ``pd_joint_pos`` control: every control step sends both arms an absolute joint target
plus a gripper command, the idle arm holding its last target. The solvers read privileged state
(the pepper's pose and generated geometry), as ManiSkill's own motion-planning solutions do.

Closed loop (the offline datasets execute the solvers' actions with noise: 1% of the joint range per
step moves a TCP by 1-4 cm): every grasp is planned from the pepper's pose at that moment and checked
with the env's own grasp criterion (``is_grasped_left/right``); a missed grasp opens, backs off and
re-plans, up to ``RETRIES`` times. The handovers also servo the joints (``_Arm.command``), make the
right hand wait at the pepper until the grip point lies within ``ALIGN_TOL`` of its fingers' centre,
and let the left hand go only once the right grip has held for ``HOLD_STEPS``. Measured with
``cvm-bench solve TASK --episodes 50 --seed 5000 --action-noise 0.01``: see docs/protocol.md.

Handover: the left hand grasps the pepper from above across its middle, carries it to
``HANDOVER_POINT`` with the pepper's tip pointing at the right arm, the right hand comes in from above
and behind the tip (``RIGHT_TILT_DEG`` below the horizontal) and grips the tip end, the left hand
opens and backs off, the right hand lifts. The clutter of the targeted task needs no extra step: the
distractors keep clear of the strip beside the pepper's body where the left fingers come down.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import sapien
from transforms3d.quaternions import mat2quat

OPEN, CLOSED = 1.0, -1.0
RIGHT_TILT_DEG = 50.0
RIGHT_GRIP_FROM_TIP = 0.05  # m along the spine from the tip: where the right fingers close (0.035 before solver v2:
# a shorter lever that the pepper slipped out of as the left hand let go)
RETRIES = 3  # attempts at each grasp
HANDOVER_SERVO_GAIN = 1.0  # the handovers' joint servo (see _Arm.command)
HOLD_STEPS = 4  # control steps the right grip settles before the left opens
ALIGN_TOL = 0.01  # m: the grip point's offset from the open fingers' centre that the right hand closes at
ALIGN_WAIT = 15  # control steps the right hand waits for that, at most


class _Arm:
    """One Panda of the env: an IK model (SAPIEN's Pinocchio), current joint target, gripper command."""

    MAX_SPEED = 0.45  # m/s of the TCP along straight-line motions
    MAX_ROT_SPEED = 2.0  # rad/s
    MAX_JOINT_SPEED = 1.5  # rad/s, joint-space moves

    def __init__(self, agent, uid: str):
        self.agent, self.uid = agent, uid
        art = agent.robot._objs[0]  # the sub-scene-0 PhysX articulation (CPU sim, one env)
        self.model = art.create_pinocchio_model()
        self.tcp_index = [link.name for link in agent.robot.get_links()].index(agent.tcp.name)
        self.qmask = np.array([1] * 7 + [0] * (art.dof - 7), dtype=np.int32)
        self.lower, self.upper = art.get_qlimits()[:7].T
        self.target = self.qpos()[:7].copy()
        self.gripper = OPEN
        self.servo_gain = 0.0

    def command(self) -> np.ndarray:
        """The joint target sent this step: the planned one plus ``servo_gain`` x the arm's measured
        deviation from it. Closed loop against what action noise does to the arm: a perturbed target
        moves the joints and the drives take a few steps to bring them back (the deviation's
        step-to-step correlation is 0.6-0.8 at 1% noise), so sending the deviation back damps it."""
        if self.servo_gain == 0.0:
            return self.target
        q = self.qpos()[:7]
        return np.clip(self.target + self.servo_gain * (self.target - q), self.lower, self.upper)

    def qpos(self) -> np.ndarray:
        return self.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def tcp(self) -> sapien.Pose:
        return self.agent.tcp.pose.sp

    def fk(self, q7: np.ndarray) -> sapien.Pose:
        """World TCP pose for arm joints q7 (7,)."""
        q = self.qpos()
        q[:7] = q7
        self.model.compute_forward_kinematics(q)
        return self.agent.robot.pose.sp * self.model.get_link_pose(self.tcp_index)

    def ik(self, pose: sapien.Pose, seed7: np.ndarray) -> np.ndarray | None:
        """Arm joints (7,) putting the TCP at world ``pose``, starting from seed7; None if unreachable."""
        q0 = self.qpos()
        q0[:7] = seed7
        rel = self.agent.robot.pose.sp.inv() * pose
        q, ok, _ = self.model.compute_inverse_kinematics(
            self.tcp_index, rel, initial_qpos=q0, active_qmask=self.qmask, max_iterations=200
        )
        q7 = np.asarray(q[:7])
        if not ok or np.any(q7 < self.lower - 1e-3) or np.any(q7 > self.upper + 1e-3):
            return None
        return q7

    def ik_restarts(self, pose: sapien.Pose, seed7: np.ndarray, tries: int = 40) -> np.ndarray | None:
        """Like ``ik`` but also from random (deterministic) starts: the in-limits solution nearest seed7."""
        rng = np.random.default_rng(0)
        best, best_d = None, np.inf
        for i in range(tries):
            start = seed7 if i == 0 else rng.uniform(self.lower, self.upper)
            q = self.ik(pose, start)
            if q is not None and np.abs(q - seed7).sum() < best_d:
                best, best_d = q, np.abs(q - seed7).sum()
            if best is not None and i >= 10:
                break
        return best

    def plan(self, pose: sapien.Pose, dt: float) -> np.ndarray | None:
        """Joint path (T, 7) from the current joint target to the TCP at world ``pose``.

        First choice: the TCP on a straight line (slerped orientation), eased in and out, IK at every
        waypoint. If that leaves the joint limits: a joint-space interpolation to the nearest in-limits
        IK solution. None if the pose is unreachable."""
        start = self.fk(self.target)
        dist = np.linalg.norm(pose.p - start.p)
        dq = (start.inv() * pose).q
        angle = 2 * np.arccos(np.clip(abs(dq[0]), 0.0, 1.0))
        n = int(np.ceil(max(dist / self.MAX_SPEED, angle / self.MAX_ROT_SPEED) / dt * 1.5)) + 1
        path, q = [], self.target
        for i in range(1, n + 1):
            s = 0.5 - 0.5 * np.cos(np.pi * i / n)  # ease in/out, 0 -> 1
            waypoint = sapien.Pose(start.p + s * (pose.p - start.p), _slerp(start.q, pose.q, s))
            q = self.ik(waypoint, q)
            if q is None:
                break
            path.append(q)
        else:
            return np.asarray(path)
        goal = self.ik_restarts(pose, self.target)
        if goal is None:
            return None
        n = int(np.ceil(np.abs(goal - self.target).max() / self.MAX_JOINT_SPEED / dt * 1.5)) + 1
        s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n + 1) / n)
        return self.target + s[:, None] * (goal - self.target)


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation between wxyz unit quaternions."""
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    dot = q0 @ q1
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


class BimanualSolver:
    """Drives a (possibly wrapped) bimanual env with per-arm joint paths; stops at the episode end."""

    def __init__(self, env, servo_gain: float = 0.0):
        self.env, self.base = env, env.unwrapped
        if self.base.control_mode != {a: "pd_joint_pos" for a in self.base.agent.agents_dict}:
            raise ValueError(f"the solver needs control_mode='pd_joint_pos', got {self.base.control_mode}")
        uids = list(self.base.agent.agents_dict)
        self.left = _Arm(self.base.left_agent, uids[0])
        self.right = _Arm(self.base.right_agent, uids[1])
        self.left.servo_gain = self.right.servo_gain = float(servo_gain)
        self.dt = self.base.control_timestep
        # a FlattenActionSpaceWrapper'd env takes one vector: the robots' actions in the Dict's key order
        self.flat = not isinstance(env.action_space, gym.spaces.Dict)
        self.keys = list(self.base.single_action_space.keys())
        self.done = False
        self.info: dict = {}
        self.success_once = False
        self.attempts = {"left": 0, "right": 0}  # grasps tried per hand (closed loop: > 1 after a miss)

    def step(self) -> None:
        if self.done:
            return
        action = {a.uid: np.hstack([a.command(), a.gripper]).astype(np.float32) for a in (self.left, self.right)}
        if self.flat:
            action = np.concatenate([action[k] for k in self.keys])
        _, _, terminated, truncated, info = self.env.step(action)
        self.info = info
        self.success_once |= bool(info["success"].any())
        self.done = bool(np.any(np.asarray(terminated)) or np.any(np.asarray(truncated)))

    def move(self, arm: _Arm, pose: sapien.Pose, settle: int = 2) -> bool:
        path = arm.plan(pose, self.dt)
        if path is None:
            return False
        for q in path:
            arm.target = np.asarray(q)
            self.step()
        for _ in range(settle):
            self.step()
        return True

    def set_gripper(self, arm: _Arm, state: float, steps: int = 8) -> None:
        arm.gripper = state
        for _ in range(steps):
            self.step()

    def finish(self) -> dict:
        while not self.done:
            self.step()
        success = bool(self.info["success"].any())
        return {
            "success": success,
            "success_once": self.success_once,
            "steps": int(self.base.elapsed_steps[0]),
            "grasp_attempts_left": self.attempts["left"],
            "grasp_attempts_right": self.attempts["right"],
        }


def _pepper_frame(env) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pepper position (3,), rotation matrix (3, 3) (world) and generation metadata, sub-scene 0."""
    pose = env.pepper.pose.sp
    return np.asarray(pose.p), pose.to_transformation_matrix()[:3, :3], env.pepper_assets[0].meta


def _spine_point(meta: dict, x: float) -> np.ndarray:
    """Point (3,) of the pepper's spine at local x (object frame)."""
    length, sag = meta["length"], meta["sag"]
    t = 2 * x / length
    return np.array([x, sag * (1 - t**2) + meta["spine_offset_y"], 0.0])


def _pose_from_axes(approach: np.ndarray, closing: np.ndarray, center: np.ndarray) -> sapien.Pose:
    """TCP pose with z = approach, y = closing (orthonormalised), at center (all world frame)."""
    approach = approach / np.linalg.norm(approach)
    closing = closing - approach * (closing @ approach)
    closing = closing / np.linalg.norm(closing)
    rot = np.stack([np.cross(closing, approach), closing, approach], axis=1)
    return sapien.Pose(p=center, q=mat2quat(rot))


def _top_grasp(solver: BimanualSolver, local_x: float) -> sapien.Pose:
    """Top-down left-hand grasp across the pepper at spine point ``local_x``.

    Of the two equivalent closing directions, picks the one nearer the current TCP's (less wrist
    rotation)."""
    env = solver.base
    p, rot, meta = _pepper_frame(env)
    center = p + rot @ _spine_point(meta, local_x)
    axis = rot[:, 0].copy()
    axis[2] = 0.0
    closing = np.cross([0.0, 0.0, 1.0], axis / np.linalg.norm(axis))
    tcp_y = solver.left.tcp().to_transformation_matrix()[:3, 1]
    if closing @ tcp_y < 0:
        closing = -closing
    center[2] = max(center[2], 0.012)
    return _pose_from_axes(np.array([0.0, 0.0, -1.0]), closing, center)


def _lift_left(solver: BimanualSolver, grasp: sapien.Pose, local_x: float = 0.0) -> bool:
    """Pre-grasp above, descend, close, lift 15 cm. False if a motion could not be planned."""
    pre = sapien.Pose(grasp.p + np.array([0, 0, 0.08]), grasp.q)
    if not solver.move(solver.left, pre):
        return False
    if not solver.move(solver.left, grasp):
        return False
    solver.set_gripper(solver.left, CLOSED)
    return solver.move(solver.left, sapien.Pose(grasp.p + np.array([0, 0, 0.15]), grasp.q))


def _held(solver: BimanualSolver, side: str) -> bool:
    """Does the ``side`` ("left"/"right") hand grasp the pepper now (the env's own criterion)?"""
    flag = solver.info.get(f"is_grasped_{side}")
    return flag is not None and bool(np.asarray(flag).reshape(-1)[0])


def _grasp_left(solver: BimanualSolver, plan) -> bool:
    """Closed loop: grasp and lift with the left hand at ``plan()`` (the grasp pose from the pepper's
    pose now, or None if none is reachable); check the grasp with the env's criterion and, if it missed,
    open, back up and re-plan from where the pepper lies then. False once a motion cannot be planned or
    the retries are spent."""
    left = solver.left
    for _ in range(RETRIES):
        solver.attempts["left"] += 1
        grasp = plan()
        if grasp is None or not _lift_left(solver, grasp):
            return False
        if _held(solver, "left"):
            return True
        if solver.done:
            return False
        solver.set_gripper(left, OPEN)
        up = left.tcp()
        if not solver.move(left, sapien.Pose(up.p + np.array([0.0, 0.0, 0.05]), up.q)):
            return False
    return False


def solve_grasp(env, seed: int) -> dict:
    """Top-down grasp of the pepper's middle with the left hand, lift, hold to the end."""
    env.reset(seed=seed, options={"reconfigure": True})
    solver = BimanualSolver(env)
    solver.planned = _grasp_left(solver, lambda: _top_grasp(solver, 0.0))
    return solver.finish()


def _handover_tcp_pose(tcp_to_pepper: sapien.Pose, point: np.ndarray) -> sapien.Pose:
    """Left TCP pose (world) that puts the pepper's centre at ``point`` with its tip along +y and the
    hand pointing down, given the pepper's pose in the TCP frame."""
    tip = tcp_to_pepper.to_transformation_matrix()[:3, :3] @ np.array([1.0, 0.0, 0.0])
    tip[2] = 0.0  # tip direction within the TCP's xy plane (the plane normal to the approach)
    u = tip / np.linalg.norm(tip)
    local = np.stack([u, np.cross([0.0, 0.0, 1.0], u), [0.0, 0.0, 1.0]], axis=1)
    world = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T  # u -> +y, approach -> -z
    rot = world @ local.T
    return sapien.Pose(p=point - rot @ tcp_to_pepper.p, q=mat2quat(rot))


def _plan_left_grasp(solver: BimanualSolver, local_x: float) -> tuple[sapien.Pose, sapien.Pose] | None:
    """Of the two top-down grasps across the pepper at ``local_x``, the one whose handover pose (tip to
    +y) is reachable with the least wrist rotation: (grasp pose, predicted handover TCP pose)."""
    env, arm = solver.base, solver.left
    p, rot, meta = _pepper_frame(env)
    pepper = sapien.Pose(p=p, q=mat2quat(rot))
    best, best_cost = None, np.inf
    first = _top_grasp(solver, local_x)
    flip = sapien.Pose(q=[0.0, 0.0, 0.0, 1.0])  # 180 deg about the approach axis
    for grasp in (first, first * flip):
        q_grasp = arm.ik(grasp, arm.target)
        if q_grasp is None:
            continue
        handover = _handover_tcp_pose(grasp.inv() * pepper, np.asarray(env.HANDOVER_POINT))
        q_hand = arm.ik(handover, q_grasp)
        if q_hand is None:
            continue
        cost = np.abs(q_hand - q_grasp).sum() + np.abs(q_grasp - arm.target).sum()
        if cost < best_cost:
            best, best_cost = (grasp, handover), cost
    return best


def _right_grip_point(solver: BimanualSolver) -> tuple[np.ndarray, np.ndarray]:
    """The right hand's grip point on the pepper now (world, ``RIGHT_GRIP_FROM_TIP`` along the spine from the
    tip) and the pepper's tip direction (unit, world)."""
    p, rot, meta = _pepper_frame(solver.base)
    return p + rot @ _spine_point(meta, meta["length"] / 2 - RIGHT_GRIP_FROM_TIP), rot[:, 0] / np.linalg.norm(rot[:, 0])


def _right_grip_options(solver: BimanualSolver) -> list[tuple[sapien.Pose, sapien.Pose]]:
    """The right hand's (grip, pre-grip) poses on the pepper's tip end, from its pose now: comes in from
    above-behind the tip (``RIGHT_TILT_DEG`` below the horizontal, which keeps its wrist within joint
    limits), fingers closing horizontally across the tip end; the reachable closing sides, least joint
    motion first."""
    right = solver.right
    target, tip_dir = _right_grip_point(solver)
    tilt = np.deg2rad(RIGHT_TILT_DEG)
    horizontal = np.array([tip_dir[0], tip_dir[1], 0.0]) / np.linalg.norm(tip_dir[:2])
    approach = -np.cos(tilt) * horizontal + np.array([0.0, 0.0, -np.sin(tilt)])
    options = []
    for sign in (1.0, -1.0):
        closing = sign * np.cross(approach, [0.0, 0.0, 1.0])
        grip = _pose_from_axes(approach, closing, target)
        pre = sapien.Pose(grip.p - 0.10 * approach, grip.q)
        q_pre = right.ik_restarts(pre, right.target)
        if q_pre is not None:
            options.append((np.abs(q_pre - right.target).sum(), sign, grip, pre))
    return [(grip, pre) for *_, grip, pre in sorted(options, key=lambda o: o[:2])]


def _grip_error(solver: BimanualSolver) -> np.ndarray:
    """(3,) m: the right grip point on the pepper now, in the right TCP's frame (x, y closing, z approach)."""
    target, _ = _right_grip_point(solver)
    tcp = solver.right.tcp()
    return tcp.to_transformation_matrix()[:3, :3].T @ (target - np.asarray(tcp.p))


def _wait_aligned(solver: BimanualSolver) -> None:
    """Hold until the pepper's grip point is within ``ALIGN_TOL`` of the open fingers' centre (both hands
    and the pepper jitter under action noise; the jitter is correlated over a few steps, so aligned now
    means aligned when the fingers meet it), for at most ``ALIGN_WAIT`` steps."""
    for _ in range(ALIGN_WAIT):
        e = _grip_error(solver)
        if abs(e[1]) < ALIGN_TOL and abs(e[2]) < ALIGN_TOL or solver.done:
            return
        solver.step()


def _right_grasp(solver: BimanualSolver) -> bool:
    """Closed loop: to the pre-grip pose, re-plan the grip from the pepper's pose there (noise and the
    arm's motion move it), in, close; check the grasp; if it failed, open, back out and try again."""
    right = solver.right
    for _ in range(RETRIES):
        solver.attempts["right"] += 1
        options = _right_grip_options(solver)
        if not options or not solver.move(right, options[0][1]):
            return False
        options = _right_grip_options(solver)  # the pepper as it is now, seen from the pre-grip pose
        if not options or not solver.move(right, options[0][0]):
            return False
        _wait_aligned(solver)
        solver.set_gripper(right, CLOSED)
        if _held(solver, "right"):  # and still, once the grip has settled
            solver.set_gripper(right, CLOSED, steps=HOLD_STEPS)
        if _held(solver, "right") or solver.done:
            return _held(solver, "right")
        solver.set_gripper(right, OPEN)
        back = right.tcp()
        approach = back.to_transformation_matrix()[:3, 2]
        if not solver.move(right, sapien.Pose(back.p - 0.08 * approach, back.q)):
            return False
    return False


def _handover(solver: BimanualSolver, local_x: float = 0.0) -> bool:
    """The whole handover, closed loop: every grasp is checked with the env's grasp criterion and
    retried from the pepper's pose at that moment; the left hand lets go only once the right holds.
    False as soon as a motion cannot be planned or the retries are spent."""
    env, left, right = solver.base, solver.left, solver.right
    if not _grasp_left(solver, lambda: (_plan_left_grasp(solver, local_x) or (None,))[0]):
        return False
    # carry: the pepper's actual pose in the hand decides the handover pose
    pepper = env.pepper.pose.sp
    handover = _handover_tcp_pose(left.tcp().inv() * pepper, np.asarray(env.HANDOVER_POINT))
    if not solver.move(left, handover, settle=4):
        return False
    if not _right_grasp(solver):
        return False
    solver.set_gripper(left, OPEN)
    up = left.tcp()
    if not solver.move(left, sapien.Pose(up.p + np.array([0.0, -0.05, 0.08]), up.q)):
        return False
    back = right.tcp()
    return solver.move(right, sapien.Pose(back.p + np.array([0.0, 0.05, 0.03]), back.q))


def solve_handover(env, seed: int) -> dict:
    """Left top-down grasp, carry to HANDOVER_POINT tip-first, right tilted grasp of the tip, release."""
    env.reset(seed=seed, options={"reconfigure": True})
    solver = BimanualSolver(env, servo_gain=HANDOVER_SERVO_GAIN)
    _handover(solver)
    return solver.finish()


def solve_targeted_handover(env, seed: int) -> dict:
    """As the handover: the top-down approach to the pepper's middle clears the pile around it."""
    env.reset(seed=seed, options={"reconfigure": True})
    solver = BimanualSolver(env, servo_gain=HANDOVER_SERVO_GAIN)
    _handover(solver)
    out = solver.finish()
    out["grasped_distractor"] = bool(solver.info.get("grasped_distractor", False))
    return out
