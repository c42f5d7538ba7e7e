"""Action chunking in the offline learners (SACConfig.action_chunk, ACT-style): the chunk labels, the chunked BC
term, the temporal ensemble over N envs with episode ends, the evaluator's wiring, and the named errors."""

from __future__ import annotations

import math

import pytest
import torch

from cvm_bench.agents.types import EnvSpec
from cvm_bench.offline.sac import SACBC, SACConfig, TemporalEnsemble


def _spec(dim=1, actions=1):
    return EnvSpec({"state": (dim,)}, (actions,), None, 1, torch.device("cpu"), "manipulation")


def _learner(k, actions=1, dim=1, **kw):
    torch.manual_seed(0)
    return SACBC(_spec(dim, actions), SACConfig(action_chunk=k, hidden=(64, 64), **kw), -torch.ones(actions),
                 torch.ones(actions), torch.zeros(dim), torch.ones(dim))


def test_the_temporal_ensemble_is_acts_weighted_mean_per_env_and_forgets_ended_episodes():
    """Against a plain loop per env: every prediction made for this step (the last K chunks since the episode
    began), the oldest weighted 1 and each newer one exp(-m) less (ACT), normalised."""
    k, a, n, m, steps = 4, 2, 3, 0.3, 14
    learner = _learner(k, actions=a, chunk_decay=m)
    learner.act_center.fill_(0.5)
    learner.act_half.fill_(2.0)
    g = torch.Generator().manual_seed(0)
    chunks = torch.rand(steps, n, k, a, generator=g) * 2 - 1
    done = torch.rand(steps, n, generator=g) < 0.2
    calls = iter(range(steps))
    learner.act_chunk = lambda obs, deterministic, generator: chunks[next(calls)]
    ens = TemporalEnsemble(learner, n)
    history = [[] for _ in range(n)]  # per env: (step made, chunk) since its episode began
    for t in range(steps):
        got = ens({"state": torch.zeros(n, 1)})
        for i in range(n):
            history[i].append((t, chunks[t, i]))
            live = [(s, c) for s, c in history[i] if t - s < k]  # oldest first
            w = torch.tensor([math.exp(-m * j) for j in range(len(live))])
            want = sum(wj * c[t - s] for wj, (s, c) in zip(w, live)) / w.sum()
            assert torch.allclose(got[i], 0.5 + 2.0 * want, atol=1e-5), (t, i)
            if done[t, i]:
                history[i] = []
        ens.episode_done(done[t])
    assert done.any() and (~done).any()


@pytest.mark.parametrize("pad", ["mask", "repeat"])
def test_chunk_labels_are_the_next_k_actions_of_the_same_episode(grasp_dataset, pad):
    """Past the episode's end: masked out, or the last action (``chunk_pad``); and ``action_bounds``."""
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.offline.train import OfflineTrainer

    bounds = "box" if pad == "repeat" else "data"
    cfg = TrainConfig(task="CVM-Grasp-v1", method="sac+bc", regime="offline", dataset=str(grasp_dataset),
                      total_steps=10, env_kwargs={"control_mode": "pd_joint_pos"},
                      offline_kwargs={"action_chunk": 5, "hidden": [16], "chunk_pad": pad, "action_bounds": bounds})
    tr = OfflineTrainer(cfg)
    d = tr.data
    assert d.num_trajectories > 1
    for start, length in zip(d.starts.tolist(), d.lengths.tolist()):
        for t in range(start, start + length):
            for j in range(5):
                inside = t + j < start + length
                assert bool(tr._chunk_valid[t, j]) == (inside or pad == "repeat")
                assert int(tr._chunk_index[t, j]) == (t + j if inside else start + length - 1)
    box = d.card["action_space"]
    low, high = torch.tensor(box["low"]), torch.tensor(box["high"])
    center, half = tr.learner.act_center, tr.learner.act_half
    if bounds == "box":
        assert torch.allclose(center, (high + low) / 2) and torch.allclose(half, (high - low) / 2)
    else:  # the dataset's range, 10% wider each way, inside the Box
        amin, amax = d.actions.min(0).values, d.actions.max(0).values
        assert bool(((center - half) >= low - 1e-6).all() and ((center + half) <= high + 1e-6).all())
        assert bool(((center - half) <= amin).all() and ((center + half) >= amax).all())
        assert float(half.sum()) < float(((high - low) / 2).sum())


def test_a_chunked_bc_actor_predicts_each_of_the_next_k_actions():
    """A toy episode (state t / 20, action sin(t) / 2): after BC with K = 3 the actor's j-th chunk step at t is the
    action of t + j, where the episode has one; the first step is the policy's action."""
    k, length = 3, 20
    learner = _learner(k, bc_loss="mse", algo="bc", actor_lr=3e-3)
    t = torch.arange(length)
    obs = {"state": (t / length).float().unsqueeze(1)}
    acts = (torch.sin(t.float()) / 2).unsqueeze(1)
    ahead = t.unsqueeze(1) + torch.arange(k)
    valid = ahead < length
    labels = acts[ahead.clamp(max=length - 1)]  # (L, K, 1)
    batch = {"obs": obs, "next_obs": obs, "actions": acts, "rewards": torch.zeros(length),
             "terminated": torch.zeros(length, dtype=torch.bool), "bc_actions": labels, "bc_mask": valid}
    g = torch.Generator().manual_seed(0)
    for _ in range(1500):
        learner.update(batch, g)
    chunk = learner.act_chunk(obs)  # (L, K, 1) normalised = the env's actions here (bounds -1, 1)
    err = (chunk - labels).abs()[valid]
    assert float(err.mean()) < 0.03 and float(err.max()) < 0.15, (float(err.mean()), float(err.max()))
    assert torch.allclose(learner.act(obs), chunk[:, 0], atol=1e-6)
    shifted = (chunk[:-1, 1] - acts[:-1]).abs().mean()  # step 1 is not the current action: the sequence moves
    assert float(shifted) > 0.2


@pytest.mark.parametrize("bc_loss", ["mse", "nll"])
def test_the_chunked_bc_term_is_the_per_step_term_averaged_over_each_chunks_valid_steps(bc_loss):
    """Hand-computed from the actor's output laid out as (B, 2, K, A): step j's mean and log-std against label j,
    the K = 1 formula per step, masked steps left out of each sample's average."""
    k, a, b = 3, 2, 4
    learner = _learner(k, actions=a, bc_loss=bc_loss)
    g = torch.Generator().manual_seed(3)
    out = torch.randn(b, 2 * k * a, generator=g)
    labels = torch.rand(b, k, a, generator=g) * 1.6 - 0.8
    mask = torch.tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1]], dtype=torch.bool)
    got = learner._bc_chunk(out, labels, mask)
    per_sample = []
    for i in range(b):
        terms = []
        for j in range(k):
            if not mask[i, j]:
                continue
            mu = out[i, j * a:(j + 1) * a]
            log_std = out[i, k * a + j * a:k * a + (j + 1) * a].clamp(-5.0, 2.0)
            if bc_loss == "mse":
                terms.append(float(((torch.tanh(mu) - labels[i, j]) ** 2).sum()))
            else:
                u = torch.atanh(labels[i, j])
                terms.append(float((0.5 * ((u - mu) / log_std.exp()) ** 2 + log_std
                                    + 0.5 * math.log(2 * math.pi)).sum()))
        per_sample.append(sum(terms) / len(terms))
    assert float(got) == pytest.approx(sum(per_sample) / b, rel=1e-5)


def test_chunking_is_checked_by_name():
    with pytest.raises(ValueError, match="action_chunk=0 must be >= 1"):
        SACConfig(action_chunk=0)
    with pytest.raises(ValueError, match="chunk_decay=-0.1 must be >= 0"):
        SACConfig(action_chunk=4, chunk_decay=-0.1)
    with pytest.raises(ValueError, match="chunk_decay=-0.1 must be >= 0"):
        SACConfig(chunk_decay=-0.1)  # refused without chunking too
    with pytest.raises(ValueError, match="at most 50"):
        SACConfig(action_chunk=101, chunk_decay=1.0)
    with pytest.raises(ValueError, match="chunk_pad='zero'; valid values: mask, repeat"):
        SACConfig(chunk_pad="zero")
    with pytest.raises(ValueError, match="action_bounds='env'; valid values: data, box"):
        SACConfig(action_bounds="env")
    nav = EnvSpec({"state": (3,)}, (), 5, 1, torch.device("cpu"), "navigation")
    with pytest.raises(ValueError, match="action_chunk=4 applies to continuous actions.*5 of them"):
        SACBC(nav, SACConfig(action_chunk=4))
    learner = _learner(4)
    obs = {"state": torch.zeros(2, 1)}
    batch = {"obs": obs, "next_obs": obs, "actions": torch.zeros(2, 1), "rewards": torch.zeros(2),
             "terminated": torch.zeros(2, dtype=torch.bool)}
    with pytest.raises(ValueError, match=r"bc_actions must be \(B, 4, A\).*got \(2, 1\)"):
        learner.update(batch, torch.Generator().manual_seed(0))


def test_a_chunked_offline_run_evaluates_with_the_ensemble_and_resumes_exactly(grasp_dataset, tmp_path, monkeypatch):
    """`cvm-bench train --regime offline` with action_chunk = 4: the evaluation plays the temporal ensemble, told
    of every env step's episode ends; an interrupted run resumes to the same numbers (the weights' moving average,
    ``policy_ema``, which acts, included)."""
    import json

    from cvm_bench.commands import main

    seen = []
    original = TemporalEnsemble.episode_done

    def spy(self, done):
        seen.append(done.clone())
        original(self, done)

    monkeypatch.setattr(TemporalEnsemble, "episode_done", spy)

    def train(out, *extra):
        argv = ["train", "--task", "CVM-Grasp-v1", "--method", "sac+bc", "--regime", "offline", "--dataset",
                str(grasp_dataset), "--steps", "20", "--seed", "1", "--out", str(out), "--eval-episodes", "2",
                "--checkpoint-every", "1", "--no-progress", "--set", "num_steps=10", "--set", "eval_every=2",
                "--set", "env_kwargs={\"max_episode_steps\": 12, \"control_mode\": \"pd_joint_pos\"}",
                "--set", 'offline_kwargs={"action_chunk": 4, "bc_loss": "mse", "hidden": [32, 32], "batch_size": 32, '
                '"policy_ema": 0.9}',
                *extra]
        assert main(argv) == 0

    train(tmp_path / "ref")
    assert len(seen) >= 24 and int(torch.stack(seen).sum()) >= 2  # every step of 2 episodes of 12 steps
    final = json.loads((tmp_path / "ref" / "final.json").read_text())
    assert final["eval/episodes"] == 2 and final["eval/episode_len"] == 12
    train(tmp_path / "run")
    (tmp_path / "run" / "final.json").unlink()
    for ckpt in sorted((tmp_path / "run" / "checkpoints").glob("ckpt_*.pt"))[1:]:
        ckpt.unlink()
    train(tmp_path / "run", "--resume")
    skip = {"time_s", "charts/SPS", "sps", "wall_time_s", "offline/bonus_fit_s"}
    rows = [[{k: v for k, v in json.loads(line).items() if k not in skip}
             for line in (tmp_path / d / "metrics.jsonl").read_text().splitlines()] for d in ("ref", "run")]
    assert rows[0] == rows[1]
