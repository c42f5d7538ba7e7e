"""CVM-TargetedHandover-v1: find the pepper in a pile of distractors, pick it, hand it over (Sec. 4.1)."""

from __future__ import annotations

from mani_skill.utils.registration import register_env

from cvm_bench.tasks.facts import TargetedHandoverFacts
from cvm_bench.tasks.handover import HandoverEnv


@register_env(TargetedHandoverFacts.UID, max_episode_steps=TargetedHandoverFacts.MAX_EPISODE_STEPS)
class TargetedHandoverEnv(TargetedHandoverFacts, HandoverEnv):
    """
    **Task Description:**
    As CVM-Handover-v1, but the pepper lies among 4-8 distractors (boxes, cylinders, spheres, capsules,
    random convex hulls in several colours, never red) piled around it, one of them often resting partly
    over its stem end. The left arm must find the pepper, grasp it, and hand it over in mid-air to the
    right arm. Horizon: 250 control steps at 20 Hz (12.5 s).

    **Randomizations:**
    - pepper geometry per sub-scene, and the shapes, sizes and colours of a pool of ``MAX_DISTRACTORS``
      distractors per sub-scene, at reconfiguration
    - per episode: how many distractors are on the table (``num_distractors``, default 4-8), which ones,
      their layout around the pepper (angular sectors, gaps) and yaw; whether one rests over the stem end
    - pepper xy on the left half of the table, x in [-0.08, 0.08], y in [-0.32, -0.18]; yaw in [-pi, pi]
    - both arms' initial joint positions: Gaussian noise, std ``robot_init_qpos_noise`` (0.02 rad)

    **Success Conditions:**
    - the right gripper holds the pepper, the left one has released it and the pepper is >= 10 cm above
      its resting height. ``grasped_distractor`` (either hand holds a distractor) is reported, not required.
    """

    DEFAULT_NUM_DISTRACTORS = (4, 8)
