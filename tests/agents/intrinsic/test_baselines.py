"""Intrinsic rewards: generic contract tests for every registered name, behaviour tests per baseline."""

from __future__ import annotations

import copy

import pytest
import torch

from cvm_bench.agents.intrinsic import EnvSpec, make, names
from cvm_bench.agents.intrinsic.apt import knn_mean_distance
from cvm_bench.agents.intrinsic.base import TrainedReward
from cvm_bench.agents.intrinsic.hilp import episode_ends
from cvm_bench.agents.types import RolloutBatch

BASELINES = ["rnd", "rle", "ride", "eme", "e3b", "e3b-pm", "metra", "hilp", "apt", "apt-pm"]
T, N, D, A = 6, 3, 5, 2
SMALL = dict(hidden=32, num_updates=2, batch_size=16)  # keeps the baselines' tests fast
PM_SMALL = dict(buffer_capacity=512)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_cfg(name: str) -> dict:
    if name == "rle":  # nothing to train
        return {"hidden": 32}
    if name in BASELINES:
        return dict(
            SMALL, **({"rep_dim": 16} if name == "rnd" else {}), **(PM_SMALL if name.endswith("-pm") else {})
        )
    return {}


def state_spec(n=N, device="cpu", num_actions=None):
    return EnvSpec({"state": (D,)}, () if num_actions else (A,), num_actions, n, torch.device(device))


def image_spec(n=2, state=True):
    """Tiny egocentric images: 16x16 rgb (uint8) + depth (int16 mm), with or without proprio state."""
    shapes = {"rgb": (16, 16, 3), "depth": (16, 16, 1)}
    return EnvSpec({"state": (4,), **shapes} if state else shapes, (A,), None, n)


def random_batch(spec: EnvSpec, t=T, seed=0, done_p=0.2, version=0) -> RolloutBatch:
    g = torch.Generator().manual_seed(seed)
    n, dev = spec.num_envs, spec.device

    def obs():
        out = {}
        for k, shape in spec.obs_shapes.items():
            if k == "rgb":
                out[k] = torch.randint(0, 256, (t, n, *shape), generator=g, dtype=torch.uint8)
            elif k == "depth":  # ManiSkill depth: int16 millimetres
                out[k] = torch.randint(0, 3000, (t, n, *shape), generator=g, dtype=torch.int16)
            else:
                out[k] = torch.randn(t, n, *shape, generator=g)
        return {k: v.to(dev) for k, v in out.items()}

    if spec.num_actions is not None:
        actions = torch.randint(0, spec.num_actions, (t, n), generator=g)
    else:
        actions = torch.rand(t, n, *spec.action_shape, generator=g) * 2 - 1
    return RolloutBatch(
        obs(),
        obs(),
        actions.to(dev),
        torch.randn(t, n, generator=g).to(dev),
        (torch.rand(t, n, generator=g) < done_p).to(dev),
        torch.zeros(t, n, dtype=torch.bool, device=dev),
        policy_version=version,
    )


def rollout_latents(module, batch: RolloutBatch) -> RolloutBatch:
    """Fill batch.latents the way PPO does: latent() before each step, observe_step(dones) after."""
    if module.latent_dim is None:
        return batch
    zs = []
    for t in range(batch.num_steps):
        zs.append(module.latent())
        module.observe_step(batch.dones[t])
    batch.latents = torch.stack(zs)
    return batch


# ----------------------------------------------------------------------------- every registered name
def test_registry_holds_every_baseline():
    assert set(BASELINES + ["ppo"]) <= set(names())


@pytest.mark.parametrize("name", names())
def test_compute_shape_device_and_no_grad(name):
    spec = state_spec()
    m = make(name, spec, **small_cfg(name))
    assert isinstance(m.episodic, bool)
    assert m.latent_dim is None or (isinstance(m.latent_dim, int) and m.latent_dim > 0)
    batch = rollout_latents(m, random_batch(spec))
    with torch.enable_grad():
        b = m.compute(batch)
    assert b.shape == (T, N) and b.dtype == torch.float32 and b.device == spec.device
    assert torch.isfinite(b).all()
    assert not b.requires_grad and b.grad_fn is None
    assert m.update(batch) is None  # C1: update returns nothing ...
    stats = m.metrics()  # ... and every diagnostic is a 0-d tensor on the batch device
    assert isinstance(stats, dict)
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and v.device == spec.device for v in stats.values())
    assert all(torch.isfinite(v) for v in stats.values())
    if isinstance(m, TrainedReward) and m.optimizer is not None:
        assert stats, f"{name} trains networks but reports no loss"
    if m.latent_dim is not None:
        z = m.latent()
        assert z.shape == (N, m.latent_dim) and z.device == spec.device


@pytest.mark.parametrize("name", names())
def test_image_observations_train_end_to_end(name):
    # rgb+depth only (no state), as the egocentric modes give them: the conv encoder is phi's
    # only input, so a trained method must move its image encoder's weights.
    spec = image_spec(state=False)
    m = make(name, spec, **small_cfg(name))
    convs = {n: p.clone() for n, p in m.named_parameters() if ".image.cnn." in n and p.requires_grad}
    for version in range(2):
        batch = rollout_latents(m, random_batch(spec, t=3, seed=version, version=version))
        assert batch.obs["rgb"].dtype == torch.uint8 and batch.obs["depth"].dtype == torch.int16
        b = m.compute(batch)
        assert b.shape == (3, 2) and torch.isfinite(b).all()
        m.update(batch)
    assert all(torch.isfinite(v) for v in m.metrics().values())
    if isinstance(m, TrainedReward) and m.optimizer is not None:
        moved = [n for n, p in m.named_parameters() if n in convs and not torch.equal(p, convs[n])]
        assert moved, f"{name}: no conv weight of its image encoder was trained"


@pytest.mark.parametrize("name", names())
def test_state_dict_round_trip_reproduces_next_bonus(name):
    spec = state_spec()
    torch.manual_seed(1)
    m1 = make(name, spec, **small_cfg(name))
    b1 = rollout_latents(m1, random_batch(spec, seed=1))
    m1.compute(b1)
    m1.update(b1)
    torch.manual_seed(2)  # a different initialisation, overwritten by the state dict
    m2 = make(name, spec, **small_cfg(name))
    m2.load_state_dict(copy.deepcopy(m1.state_dict()))
    for seed in (2, 3):  # rollout, bonus, update, then the next rollout's bonus
        b_a = rollout_latents(m1, random_batch(spec, seed=seed, version=seed))
        b_b = rollout_latents(m2, random_batch(spec, seed=seed, version=seed))
        if b_a.latents is not None:
            assert torch.equal(b_a.latents, b_b.latents)
        assert torch.equal(m1.compute(b_a), m2.compute(b_b))
        m1.update(b_a)
        m2.update(b_b)


@pytest.mark.parametrize("name", names())
def test_constructor_has_no_side_effects_on_the_global_rng(name):
    # The policy's initialisation (drawn from the global RNG after make) must not depend on the method.
    torch.manual_seed(3)
    before = torch.get_rng_state()
    a = make(name, state_spec(), **small_cfg(name))
    assert torch.equal(torch.get_rng_state(), before)
    torch.manual_seed(3)
    b = make(name, state_spec(), **small_cfg(name))  # seed=None: torch.initial_seed(), read not drawn
    for (k, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        if isinstance(pa, torch.Tensor):
            assert torch.equal(pa, pb), k


def test_unknown_name_lists_valid_names_and_closest():
    with pytest.raises(ValueError) as err:
        make("e3c", state_spec())
    msg = str(err.value)
    assert "'e3c'" in msg and "Did you mean 'e3b'" in msg
    for name in BASELINES:
        assert name in msg


@pytest.mark.parametrize("name", ["rle", "metra", "hilp"])
def test_latent_methods_need_the_policy_latents(name):
    spec = state_spec()
    m = make(name, spec, **small_cfg(name))
    with pytest.raises(ValueError, match="latents"):
        m.compute(random_batch(spec))


@pytest.mark.parametrize("name", ["rnd", "ride", "e3b"])
def test_bad_config_is_a_clear_error(name):
    with pytest.raises(ValueError, match="lr"):
        make(name, state_spec(), lr=-1.0)


@pytest.mark.gpu
@pytest.mark.parametrize("name", names())
def test_compute_and_update_on_cuda(name):
    spec = state_spec(n=8, device="cuda")
    m = make(name, spec, **small_cfg(name))
    m.update(rollout_latents(m, random_batch(spec, seed=1)))  # lazily built state (buffers, stats)
    m.compute(rollout_latents(m, random_batch(spec, seed=1)))
    batch = random_batch(spec, seed=2)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # any host sync in the rollout-time calls raises
    try:
        batch = rollout_latents(m, batch)
        b = m.compute(batch)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert b.shape == (T, 8) and b.device.type == "cuda" and torch.isfinite(b).all()
    m.update(batch)


# ----------------------------------------------------------------------------- behaviour per method
def constant_batch(spec, next_state: torch.Tensor, state: torch.Tensor | None = None, t=T, dones=None):
    """A rollout whose transitions are all (state -> next_state) for every env."""
    n = spec.num_envs
    nxt = next_state.expand(t, n, -1).clone()
    cur = nxt.clone() if state is None else state.expand(t, n, -1).clone()
    if dones is None:
        dones = torch.zeros(t, n, dtype=torch.bool)
    return RolloutBatch(
        {"state": cur},
        {"state": nxt},
        torch.zeros(t, n, A),
        torch.zeros(t, n),
        dones,
        torch.zeros(t, n, dtype=torch.bool),
    )


def test_rnd_bonus_of_a_repeated_state_falls_below_a_novel_one():
    spec = state_spec(n=8)
    m = make("rnd", spec, hidden=64, rep_dim=32, lr=1e-3, num_updates=20, batch_size=64, seed=0)
    m.compute(random_batch(spec, seed=0))  # observation statistics from a random rollout
    seen = torch.randn(D, generator=torch.Generator().manual_seed(5))
    novel = -seen
    before = m.compute(constant_batch(spec, seen)).mean()
    for _ in range(5):
        m.update(constant_batch(spec, seen))
    after_seen = m.compute(constant_batch(spec, seen)).mean()
    after_novel = m.compute(constant_batch(spec, novel)).mean()
    assert after_seen < 0.2 * before
    assert after_novel > 5 * after_seen


def test_rnd_observation_statistics_count_each_rollout_once():
    spec = state_spec(n=4)
    m = make("rnd", spec, **small_cfg("rnd"), seed=0)
    rms = m.obs_norms["state"].rms
    first = random_batch(spec, seed=0)
    m.compute(first)  # initialises the whitening from the first rollout
    m.update(first)  # ... which update() must not count a second time
    torch.testing.assert_close(rms.count, torch.tensor(T * 4 + 1e-4, dtype=torch.float64))
    torch.testing.assert_close(rms.mean, first.next_obs["state"].reshape(-1, D).mean(0), atol=1e-4, rtol=0)
    second = random_batch(spec, seed=1)
    m.compute(second)
    m.update(second)
    torch.testing.assert_close(rms.count, torch.tensor(2 * T * 4 + 1e-4, dtype=torch.float64))


def test_rle_latent_switches_every_switch_steps_and_at_episode_end():
    spec = state_spec(n=4)
    m = make("rle", spec, hidden=32, switch_steps=3, seed=0)
    z0 = m.latent()
    no = torch.zeros(4, dtype=torch.bool)
    m.observe_step(no)
    m.observe_step(torch.tensor([True, False, False, False]))
    z2 = m.latent()
    assert not torch.equal(z2[0], z0[0]) and torch.equal(z2[1:], z0[1:])  # episode end of env 0 only
    m.observe_step(no)  # third step: every env not just reset switches
    z3 = m.latent()
    assert torch.equal(z3[0], z2[0]) and (z3[1:] != z2[1:]).all()
    # the bonus is the projection of the normalised features of s' on the z the policy saw
    batch = rollout_latents(m, random_batch(spec))
    b = m.compute(batch)
    feat = m.features(batch.next_obs)
    torch.testing.assert_close(m.feature_rms.mean, feat.reshape(-1, feat.shape[-1]).mean(0), atol=1e-5, rtol=0)
    feat = (feat - m.feature_rms.mean) / (m.feature_rms.std + 1e-5)
    torch.testing.assert_close(b, (feat * batch.latents).sum(-1))
    m.update(batch)  # the first rollout is counted once
    torch.testing.assert_close(m.feature_rms.count, torch.tensor(T * 4 + 1e-4, dtype=torch.float64))


def test_ride_no_impact_for_a_no_op_and_count_discount_within_episode():
    spec = state_spec(n=2)
    m = make("ride", spec, hidden=32, seed=0)
    s = torch.randn(D)
    assert torch.all(m.compute(constant_batch(spec, s, state=s)) == 0)  # no-op: zero impact
    m2 = make("ride", spec, hidden=32, seed=0)
    s_next = s + 1.0
    dones = torch.zeros(T, 2, dtype=torch.bool)
    dones[2] = True  # episode ends after step 2: the count restarts
    b = m2.compute(constant_batch(spec, s_next, state=s, dones=dones))
    impact = b[0]
    expect = torch.tensor([1, 2, 3, 1, 2, 3], dtype=torch.float32).rsqrt()[:, None] * impact
    torch.testing.assert_close(b, expect)
    assert torch.all(impact > 0)


def test_e3b_bonus_falls_within_an_episode_and_recovers_after_it():
    spec = state_spec(n=3)
    m = make("e3b", spec, hidden=32, ridge=0.1, seed=0)
    s = torch.randn(D)
    dones = torch.zeros(T, 3, dtype=torch.bool)
    dones[3, 1] = True  # env 1's episode ends at step 3
    b = m.compute(constant_batch(spec, s, dones=dones))
    u = m.phi({"state": s[None]})[0].detach()
    q = u.square().sum() / 0.1  # u^T (lambda I)^-1 u
    steps = torch.arange(T, dtype=torch.float32)
    closed = q / (1 + steps * q)  # u^T (lambda I + t u u^T)^-1 u for a repeated u
    torch.testing.assert_close(b[:, 0], closed, rtol=1e-4, atol=1e-6)
    assert torch.all(b[1:, 0] < b[:-1, 0])
    torch.testing.assert_close(b[4, 1], b[0, 1])  # reset after the episode's last step
    # the episode state carries over to the next rollout
    b_next = m.compute(constant_batch(spec, s, dones=torch.zeros(T, 3, dtype=torch.bool)))
    torch.testing.assert_close(b_next[0, 0], q / (1 + T * q), rtol=1e-4, atol=1e-6)


def chain_batch(length=10, t=None, n=4, seed=0):
    """Toy chain: state i is one-hot(i) of width D_chain; every env walks 0 -> 1 -> ... (no dones)."""
    t = t or length - 1
    eye = torch.eye(length)
    starts = torch.zeros(n, dtype=torch.long)
    idx = starts[None] + torch.arange(t)[:, None]  # (t, n)
    obs, nxt = eye[idx], eye[idx + 1]
    return RolloutBatch(
        {"state": obs},
        {"state": nxt},
        torch.zeros(t, n, A),
        torch.zeros(t, n),
        torch.zeros(t, n, dtype=torch.bool),
        torch.zeros(t, n, dtype=torch.bool),
    )


def test_metra_constraint_holds_after_training_on_a_chain():
    length = 10
    spec = EnvSpec({"state": (length,)}, (A,), None, 4)
    m = make(
        "metra", spec, latent_dim=2, hidden=64, lr=1e-3, dual_lr=1e-2, num_updates=50, batch_size=36, seed=0
    )
    batch = chain_batch(length)
    z = torch.tensor([1.0, 0.0])
    batch.latents = z.expand(batch.num_steps, 4, 2).clone()
    for _ in range(8):
        m.update(batch)
    obs = {"state": torch.eye(length)}
    with torch.no_grad():
        phi = m.phi(obs)
    step = (phi[1:] - phi[:-1]).norm(dim=-1)
    assert step.max() < 1.05  # ||phi(s') - phi(s)|| <= 1 (within tolerance)
    b = m.compute(batch)
    assert b.mean() > 0.8  # and the directional reward goes to the constraint's edge
    assert float(m.dual_lam.detach()) > 0


def test_metra_and_hilp_skill_is_drawn_per_episode():
    spec = state_spec(n=3)
    for name in ("metra", "hilp"):
        m = make(name, spec, **SMALL, seed=0)
        z0 = m.latent()
        for _ in range(5):
            m.observe_step(torch.zeros(3, dtype=torch.bool))
        assert torch.equal(m.latent(), z0)
        m.observe_step(torch.tensor([False, True, False]))
        z1 = m.latent()
        assert torch.equal(z1[[0, 2]], z0[[0, 2]]) and not torch.equal(z1[1], z0[1])
        torch.testing.assert_close(z1.norm(dim=-1), torch.ones(3))  # unit-length skills
        m = make(name, spec, **SMALL, switch_steps=2, seed=0)
        z0 = m.latent()
        m.observe_step(torch.zeros(3, dtype=torch.bool))
        m.observe_step(torch.zeros(3, dtype=torch.bool))
        assert (m.latent() != z0).all()


def test_hilp_distances_grow_with_temporal_distance():
    length = 10
    spec = EnvSpec({"state": (length,)}, (A,), None, 4)
    m = make(
        "hilp", spec, latent_dim=8, hidden=64, lr=1e-2, num_updates=20, batch_size=64, target_tau=0.05, seed=0
    )
    batch = chain_batch(length)
    for _ in range(6):
        m.update(batch)
    with torch.no_grad():
        phi = m.phi1({"state": torch.eye(length)})
    d = (phi - phi[0]).norm(dim=-1)  # -V(s_0, s_k): about k steps
    assert 0.5 < d[1] < 1.5
    assert d[1] < d[3] < d[6] < d[9] and d[9] > 4


def test_hilp_episode_ends():
    dones = torch.tensor([[False, True], [True, False], [False, False]])
    torch.testing.assert_close(episode_ends(dones), torch.tensor([[1, 0], [1, 2], [2, 2]]))


def test_eme_bonus_is_scaled_displacement_and_metric_separates_rewards():
    spec = state_spec(n=8)
    m = make("eme", spec, hidden=64, lr=1e-3, num_updates=50, batch_size=64, seed=0)
    s = torch.randn(D)
    assert torch.all(m.compute(constant_batch(spec, s, state=s)) == 0)
    batch = random_batch(spec, seed=3)
    with torch.no_grad():
        z = m.phi(batch.obs)
        disp = (m.phi(batch.next_obs) - z).norm(dim=-1)
    b = m.compute(batch)
    assert torch.all(b >= disp - 1e-6) and torch.all(b <= m.max_scale * disp + 1e-6)
    # the scale is 1 + the ensemble's prediction variance, clipped to [1, M]: make the members disagree
    with torch.no_grad():
        m.ensemble.w2.mul_(torch.linspace(-40, 40, m.ensemble.w2.shape[0])[:, None, None])
        preds = m.ensemble(torch.cat([z.reshape(-1, z.shape[-1]), batch.actions.reshape(-1, A)], dim=-1))
    scale = (1 + preds.var(0, unbiased=False)).clamp(1, m.max_scale).reshape(b.shape)
    assert (scale > 1.5).any() and (scale < m.max_scale).any()
    torch.testing.assert_close(m.compute(batch), scale * disp)
    # rewards depend on the sign of the first state coordinate: the metric must separate the halves
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(16, 8, D, generator=g)
    reward = (obs[..., 0] > 0).float() * 2.0
    train = RolloutBatch(
        {"state": obs},
        {"state": obs + 0.01 * torch.randn(16, 8, D, generator=g)},
        torch.zeros(16, 8, A),
        reward,
        torch.zeros(16, 8, dtype=torch.bool),
        torch.zeros(16, 8, dtype=torch.bool),
    )
    for _ in range(6):
        m.update(train)
    with torch.no_grad():
        zz = m.phi({"state": obs.reshape(-1, D)})
    r = reward.reshape(-1)
    dist = torch.cdist(zz, zz)
    same = dist[r[:, None] == r[None, :]].mean()
    diff = dist[r[:, None] != r[None, :]].mean()
    assert diff > 1.5 * same


def test_apt_isolated_point_earns_more_than_a_clustered_one():
    spec = state_spec(n=8)
    m = make("apt", spec, hidden=32, knn_k=12, seed=0)
    g = torch.Generator().manual_seed(0)
    nxt = 0.01 * torch.randn(T, 8, D, generator=g)  # a tight cluster
    nxt[2, 5] = 10.0  # one isolated state
    batch = RolloutBatch(
        {"state": nxt.clone()},
        {"state": nxt},
        torch.zeros(T, 8, A),
        torch.zeros(T, 8),
        torch.zeros(T, 8, dtype=torch.bool),
        torch.zeros(T, 8, dtype=torch.bool),
    )
    b = m.compute(batch)
    others = torch.cat([b.reshape(-1)[: 2 * 8 + 5], b.reshape(-1)[2 * 8 + 6 :]])
    assert b[2, 5] > 2 * others.max()


def test_knn_excludes_self_and_subsamples_particles():
    y = torch.tensor([[0.0], [1.0], [3.0], [7.0]])
    gen = torch.Generator().manual_seed(0)
    torch.testing.assert_close(knn_mean_distance(y, 1, 100, gen), torch.tensor([1.0, 1.0, 2.0, 4.0]))
    torch.testing.assert_close(knn_mean_distance(y, 2, 100, gen), torch.tensor([2.0, 1.5, 2.5, 5.0]))
    big = torch.randn(500, 3, generator=gen)
    d = knn_mean_distance(big, 12, 64, gen)
    assert d.shape == (500,) and torch.all(d > 0)
    # the chunk size (1024 rows on the CPU, larger on an accelerator) does not change the values
    for chunk in (7, 100, 5000):
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        torch.testing.assert_close(knn_mean_distance(big, 12, 64, g1, chunk=chunk), knn_mean_distance(big, 12, 64, g2))
    from cvm_bench.devices import emulate_accelerator

    with emulate_accelerator():
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        torch.testing.assert_close(knn_mean_distance(big, 12, 64, g1), knn_mean_distance(big, 12, 64, g2, chunk=1024))


@pytest.mark.parametrize("name", ["e3b-pm", "apt-pm"])
def test_policy_mixture_variants_train_on_the_last_k_snapshots(name):
    spec = state_spec()
    m = make(name, spec, **SMALL, **PM_SMALL, mixture_k=2, seed=0)
    assert m.buffer is not None
    for version in range(4):
        m.update(random_batch(spec, seed=version, version=version))
    kept = m.buffer.versions()
    assert set(kept[kept >= 0].tolist()) == {2, 3}
    plain = make(name.removesuffix("-pm"), spec, **SMALL, seed=0)
    assert plain.buffer is None


def test_discrete_actions_are_supported():
    spec = state_spec(num_actions=4)
    for name in BASELINES:
        m = make(name, spec, **small_cfg(name))
        batch = rollout_latents(m, random_batch(spec))
        assert m.compute(batch).shape == (T, N)
        m.update(batch)


@pytest.mark.parametrize("bad, match", [
    ({"obs_shapes": {"state": (5,)}, "action_shape": (2,)}, r"EnvSpec, got dict"),
    (EnvSpec({}, (2,), None, 2), r"obs_shapes is empty"),
    (EnvSpec({"state": (0,)}, (2,), None, 2), r"obs_shapes\['state'\] = \(0,\).*empty observation"),
    (EnvSpec({"state": (5,)}, (0,), None, 2), r"action_shape = \(0,\).*empty continuous action"),
    (EnvSpec({"state": (5,)}, (), 0, 2), r"num_actions = 0.*empty discrete action"),
    (EnvSpec({"state": (5,)}, (2,), None, 0), r"num_envs must be >= 1, got 0"),
    (EnvSpec({"state": (5,)}, (2,), None, 2, domain="kitchen"), r"domain must be one of .*'kitchen'"),
])
@pytest.mark.parametrize("name", ["ppo", "cvm", "rnd"])
def test_make_refuses_a_bad_spec_naming_what_is_wrong(name, bad, match):
    with pytest.raises(ValueError, match=match):
        make(name, bad)


# ----------------------------------------------------------------------------- offline: score_trajectories
def _state_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, torch.Tensor):
            if not (isinstance(y, torch.Tensor) and x.shape == y.shape and torch.equal(x, y)):
                return False
        elif isinstance(x, dict):
            if not (isinstance(y, dict) and _state_equal(x, y)):
                return False
        elif isinstance(x, (list, tuple)):
            if len(x) != len(y) or not _state_equal(dict(enumerate(x)), dict(enumerate(y))):
                return False
        elif x != y:
            return False
    return True


@pytest.mark.parametrize("name", names())
def test_score_trajectories_is_per_trajectory_and_leaves_rollout_state(name):
    spec = state_spec()  # N = 3 envs; the dataset has M = 5 trajectories
    torch.manual_seed(0)
    m = make(name, spec, **small_cfg(name))
    warm = rollout_latents(m, random_batch(spec, seed=0))
    m.compute(warm)
    m.update(warm)
    before = copy.deepcopy(m.state_dict())
    traj = random_batch(EnvSpec(spec.obs_shapes, spec.action_shape, None, 5), t=7, seed=1, done_p=0.0)
    traj.terminated[4, 1] = True  # trajectory 1 ends at step 4; rows 5, 6 are padding
    if m.latent_dim is not None:
        traj.latents = torch.randn(7, 5, m.latent_dim, generator=torch.Generator().manual_seed(2))
    b = m.score_trajectories(traj)
    assert b.shape == (7, 5) and b.dtype == torch.float32 and torch.isfinite(b).all()
    assert torch.all(b[5:, 1] == 0)
    assert _state_equal(before, m.state_dict()), f"{name}: score_trajectories changed the module's state"
    if name.startswith("apt"):
        return  # APT's particles are all trajectories' states together
    # Each column is scored on its own: the first two trajectories alone give the same bonus.
    first = RolloutBatch({k: v[:, :2] for k, v in traj.obs.items()}, {k: v[:, :2] for k, v in traj.next_obs.items()},
                         traj.actions[:, :2], traj.rewards[:, :2], traj.terminated[:, :2], traj.truncated[:, :2],
                         latents=None if traj.latents is None else traj.latents[:, :2])
    torch.testing.assert_close(m.score_trajectories(first), b[:, :2], rtol=1e-5, atol=1e-6)


def test_e3b_trajectories_start_from_a_fresh_covariance():
    spec = state_spec(n=3)
    m = make("e3b", spec, hidden=32, ridge=0.1, seed=0)
    s = torch.randn(D)
    m.compute(constant_batch(spec, s))  # the rollout covariance has seen s six times
    traj = constant_batch(EnvSpec(spec.obs_shapes, spec.action_shape, None, 4), s)
    b = m.score_trajectories(traj)
    u = m.phi({"state": s[None]})[0].detach()
    q = u.square().sum() / 0.1
    closed = q / (1 + torch.arange(T, dtype=torch.float32) * q)  # from lambda I, not from the rollout's C
    torch.testing.assert_close(b, closed[:, None].expand(T, 4), rtol=1e-4, atol=1e-6)
