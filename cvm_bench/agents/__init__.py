"""The learners (not robots: ManiSkill's `agents` are robots): PPO, networks, GAE, evaluation, intrinsic rewards."""
