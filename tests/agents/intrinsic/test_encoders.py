"""Encoders, policy-mixture buffer, behavioral loss, drift probe."""

from __future__ import annotations

import pytest
import torch

from cvm_bench.agents.types import EnvSpec
from cvm_bench.agents.intrinsic.encoders import (
    BehavioralEncoder,
    DriftProbe,
    DynamicsEncoder,
    PolicyMixtureBuffer,
    TemporalDistanceEncoder,
    encode_chunked,
    make_phi,
)
from cvm_bench.agents.types import RolloutBatch

STATE_SPEC = EnvSpec(obs_shapes={"state": (6,)}, action_shape=(2,), num_actions=None, num_envs=4)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Tiny matrices: intra-op threads only add synchronisation (badly so on a loaded CI box).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def state_batch(
    t: int, n: int, version: int, d: int = 6, a: int = 2, seed: int = 0, fill: float | None = None
):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(t, n, d, generator=g) if fill is None else torch.full((t, n, d), float(fill))
    nxt = obs + 0.1 * torch.randn(t, n, d, generator=g)
    return RolloutBatch(
        obs={"state": obs},
        next_obs={"state": nxt},
        actions=torch.randn(t, n, a, generator=g),
        rewards=torch.zeros(t, n),
        terminated=torch.zeros(t, n, dtype=torch.bool),
        truncated=torch.zeros(t, n, dtype=torch.bool),
        policy_version=version,
    )


# ----------------------------------------------------------------------------- make_phi


def test_make_phi_state_shapes_and_leading_dims():
    phi = make_phi(STATE_SPEC, latent_dim=32, hidden=64)
    x = torch.randn(5, 6)
    out = phi({"state": x})
    assert out.shape == (5, 32) and out.dtype == torch.float32
    out3 = phi({"state": x.reshape(5, 1, 6).expand(5, 3, 6)})
    assert out3.shape == (5, 3, 32)
    torch.testing.assert_close(out3[:, 1], out)


def test_make_phi_images_multi_camera_with_state():
    spec = EnvSpec(
        obs_shapes={"state": (7,), "rgb": (48, 40, 6), "depth": (48, 40, 2)},
        action_shape=(3,),
        num_actions=None,
        num_envs=2,
    )
    phi = make_phi(spec, latent_dim=16, hidden=32)
    g = torch.Generator().manual_seed(0)
    obs = {
        "state": torch.randn(3, 7, generator=g),
        "rgb": torch.randint(0, 256, (3, 48, 40, 6), dtype=torch.uint8, generator=g),
        "depth": torch.randint(0, 3000, (3, 48, 40, 2), dtype=torch.int16, generator=g),
    }
    z = phi(obs)
    assert z.shape == (3, 16) and torch.isfinite(z).all()
    # Every modality reaches the output.
    for key in ("state", "rgb", "depth"):
        alt = dict(obs)
        alt[key] = torch.zeros_like(obs[key])
        assert not torch.allclose(phi(alt), z), key


def test_make_phi_rgb_only_and_bad_inputs():
    spec = EnvSpec(obs_shapes={"rgb": (64, 64, 3)}, action_shape=(), num_actions=5, num_envs=2)
    phi = make_phi(spec)
    assert phi({"rgb": torch.zeros(2, 64, 64, 3, dtype=torch.uint8)}).shape == (2, 32)
    with pytest.raises(ValueError, match="rgb"):
        phi({"rgb": torch.zeros(2, 32, 64, 3, dtype=torch.uint8)})
    with pytest.raises(ValueError, match="pointcloud"):
        make_phi(EnvSpec(obs_shapes={"pointcloud": (10, 3)}, action_shape=(1,), num_actions=None, num_envs=1))


# ----------------------------------------------------------------------------- buffer


def test_buffer_evicts_snapshot_k_plus_1_and_samples_only_retained():
    buf = PolicyMixtureBuffer(1000, STATE_SPEC, K=4)
    for v in range(5):  # snapshots 0..4: snapshot 0 (the (K+1)-th back) must go
        buf.add(state_batch(8, 4, version=v, seed=v, fill=v))
    ver = buf.versions()
    assert set(ver[ver >= 0].tolist()) == {1, 2, 3, 4}
    assert len(buf) == 4 * 32
    s = buf.sample(4000, generator=torch.Generator().manual_seed(0))
    assert set(s["version"].tolist()) == {1, 2, 3, 4}
    # Rows stay aligned: obs of snapshot v were filled with v.
    torch.testing.assert_close(s["obs"]["state"][:, 0], s["version"].float())
    assert s["next_obs"]["state"].shape == (4000, 6) and s["actions"].shape == (4000, 2)
    assert s["rewards"].shape == (4000,) and s["dones"].dtype == torch.bool
    # Uniform mixture (Eq. 6, w_k = 1/K): each snapshot about a quarter of the draws.
    frac = torch.bincount(s["version"], minlength=5)[1:].float() / 4000
    assert torch.all((frac - 0.25).abs() < 0.04), frac


def test_buffer_mixture_weights_not_proportional_to_data_amount():
    buf = PolicyMixtureBuffer(10_000, STATE_SPEC, K=2, weights="exp", rho=0.25)
    buf.add(state_batch(50, 4, version=0, fill=0.0))  # 200 rows of snapshot 0
    buf.add(state_batch(2, 4, version=1, fill=1.0))  # 8 rows of snapshot 1 (newest)
    s = buf.sample(20_000, generator=torch.Generator().manual_seed(1))
    frac_newest = (s["version"] == 1).float().mean().item()
    assert abs(frac_newest - 0.8) < 0.02  # w = (1, 0.25) / 1.25
    w = buf.mixture_weights()
    torch.testing.assert_close(w, torch.tensor([0.8, 0.2]))


def test_buffer_ring_overwrites_oldest_and_state_roundtrip():
    buf = PolicyMixtureBuffer(50, STATE_SPEC, K=10)
    buf.add(state_batch(10, 4, version=0, fill=0.0))  # 40 rows
    buf.add(state_batch(5, 4, version=1, fill=1.0))  # 20 rows -> 10 of v0 overwritten
    ver = buf.versions()
    assert (ver == 0).sum() == 30 and (ver == 1).sum() == 20
    other = PolicyMixtureBuffer(50, STATE_SPEC, K=10)
    other.load_state_dict(buf.state_dict())
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = buf.sample(64, generator=g1), other.sample(64, generator=g2)
    torch.testing.assert_close(a["obs"]["state"], b["obs"]["state"])
    other.add(state_batch(1, 4, version=2, fill=2.0))
    assert other.newest_version == 2


def test_buffer_rejects_bad_input():
    with pytest.raises(ValueError, match="weights"):
        PolicyMixtureBuffer(10, STATE_SPEC, weights="linear")
    with pytest.raises(ValueError, match="K"):
        PolicyMixtureBuffer(10, STATE_SPEC, K=0)
    buf = PolicyMixtureBuffer(100, STATE_SPEC)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4)
    buf.add(state_batch(2, 4, version=3))
    with pytest.raises(ValueError, match="older"):
        buf.add(state_batch(2, 4, version=2))


# ----------------------------------------------------------------------------- encoder objectives


def fixed_sample(m: int = 512, rewarded: bool = True, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(m, 6, generator=g)
    a = torch.randn(m, 2, generator=g)
    nxt = s + 0.1 * torch.cat([a, a, a], dim=-1)  # actions move the state
    r = (s[:, 0] > 0).float() if rewarded else torch.zeros(m)
    return {"obs": {"state": s}, "next_obs": {"state": nxt}, "actions": a, "rewards": r}


def test_behavioral_loss_decreases_on_fixed_batch():
    sample = fixed_sample(256)
    for var_coef, key in ((10.0, "encoder_loss"), (0.0, "metric_loss")):
        torch.manual_seed(0)
        enc = BehavioralEncoder(STATE_SPEC, hidden=64, lr=1e-3, var_coef=var_coef)
        first = enc.step(sample, torch.Generator().manual_seed(0))[key]
        for k in range(1, 60):
            last = enc.step(sample, torch.Generator().manual_seed(k))[key]
        assert last < 0.6 * first, (var_coef, first, last)


def test_behavioral_target_is_c6_formula():
    torch.manual_seed(1)
    enc = BehavioralEncoder(STATE_SPEC, hidden=32, gamma=0.9, var_coef=0.0)
    sample = fixed_sample(8)
    g = torch.Generator().manual_seed(5)
    perm = torch.randperm(8, generator=torch.Generator().manual_seed(5))
    enc._generator = g
    loss, stats = enc.loss(sample)
    i, j = perm[:4], perm[4:]
    with torch.no_grad():
        z, zn = enc.phi(sample["obs"]), enc.phi_target(sample["next_obs"])
        y = (sample["rewards"][i] - sample["rewards"][j]).abs() + 0.9 * (zn[i] - zn[j]).norm(dim=-1)
        d = (z[i] - z[j]).norm(dim=-1)
    torch.testing.assert_close(stats["target_distance"], y.mean(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(loss, torch.nn.functional.huber_loss(d, y, delta=1.0), rtol=1e-4, atol=1e-6)


def test_behavioral_target_network_is_ema():
    torch.manual_seed(2)
    enc = BehavioralEncoder(STATE_SPEC, hidden=32, tau=0.25, lr=1e-2)
    before = [p.clone() for p in enc.phi_target.parameters()]
    enc.step(fixed_sample(), torch.Generator().manual_seed(0))
    for b, pt, po in zip(before, enc.phi_target.parameters(), enc.phi.parameters(), strict=True):
        torch.testing.assert_close(pt, 0.75 * b + 0.25 * po)


def _spread(enc, states):
    with torch.no_grad():
        z = enc.phi({"state": states})
    return torch.pdist(z).mean()


def test_reward_free_training_does_not_collapse():
    # r = 0: the bare C.6 objective contracts to phi = const; the variance floor prevents it.
    # (Accelerated schedule: lr 1e-3, tau 0.05, gamma 0.9, so 200 updates show the fixed point.)
    sample = fixed_sample(256, rewarded=False)
    states = sample["obs"]["state"][:128]
    spreads = {}
    for var_coef in (0.0, 10.0):
        torch.manual_seed(3)
        enc = BehavioralEncoder(STATE_SPEC, hidden=64, lr=1e-3, tau=0.05, gamma=0.9, var_coef=var_coef)
        s0 = _spread(enc, states)
        for k in range(200):
            enc.step(sample, torch.Generator().manual_seed(k))
        spreads[var_coef] = (s0, _spread(enc, states))
    s0, bare = spreads[0.0]
    assert bare < 0.45 * s0, spreads  # the failure mode is real
    s0, floored = spreads[10.0]
    assert floored > 3.0 * s0 and floored > 5 * bare, spreads
    with torch.no_grad():
        std = enc.phi({"state": states}).std(0)
    assert std.min() > 0.5, std


def test_dynamics_and_temporal_encoders_train():
    sample = fixed_sample(256)
    torch.manual_seed(4)
    dyn = DynamicsEncoder(STATE_SPEC, hidden=64, lr=1e-3)
    first = dyn.step(sample)["inverse_loss"]
    for _ in range(60):
        last = dyn.step(sample)["inverse_loss"]
    assert last < 0.5 * first
    disc = EnvSpec(obs_shapes={"state": (6,)}, action_shape=(), num_actions=3, num_envs=2)
    dd = DynamicsEncoder(disc, hidden=32)
    out = dd.step({**sample, "actions": torch.randint(0, 3, (256,))})
    assert torch.isfinite(out["encoder_loss"])
    torch.manual_seed(5)
    tem = TemporalDistanceEncoder(STATE_SPEC, hidden=64, lr=1e-3)
    for _ in range(100):
        st = tem.step(sample)
    with torch.no_grad():
        step = (tem.phi(sample["next_obs"]) - tem.phi(sample["obs"])).norm(dim=-1)
    assert st["pair_distance"] > 1.0  # spread grew from the ~0.1 of initialisation
    assert step.square().mean() < 1.5  # while adjacent states stay about 1 apart at most


def test_drift_probe_zero_when_frozen_positive_after_update():
    torch.manual_seed(6)
    enc = BehavioralEncoder(STATE_SPEC, hidden=32, lr=1e-3)
    sample = fixed_sample()
    probe = DriftProbe(64)
    probe.capture(sample["obs"], sample["next_obs"], enc.phi, generator=torch.Generator().manual_seed(0))
    assert probe.drift(enc.phi) == 0.0
    frozen = BehavioralEncoder(STATE_SPEC, hidden=32, lr=0.0)
    frozen.load_state_dict(enc.state_dict())
    frozen.step(sample)
    assert probe.drift(frozen.phi) == 0.0
    enc.step(sample)
    assert probe.drift(enc.phi) > 0.0
    other = DriftProbe(64)
    other.load_state_dict(probe.state_dict())
    torch.testing.assert_close(other.drift(enc.phi), probe.drift(enc.phi))
    with pytest.raises(ValueError, match="capture"):
        DriftProbe(4).drift(enc.phi)


def test_encoder_state_roundtrip_includes_optimizer():
    torch.manual_seed(7)
    a = BehavioralEncoder(STATE_SPEC, hidden=32, lr=1e-3)
    sample = fixed_sample()
    a.step(sample, torch.Generator().manual_seed(0))
    b = BehavioralEncoder(STATE_SPEC, hidden=32, lr=1e-3)
    b.load_state_dict(a.state_dict())
    sa = a.step(sample, torch.Generator().manual_seed(1))
    sb = b.step(sample, torch.Generator().manual_seed(1))
    torch.testing.assert_close(sa["encoder_loss"], sb["encoder_loss"])
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pa, pb)


def test_encode_chunked_matches_one_pass():
    phi = make_phi(STATE_SPEC, latent_dim=8, hidden=16)
    x = {"state": torch.randn(37, 6)}
    with torch.no_grad():
        torch.testing.assert_close(encode_chunked(phi, x, chunk=10), phi(x))
