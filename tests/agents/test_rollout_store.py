"""The rollout's observation store (``NextObs``): every observation once, plus the final ones of ended episodes.

Held against the dense layout it replaced (a second (T, N) copy of s_{t+1}), on random data with partial resets
(N > 1, episodes ending at random steps, the packed store made to grow), and on a real trainer's rollout.
"""

from __future__ import annotations

import pytest
import torch

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.networks import encode_chunked
from cvm_bench.agents.types import EnvSpec, NextObs, RolloutBatch, final_capacity_default


def _episode_data(T, N, p_done, seed=0):
    """(obs_seq (T+1, N), final (T, N), done (T, N)): a stream of observations where the episode of env n ends at
    step t with probability p_done (final[t, n] is then its last observation, unlike the reset obs_seq[t+1])."""
    g = torch.Generator().manual_seed(seed)
    seq = {"state": torch.randn(T + 1, N, 3, generator=g),
           "rgb": torch.randint(0, 256, (T + 1, N, 4, 4, 3), generator=g).to(torch.uint8)}
    final = {"state": torch.randn(T, N, 3, generator=g) + 100.0,
             "rgb": torch.randint(0, 256, (T, N, 4, 4, 3), generator=g).to(torch.uint8)}
    done = torch.rand(T, N, generator=g) < p_done
    return seq, final, done


def _fill(seq, final, done, capacity=None):
    T, N = done.shape
    spec = EnvSpec(obs_shapes={k: tuple(v.shape[2:]) for k, v in seq.items()}, action_shape=(), num_actions=3,
                   num_envs=N)
    batch = RolloutBatch.allocate(T, spec, {k: v.dtype for k, v in seq.items()}, final_capacity=capacity)
    store = batch.next_obs
    store.begin()
    for t in range(T):
        # what the VecEnv hands back: final_obs is the next observation, except where the episode ended
        step_final = {k: torch.where(done[t].reshape(-1, *[1] * (v.dim() - 2)), final[k][t], v[t + 1])
                      for k, v in seq.items()}
        store.write(t, {k: v[t] for k, v in seq.items()}, step_final, done[t])
    store.finish({k: v[T] for k, v in seq.items()})
    dense = {k: torch.where(done.reshape(T, N, *[1] * (v.dim() - 2)), final[k], v[1:]) for k, v in seq.items()}
    return batch, dense


@pytest.mark.parametrize("p_done,capacity", [(0.0, None), (0.2, None), (0.7, None), (1.0, 1)])
def test_the_compact_store_reads_back_the_dense_next_observations(p_done, capacity):
    T, N = 9, 5
    seq, final, done = _episode_data(T, N, p_done)
    batch, dense = _fill(seq, final, done, capacity)
    store = batch.next_obs
    for k in seq:  # obs is the sequence's first T steps, next_obs the real s_{t+1} of each transition
        assert torch.equal(batch.obs[k], seq[k][:T])
        assert torch.equal(store[k], dense[k])
        assert store[k].dtype == seq[k].dtype
    flat = {k: v.reshape(T * N, *v.shape[2:]) for k, v in dense.items()}
    idx = torch.randint(0, T * N, (17,), generator=torch.Generator().manual_seed(1))
    for k, v in store.rows(idx).items():
        assert torch.equal(v, flat[k][idx])
    for k, v in store.rows(slice(7, 30)).items():
        assert torch.equal(v, flat[k][7:30])
    chunks = list(store.chunks(8))
    assert [next(iter(c.values())).shape[0] for c in chunks] == [8] * 5 + [5]
    for k in seq:
        assert torch.equal(torch.cat([c[k] for c in chunks]), flat[k])
        assert torch.equal(store.flat()[k], flat[k])
        assert torch.equal(flatten_time(store)[k], flat[k])  # what a plug-in written for the old dict reads
    # packed: exactly one final row per ended transition, in the order they ended
    packed = int(done.sum())
    assert int((store.final_rows >= 0).sum()) == packed
    assert torch.equal(store.final_rows[done].sort().values, torch.arange(packed))
    if capacity is not None:
        assert store.capacity >= packed > capacity  # it grew, keeping what was packed before


def test_an_encoder_over_the_store_sees_what_it_saw_over_the_dense_copy():
    seq, final, done = _episode_data(11, 6, 0.3, seed=2)
    batch, dense = _fill(seq, final, done)
    net = lambda o: o["state"] * 2 + o["rgb"].float().mean((1, 2, 3))[:, None]  # noqa: E731
    flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in dense.items()}
    for chunk in (4, 8192):  # several chunks, and one
        assert torch.equal(encode_chunked(net, batch.next_obs, chunk=chunk), encode_chunked(net, flat, chunk=chunk))


def test_a_rollout_reads_its_packed_count_at_most_twice_when_few_episodes_end():
    T, N = 64, 8
    seq, final, done = _episode_data(T, N, 0.01, seed=3)
    batch, dense = _fill(seq, final, done)
    assert batch.next_obs.capacity == final_capacity_default(T, N) == T * N // 2
    assert 1 <= batch.next_obs.reads <= 2
    assert torch.equal(batch.next_obs["state"], dense["state"])
    # observation memory: one (T+1, N) sequence plus room for T x N / 2 finals (and N spare rows) and an int64 index,
    # against a second (T, N) copy before
    row = sum(v[0, 0].numel() * v.element_size() for v in batch.obs.values())
    assert batch.next_obs.nbytes() == N * row + (T * N // 2 + N) * row + T * N * 8
    assert batch.next_obs.nbytes() < 0.6 * T * N * row + T * N * 8


def test_a_dense_next_obs_dict_is_wrapped_and_read_the_same_way():
    seq, final, done = _episode_data(5, 3, 0.5, seed=4)
    _, dense = _fill(seq, final, done)
    b = RolloutBatch(obs={k: v[:5] for k, v in seq.items()}, next_obs=dense, actions=torch.zeros(5, 3, dtype=torch.long),
                     rewards=torch.zeros(5, 3), terminated=done, truncated=torch.zeros_like(done))
    assert isinstance(b.next_obs, NextObs) and b.next_obs.capacity == 0
    assert b.next_obs["state"] is dense["state"]
    idx = torch.tensor([0, 14, 3])
    assert torch.equal(b.next_obs.rows(idx)["rgb"], dense["rgb"].reshape(15, 4, 4, 3)[idx])


def test_neither_layout_or_both_is_refused():
    with pytest.raises(ValueError, match="either dense"):
        NextObs()


def test_a_trainer_rollout_stores_the_final_observations_the_env_returned():
    """PPO on 4 torch-simulator envs with 3-step episodes: every 3rd transition ends an episode."""
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.agents.ppo import PPOTrainer

    cfg = TrainConfig(task="CVM-RoomCoverage-Easy-v1", method="ppo", sim_backend="torch", device="cpu", num_envs=4,
                      num_steps=10, total_steps=80, hidden_dim=16, update_epochs=1, obs_mode="egocentric",
                      env_kwargs={"max_episode_steps": 3, "layout_seed": 0}, tensorboard=False)
    trainer = PPOTrainer(cfg)
    try:
        seen, finals, dones = [], [], []
        step = trainer.env.step

        def recording_step(action):
            res = step(action)
            finals.append({k: v.clone() for k, v in res.final_obs.items()})
            dones.append(res.terminated | res.truncated)
            return res

        trainer.env.step = recording_step
        seen.append({k: v.clone() for k, v in trainer.obs.items()})
        batch, _ = trainer.collect()
        done = torch.stack(dones)
        assert int(done.sum()) == 4 * 3  # steps 2, 5, 8 of every env
        for k in batch.obs:
            want = torch.stack([f[k] for f in finals])
            assert torch.equal(batch.next_obs[k], want)
            assert torch.equal(batch.obs[k][0], seen[0][k])
            # where an episode ran on, s_{t+1} is the next step's s_t; where it ended, it is not the reset obs
            assert torch.equal(batch.obs[k][1:][~done[:-1]], want[:-1][~done[:-1]])
            assert not torch.equal(batch.obs[k][1:][done[:-1]], want[:-1][done[:-1]])
    finally:
        trainer.close()


def test_the_wide_row_view_keeps_every_bit_of_every_dtype():
    """The store copies rows through the widest integer view of a row; viewed back, every tensor is itself."""
    from cvm_bench.agents.types import _narrow, _wide

    g = torch.Generator().manual_seed(5)
    cases = [torch.randn(5, 3, generator=g), torch.randn(0, 3), torch.randn(4, 0),
             torch.randint(0, 256, (4, 7, 3), generator=g).to(torch.uint8), torch.rand(6, 2, generator=g) > 0.5,
             torch.randint(-9, 9, (3, 5), generator=g).to(torch.int16), torch.randn(2, 4, 4, generator=g)]
    wide = []
    for x in cases:
        w = _wide(x)
        assert w.dim() == 2 and w.shape[0] == x.shape[0] and w.data_ptr() == x.data_ptr()  # a view, not a copy
        y = _narrow(w, x)
        assert y.dtype == x.dtype and torch.equal(y, x)
        wide.append(w.dtype)
    assert wide[0] == torch.int32 and wide[-1] == torch.int64 and wide[3] == torch.uint8
