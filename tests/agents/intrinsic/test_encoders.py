"""CVM's encoder objectives (behavioral, dynamics, temporal) and the drift probe."""

from __future__ import annotations

import pytest
import torch

from cvm_bench.agents.intrinsic.encoders import (
    BehavioralEncoder,
    DriftProbe,
    DynamicsEncoder,
    TemporalDistanceEncoder,
)
from cvm_bench.agents.types import EnvSpec

STATE_SPEC = EnvSpec(obs_shapes={"state": (6,)}, action_shape=(2,), num_actions=None, num_envs=4)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------- encoder objectives


def fixed_sample(m: int = 512, rewarded: bool = True, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(m, 6, generator=g)
    a = torch.randn(m, 2, generator=g)
    nxt = s + 0.1 * torch.cat([a, a, a], dim=-1)  # actions move the state
    r = (s[:, 0] > 0).float() if rewarded else torch.zeros(m)
    return {"obs": {"state": s}, "next_obs": {"state": nxt}, "actions": a, "rewards": r}


class Trainer:
    """One Adam over an objective's trainable parameters: the steps CVM takes in ``update``."""

    def __init__(self, enc, lr):
        self.enc = enc
        self.opt = torch.optim.Adam(enc.trainable(), lr=lr)

    def step(self, sample, generator=None):
        loss, stats = self.enc.loss(sample, generator)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.enc.after_step()
        return {k: v.detach() for k, v in stats.items()}

    def __getattr__(self, name):  # phi, phi_target, loss, state_dict, ... of the objective
        return getattr(self.enc, name)


def test_behavioral_loss_decreases_on_fixed_batch():
    sample = fixed_sample(256)
    for var_coef, key in ((10.0, "encoder_loss"), (0.0, "metric_loss")):
        torch.manual_seed(0)
        enc = Trainer(BehavioralEncoder(STATE_SPEC, hidden=64, var_coef=var_coef), lr=1e-3)
        first = enc.step(sample, torch.Generator().manual_seed(0))[key]
        for k in range(1, 60):
            last = enc.step(sample, torch.Generator().manual_seed(k))[key]
        assert last < 0.6 * first, (var_coef, first, last)


def test_behavioral_target_is_c6_formula():
    torch.manual_seed(1)
    enc = Trainer(BehavioralEncoder(STATE_SPEC, hidden=32, gamma=0.9, var_coef=0.0), lr=3e-4)
    sample = fixed_sample(8)
    g = torch.Generator().manual_seed(5)
    perm = torch.randperm(8, generator=torch.Generator().manual_seed(5))
    loss, stats = enc.loss(sample, g)
    i, j = perm[:4], perm[4:]
    with torch.no_grad():
        z, zn = enc.phi(sample["obs"]), enc.phi_target(sample["next_obs"])
        y = (sample["rewards"][i] - sample["rewards"][j]).abs() + 0.9 * (zn[i] - zn[j]).norm(dim=-1)
        d = (z[i] - z[j]).norm(dim=-1)
    torch.testing.assert_close(stats["target_distance"], y.mean(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(loss, torch.nn.functional.huber_loss(d, y, delta=1.0), rtol=1e-4, atol=1e-6)


def test_behavioral_target_network_is_ema():
    torch.manual_seed(2)
    enc = Trainer(BehavioralEncoder(STATE_SPEC, hidden=32, tau=0.25), lr=1e-2)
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
        enc = Trainer(BehavioralEncoder(STATE_SPEC, hidden=64, tau=0.05, gamma=0.9, var_coef=var_coef), lr=1e-3)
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
    dyn = Trainer(DynamicsEncoder(STATE_SPEC, hidden=64), lr=1e-3)
    first = dyn.step(sample)["inverse_loss"]
    for _ in range(60):
        last = dyn.step(sample)["inverse_loss"]
    assert last < 0.5 * first
    disc = EnvSpec(obs_shapes={"state": (6,)}, action_shape=(), num_actions=3, num_envs=2)
    dd = Trainer(DynamicsEncoder(disc, hidden=32), lr=3e-4)
    out = dd.step({**sample, "actions": torch.randint(0, 3, (256,))})
    assert torch.isfinite(out["encoder_loss"])
    torch.manual_seed(5)
    tem = Trainer(TemporalDistanceEncoder(STATE_SPEC, hidden=64), lr=1e-3)
    for _ in range(100):
        st = tem.step(sample)
    with torch.no_grad():
        step = (tem.phi(sample["next_obs"]) - tem.phi(sample["obs"])).norm(dim=-1)
    assert st["pair_distance"] > 1.0  # spread grew from the ~0.1 of initialisation
    assert step.square().mean() < 1.5  # while adjacent states stay about 1 apart at most


def test_drift_probe_zero_when_frozen_positive_after_update():
    torch.manual_seed(6)
    enc = Trainer(BehavioralEncoder(STATE_SPEC, hidden=32), lr=1e-3)
    sample = fixed_sample()
    probe = DriftProbe(64)
    probe.capture(sample["obs"], sample["next_obs"], enc.phi, generator=torch.Generator().manual_seed(0))
    assert probe.drift(enc.phi) == 0.0
    frozen = Trainer(BehavioralEncoder(STATE_SPEC, hidden=32), lr=0.0)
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


def test_normalised_drift_ignores_the_latent_scale():
    """Fig. 11 across encoders: an encoder that only rescales its latents (x10) has raw drift but no normalised
    drift; two encoders that change in the same way at different scales have the same normalised drift."""
    torch.manual_seed(8)
    enc = Trainer(BehavioralEncoder(STATE_SPEC, hidden=32), lr=1e-3)
    sample = fixed_sample()
    probe = DriftProbe(64)
    probe.capture(sample["obs"], sample["next_obs"], enc.phi, generator=torch.Generator().manual_seed(0))
    phi = enc.phi

    def scaled(k):
        return lambda obs: k * phi(obs)

    raw, norm = probe.drifts(scaled(10.0))
    assert raw > 0.1 and norm < 1e-5
    assert probe.drifts(phi) == (0.0, 0.0) and torch.equal(probe.drifts(phi)[0], probe.drift(phi))
    big = DriftProbe(64)  # the same encoder at 100x the scale: 100x the raw drift, the same normalised one
    big.capture(sample["obs"], sample["next_obs"], scaled(100.0), generator=torch.Generator().manual_seed(0))
    enc.step(sample)
    raw, norm = probe.drifts(enc.phi)
    assert raw > 0 and 0 < norm <= 2.0
    raw_big, norm_big = big.drifts(scaled(100.0))
    torch.testing.assert_close(raw_big, 100 * raw, rtol=1e-4, atol=0)
    torch.testing.assert_close(norm_big, norm, rtol=1e-4, atol=1e-6)


def test_objective_state_roundtrip_gives_the_same_loss():
    torch.manual_seed(7)
    a = Trainer(BehavioralEncoder(STATE_SPEC, hidden=32), lr=1e-3)
    sample = fixed_sample()
    a.step(sample, torch.Generator().manual_seed(0))
    b = BehavioralEncoder(STATE_SPEC, hidden=32)
    b.load_state_dict(a.state_dict())  # phi and its EMA target
    la, _ = a.loss(sample, torch.Generator().manual_seed(1))
    lb, _ = b.loss(sample, torch.Generator().manual_seed(1))
    torch.testing.assert_close(la, lb, rtol=0, atol=0)
