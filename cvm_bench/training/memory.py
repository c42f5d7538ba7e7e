"""The memory a training run will need, estimated before it starts (``cvm-bench doctor --plan``).

Built from one- and two-env trainers of the same configuration on the CPU (so a GPU plan can be checked on a
laptop): the observation and action layout, the networks and the intrinsic module are the run's own. Per part:

    rollout          num_steps x N transitions as the PPO rollout stores them: each observation once, plus room
                     for the final observations of half as many ended episodes (``RolloutBatch.allocate``; it
                     grows beyond that only when more end in one rollout) and their int64 index, action,
                     log-prob, values, reward, the done flags (and a latent where the method has one)
    mixture buffer   the policy-mixture buffer of the methods that have one (Table 8 capacity, obs and next obs)
    model            every parameter of the policy and the intrinsic module, with its gradient and two Adam moments
    per-env state    the intrinsic module's per-env buffers (CVM's covariances: N x d x d), scaled from 1 and 2 envs

An estimate, not a measurement: the simulator's own memory (ManiSkill's GPU buffers, the torch simulator's maps)
and the framework's workspace come on top.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from cvm_bench.agents.config import TrainConfig

_DTYPE_BYTES = {"rgb": 1, "depth": 2}  # FlattenRGBDObservationWrapper: uint8 images, int16 depth; the rest float32


def _obs_bytes(obs_shapes: dict[str, tuple]) -> int:
    total = 0
    for k, shape in obs_shapes.items():
        n = 1
        for s in shape:
            n *= int(s)
        total += n * _DTYPE_BYTES.get(k, 4)
    return total


def _module_bytes(m: torch.nn.Module | None, buffers: bool = False) -> int:
    if m is None:
        return 0
    tensors = list(m.buffers()) if buffers else list(m.parameters())
    return sum(t.numel() * t.element_size() for t in tensors)


def _trainer(cfg: TrainConfig):
    from cvm_bench.agents.ppo import PPOTrainer

    return PPOTrainer(cfg)


def estimate(cfg: TrainConfig) -> dict[str, Any]:
    """{"parts": {name: bytes}, "total": bytes, "per_transition": bytes, "num_envs", "num_steps", ...} for ``cfg``."""
    n = cfg.num_envs
    small = dataclasses.replace(cfg, num_envs=1, device="cpu", sim_backend="torch" if cfg.sim_backend == "torch" else
                                "cpu", vector="auto", tensorboard=False)
    t1 = _trainer(small)
    try:
        spec = t1.env.spec
        obs = _obs_bytes(spec.obs_shapes)
        act = 8 if spec.num_actions is not None else 4 * int(spec.action_dim or 1)
        latent = 4 * int(getattr(t1.intrinsic, "latent_dim", None) or 0)
        per_transition = obs + (obs + 1) // 2 + 8 + act + 4 + 4 * t1.num_values + 4 + 3 + latent
        model = 4 * (_module_bytes(t1.agent) + _module_bytes(t1.intrinsic))  # params, grads, 2 Adam moments
        buffer = getattr(t1.intrinsic, "buffer", None)
        mixture = int(buffer.capacity) * (2 * obs + act) if buffer is not None else 0
        state1 = _module_bytes(t1.intrinsic, buffers=True) - (_module_bytes(buffer, buffers=True) if buffer else 0)
    finally:
        t1.close()
    t2 = _trainer(dataclasses.replace(small, num_envs=2))
    try:
        b2 = getattr(t2.intrinsic, "buffer", None)
        state2 = _module_bytes(t2.intrinsic, buffers=True) - (_module_bytes(b2, buffers=True) if b2 else 0)
    finally:
        t2.close()
    per_env_state = max(0, state2 - state1)
    parts = {"rollout": cfg.num_steps * n * per_transition, "mixture buffer": mixture, "model": model,
             "per-env state": max(0, state1 - per_env_state) + per_env_state * n}
    return {"task": cfg.task, "method": cfg.method, "obs_mode": cfg.obs_mode, "num_envs": n,
            "num_steps": cfg.num_steps, "obs_shapes": {k: list(v) for k, v in spec.obs_shapes.items()},
            "per_transition": per_transition, "parts": parts, "total": sum(parts.values())}


def device_capacity(device: str) -> tuple[str, int | None]:
    """(what, bytes) of the memory a run on ``device`` draws from: the GPU's, or this machine's RAM."""
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    if dev.type == "cuda" and torch.cuda.is_available():
        props = torch.cuda.get_device_properties(dev.index or 0)
        return f"{props.name} ({props.total_memory / 2**30:.0f} GiB)", int(props.total_memory)
    try:
        import os

        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        return f"this machine's RAM ({ram / 2**30:.0f} GiB)", int(ram)
    except (ValueError, OSError, AttributeError):
        return "this machine's RAM (unknown)", None
