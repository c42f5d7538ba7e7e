"""CVM-Handover-v1: the left Panda picks the pepper, the right Panda takes it over in mid-air (Sec. 4.1)."""

from __future__ import annotations

from typing import Any

import torch
from mani_skill.utils.registration import register_env

from cvm_bench.tasks.bimanual import BimanualPepperEnv
from cvm_bench.tasks.facts import HandoverFacts


@register_env(HandoverFacts.UID, max_episode_steps=HandoverFacts.MAX_EPISODE_STEPS)
class HandoverEnv(HandoverFacts, BimanualPepperEnv):
    """
    **Task Description:**
    Two Panda arms face each other across a table. The left arm (``agents[0]``) must pick up the red,
    curved, stemmed "pepper" from the left half of the table and hand it over in mid-air to the right
    arm (``agents[1]``), which cannot reach the pepper where it lies. Horizon: 200 control steps at
    20 Hz (10 s).

    **Randomizations:**
    - pepper geometry (length, radius, curvature, taper, stem) per sub-scene at reconfiguration
    - pepper xy on the left half of the table, x in [-0.08, 0.08], y in [-0.32, -0.18]; yaw in [-pi, pi]
    - both arms' initial joint positions: Gaussian noise, std ``robot_init_qpos_noise`` (0.02 rad)

    **Success Conditions:**
    - the right gripper holds the pepper (``is_grasped_right``), the left one has released it
      (``left_released``) and the pepper is >= 10 cm above its resting height (``lifted``)
    """

    MAX_DENSE_REWARD = 10.0
    HANDOVER_RADIUS = 0.10
    """The right arm's reach stage starts once the pepper is this close (m) to ``HANDOVER_POINT``."""

    def evaluate(self):
        info = self._common_conditions()
        info["left_released"] = ~info["is_grasped_left"]
        info["handover_distance"] = torch.linalg.norm(self.pepper.pose.p - self.handover_point, dim=1)
        info["success"] = info["is_grasped_right"] & info["left_released"] & info["lifted"]
        return info

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """Staged dense reward in [0, 10] (each term in [0, 1] unless stated):

        - reach_left: 1 - tanh(5 d) for the left TCP to the pepper;
        - while either hand holds the pepper: +1, plus 2 * transport, transport = 1 - tanh(5 d) for the
          pepper to ``HANDOVER_POINT`` (the solver's meeting point between the arms);
        - reach_right: 1 - tanh(5 d) for the right TCP to the pepper, counted once the pepper is within
          ``HANDOVER_RADIUS`` of the handover point or the right hand holds it;
        - while the right hand holds the pepper: +2, +1 if the left hand has let go, +1 if lifted;
        - success: the full 10.
        """
        held_l, held_r = info["is_grasped_left"].float(), info["is_grasped_right"].float()
        held = torch.maximum(held_l, held_r)
        transport = 1 - torch.tanh(5 * info["handover_distance"])
        near = torch.maximum((info["handover_distance"] < self.HANDOVER_RADIUS).float(), held_r)
        reward = (
            self._reach(self.left_agent.tcp.pose.p)
            + held * (1 + 2 * transport)
            + near * self._reach(self.right_agent.tcp.pose.p)
            + held_r * (2 + info["left_released"].float() + info["lifted"].float())
        )
        return torch.where(info["success"], torch.full_like(reward, self.MAX_DENSE_REWARD), reward)
