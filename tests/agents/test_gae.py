"""GAE against a plain per-env, per-step reference loop, with terminations and truncations."""

import pytest
import torch

from cvm_bench.agents.gae import compute_gae, flatten_time
from cvm_bench.agents.types import RolloutBatch


def reference_gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    """Textbook GAE written with Python scalars, one env at a time, backwards in time."""
    T, N = rewards.shape
    adv = [[0.0] * N for _ in range(T)]
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            term = bool(terminated[t, n])
            done = term or bool(truncated[t, n])
            bootstrap = 0.0 if term else float(next_values[t, n])
            delta = float(rewards[t, n]) + gamma * bootstrap - float(values[t, n])
            running = delta + gamma * lam * (0.0 if done else running)
            adv[t][n] = running
    adv = torch.tensor(adv)
    return adv, adv + values


def test_gae_matches_reference_loop_with_terminations_and_truncations():
    g = torch.Generator().manual_seed(0)
    T, N = 17, 5
    rewards = torch.randn(T, N, generator=g)
    values = torch.randn(T, N, generator=g)
    next_values = torch.randn(T, N, generator=g)
    terminated = torch.rand(T, N, generator=g) < 0.15
    truncated = (torch.rand(T, N, generator=g) < 0.15) & ~terminated
    assert terminated.any() and truncated.any()
    adv, ret = compute_gae(rewards, values, next_values, terminated, truncated, 0.97, 0.9)
    ref_adv, ref_ret = reference_gae(rewards, values, next_values, terminated, truncated, 0.97, 0.9)
    torch.testing.assert_close(adv, ref_adv, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_gae_hand_computed_single_env():
    # 3 steps, gamma = 0.5, lambda = 1: truncation at t=1 bootstraps from V(final obs) = 4,
    # termination at t=2 does not bootstrap at all.
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.0], [0.0], [0.0]])
    nv = torch.tensor([[10.0], [4.0], [100.0]])
    term = torch.tensor([[False], [False], [True]])
    trunc = torch.tensor([[False], [True], [False]])
    adv, _ = compute_gae(r, v, nv, term, trunc, 0.5, 1.0)
    # t=2: 3 (terminal). t=1: 2 + 0.5*4 = 4 (truncated: no flow from t=2). t=0: 1 + 0.5*10 - 0 + 0.5*(4 - ... )
    # delta_0 = 1 + 0.5*10 = 6, A_0 = 6 + 0.5*1*A_1 = 8
    torch.testing.assert_close(adv, torch.tensor([[8.0], [4.0], [3.0]]))


def test_truncation_differs_from_termination():
    r = torch.zeros(2, 1)
    v = torch.zeros(2, 1)
    nv = torch.ones(2, 1)
    flag = torch.tensor([[False], [True]])
    no = torch.zeros(2, 1, dtype=torch.bool)
    adv_trunc, _ = compute_gae(r, v, nv, no, flag, 0.9, 0.95)
    adv_term, _ = compute_gae(r, v, nv, flag, no, 0.9, 0.95)
    assert adv_trunc[1, 0] == pytest.approx(0.9)  # bootstraps V(final obs)
    assert adv_term[1, 0] == pytest.approx(0.0)


def test_gae_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="shapes differ"):
        compute_gae(torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3, 1),
                    torch.zeros(3, 2, dtype=torch.bool), torch.zeros(3, 2, dtype=torch.bool), 0.9, 0.9)


def test_rollout_batch_dones_and_flatten():
    T, N = 4, 3
    term = torch.zeros(T, N, dtype=torch.bool)
    trunc = torch.zeros(T, N, dtype=torch.bool)
    term[1, 0] = True
    trunc[2, 2] = True
    obs = {"state": torch.arange(T * N * 2, dtype=torch.float32).reshape(T, N, 2)}
    b = RolloutBatch(obs=obs, next_obs=obs, actions=torch.zeros(T, N, 1), rewards=torch.zeros(T, N),
                     terminated=term, truncated=trunc)
    assert b.dones.sum() == 2 and b.dones[1, 0] and b.dones[2, 2]
    assert (b.num_steps, b.num_envs) == (T, N)
    flat = flatten_time(obs)
    assert flat["state"].shape == (T * N, 2)
    torch.testing.assert_close(flat["state"][N + 1], obs["state"][1, 1])
