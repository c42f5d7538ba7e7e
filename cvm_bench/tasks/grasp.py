"""CVM-Grasp-v1: the left Panda grasps the pepper and lifts it (paper Sec. 4.1, first manipulation tier)."""

from __future__ import annotations

from typing import Any

import torch
from mani_skill.utils.registration import register_env

from cvm_bench.tasks.bimanual import BimanualPepperEnv
from cvm_bench.tasks.facts import GraspFacts


@register_env(GraspFacts.UID, max_episode_steps=GraspFacts.MAX_EPISODE_STEPS)
class GraspEnv(GraspFacts, BimanualPepperEnv):
    """
    **Task Description:**
    Two Panda arms face each other across a table. The designated (left, ``agents[0]``) arm must grasp
    the red, curved, stemmed "pepper" and lift it at least ``LIFT_HEIGHT`` = 10 cm above its resting
    height. One hand only: the right arm is not needed. Horizon: 100 control steps at 20 Hz (5 s).

    **Randomizations:**
    - pepper geometry (length, radius, curvature, taper, stem) per sub-scene at reconfiguration
    - pepper xy on the left half of the table, x in [-0.08, 0.08], y in [-0.32, -0.18]; yaw in [-pi, pi]
    - both arms' initial joint positions: Gaussian noise, std ``robot_init_qpos_noise`` (0.02 rad)

    **Success Conditions:**
    - the left gripper grasps the pepper (``is_grasped_left``) and the pepper is lifted >= 10 cm (``lifted``)
    """

    MAX_DENSE_REWARD = 5.0
    CAMERA_VIEWS = {  # "close": the pick-up area alone (one hand, no hand-over)
        **BimanualPepperEnv.CAMERA_VIEWS, "close": ((0.35, -0.2, 0.55), (0.0, -0.2, 0.0), 0.7)}

    def evaluate(self):
        info = self._common_conditions()
        info["success"] = info["is_grasped_left"] & info["lifted"]
        return info

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """Staged dense reward in [0, 5]:

        - reach (0..1): 1 - tanh(5 d), d = left TCP to pepper distance;
        - grasp (+1): the left gripper holds the pepper;
        - lift (+0..2, while held): 2 * min(height / LIFT_HEIGHT, 1);
        - success: the full 5.
        """
        grasped = info["is_grasped_left"].float()
        lift = (info["pepper_height"] / self.LIFT_HEIGHT).clamp(0, 1)
        reward = self._reach(self.left_agent.tcp.pose.p) + grasped * (1 + 2 * lift)
        return torch.where(info["success"], torch.full_like(reward, self.MAX_DENSE_REWARD), reward)
