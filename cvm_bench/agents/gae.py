"""Rollout arithmetic over ``RolloutBatch`` tensors (``agents/types.py``): GAE and time-flattening."""

from __future__ import annotations

import torch

from cvm_bench.agents.types import NextObs


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation with correct truncation handling.

    All inputs are (T, N) on one device; ``terminated``/``truncated`` are bool.

    Bootstrap convention: ``next_values[t] = V(next_obs[t])`` where ``next_obs[t]`` is the
    FINAL observation of the episode when it ended at step t (see ``RolloutBatch``), and
    simply ``obs[t+1]`` otherwise; for t = T-1 it is the value of the observation the next
    rollout starts from. Then

        delta_t = r_t + gamma * (1 - terminated_t) * next_values[t] - values[t]
        A_t     = delta_t + gamma * lambda * (1 - done_t) * A_{t+1}

    so a terminal state contributes no future value, a time-limit truncation bootstraps
    from V(final observation), and no advantage flows across an episode boundary
    (done = terminated | truncated).

    Returns (advantages, returns), both (T, N) float32, returns = advantages + values.
    A loop over T with batched ops over envs; no host sync.
    """
    if not (rewards.shape == values.shape == next_values.shape == terminated.shape == truncated.shape):
        raise ValueError(
            f"compute_gae: shapes differ: rewards {tuple(rewards.shape)}, values {tuple(values.shape)}, "
            f"next_values {tuple(next_values.shape)}, terminated {tuple(terminated.shape)}, "
            f"truncated {tuple(truncated.shape)}"
        )
    not_terminal = (~terminated).to(values.dtype)
    not_done = (~(terminated | truncated)).to(values.dtype)
    deltas = rewards + gamma * not_terminal * next_values - values
    advantages = torch.zeros_like(values)
    last = torch.zeros_like(values[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        last = deltas[t] + gamma * gae_lambda * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


def flatten_time(x):
    """(T, N, ...) -> (T*N, ...) for a tensor or each tensor of a dict (a view where possible). A rollout's
    ``next_obs`` (a ``NextObs``, a mapping) gives its flat rows as a dict: a copy in a trainer's compact store, so
    a module that reads them all at once should rather use ``encode_chunked`` or ``next_obs.rows``."""
    if isinstance(x, NextObs):
        return x.flat()
    if isinstance(x, dict):
        return {k: v.reshape(-1, *v.shape[2:]) for k, v in x.items()}
    return x.reshape(-1, *x.shape[2:])
