"""CVMBonus maths (App. C.6, Eq. 11/12, Prop. 3, Lemma 1) and the registered cvm modules."""

from __future__ import annotations

import io
import math

import pytest
import torch

from cvm_bench.agents.intrinsic import make
from cvm_bench.agents.intrinsic import names as registry_names
from cvm_bench.agents.intrinsic.covariance import CVMBonus
from cvm_bench.agents.intrinsic.cvm import CVM
from cvm_bench.agents.intrinsic.encoders import BehavioralEncoder, DynamicsEncoder, TemporalDistanceEncoder
from cvm_bench.agents.types import EnvSpec, RolloutBatch

F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def reference_ema(U: torch.Tensor, beta: float, ridge: float, exact: bool = False):
    """Per-env reference straight from C.6 with explicit matrices and slogdet (Eq. 11), float64.

    U: (T, N, d). Returns bonuses (T, N) by Eq. 11 and the final Sigma (N, d, d).
    """
    t_steps, n, d = U.shape
    eye = torch.eye(d, dtype=F64)
    out = torch.zeros(t_steps, n, dtype=F64)
    sig = []
    for i in range(n):
        raw = torch.zeros(d, d, dtype=F64)
        for t in range(t_steps):
            u = U[t, i].to(F64)
            prev = raw + ridge * eye
            out[t, i] = torch.linalg.slogdet(prev + torch.outer(u, u))[1] - torch.linalg.slogdet(prev)[1]
            raw = raw + torch.outer(u, u) if exact else (1 - beta) * raw + beta * torch.outer(u, u)
        sig.append(raw + ridge * eye)
    return out, torch.stack(sig)


def rand_u(t, n, d, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    # Anisotropic displacements so the covariance is far from isotropic.
    return torch.randn(t, n, d, generator=g, dtype=F64) * torch.linspace(0.05, 2.0, d, dtype=F64) * scale


@pytest.mark.parametrize("beta", [0.01, 0.3])
def test_eq12_equals_eq11_slogdet_float64(beta):
    U = rand_u(60, 3, 5, seed=1)
    cvm = CVMBonus(5, beta=beta, ridge=1e-3, num_envs=3, dtype=F64)
    got = cvm.scan(U)
    ref, sig = reference_ema(U, beta, 1e-3)
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(cvm.covariance(), sig, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(cvm.logdet(), torch.linalg.slogdet(sig)[1], rtol=1e-10, atol=1e-10)
    # First step: Sigma_0 = ridge * I, so b_1 = log(1 + |u|^2 / ridge).
    torch.testing.assert_close(got[0], torch.log1p(U[0].square().sum(-1) / 1e-3))


def test_float32_matches_float64_reference():
    U = rand_u(80, 4, 32, seed=2)
    got = CVMBonus(32, num_envs=4).scan(U.float())
    assert got.dtype == torch.float32
    ref, _ = reference_ema(U, 0.01, 1e-3)
    torch.testing.assert_close(got.double(), ref, rtol=2e-4, atol=2e-4)


def test_proposition3_telescoping_exact_mode():
    U = rand_u(500, 3, 8, seed=3, scale=0.3)
    cvm = CVMBonus(8, ridge=1e-3, mode="exact", num_envs=3, dtype=F64)
    total = cvm.scan(U).sum(0)
    sigma_t = 1e-3 * torch.eye(8, dtype=F64) + torch.einsum("tni,tnj->nij", U, U)
    expected = torch.linalg.slogdet(sigma_t)[1] - 8 * math.log(1e-3)
    torch.testing.assert_close(total, expected, rtol=1e-6, atol=0.0)
    torch.testing.assert_close(cvm.logdet() - cvm.logdet0(), expected, rtol=1e-9, atol=0.0)
    # The EMA estimator does NOT telescope (a test that would pass for either is no test).
    ema = CVMBonus(8, ridge=1e-3, mode="ema", num_envs=3, dtype=F64)
    assert not torch.allclose(ema.scan(U).sum(0), expected, rtol=1e-2)


def test_per_env_streams_are_independent():
    U = rand_u(40, 6, 4, seed=4)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    a = CVMBonus(4, num_envs=6, dtype=F64).scan(U)
    b = CVMBonus(4, num_envs=6, dtype=F64).scan(U[:, perm])
    torch.testing.assert_close(b, a[:, perm], rtol=0, atol=0)
    # Changing env 0's stream leaves the others untouched.
    U2 = U.clone()
    U2[:, 0] *= 3.0
    c = CVMBonus(4, num_envs=6, dtype=F64).scan(U2)
    torch.testing.assert_close(c[:, 1:], a[:, 1:], rtol=0, atol=0)
    assert not torch.allclose(c[:, 0], a[:, 0])


@pytest.mark.parametrize("mode", ["ema", "exact"])
def test_shared_semantics(mode):
    n, d, beta, ridge = 5, 4, 0.1, 1e-3
    U = rand_u(30, n, d, seed=5)
    cvm = CVMBonus(d, beta=beta, ridge=ridge, mode=mode, share="shared", num_envs=n, dtype=F64)
    got = cvm.scan(U)
    raw = torch.zeros(d, d, dtype=F64)
    eye = torch.eye(d, dtype=F64)
    for t in range(U.shape[0]):
        prev = raw + ridge * eye
        for i in range(n):  # every env of the step against the same Sigma_{t-1}
            u = U[t, i]
            ref = torch.linalg.slogdet(prev + torch.outer(u, u))[1] - torch.linalg.slogdet(prev)[1]
            torch.testing.assert_close(got[t, i], ref, rtol=1e-9, atol=1e-10)
        mean_outer = torch.einsum("ni,nj->ij", U[t], U[t]) / n
        raw = (1 - beta) * raw + beta * mean_outer if mode == "ema" else raw + mean_outer
    torch.testing.assert_close(cvm.covariance()[0], raw + ridge * eye, rtol=1e-12, atol=1e-14)
    assert cvm.logdet().shape == (1,)
    # Identical displacements in one step get identical bonuses (same previous Sigma).
    same = CVMBonus(d, share="shared", num_envs=n, dtype=F64)
    same.bonus(U[0])
    b = same.bonus(U[1, :1].expand(n, d))
    assert torch.all(b == b[0])


def test_lemma1_low_variance_direction_earns_more():
    n, d = 3, 4
    cvm = CVMBonus(d, beta=0.05, num_envs=n)
    g = torch.Generator().manual_seed(6)
    # History: large motion along e0, small along e1 (e2, e3 small too).
    scales = torch.tensor([2.0, 0.1, 0.1, 0.1])
    cvm.scan(torch.randn(300, n, d, generator=g) * scales)
    e = torch.eye(d)
    high = cvm.covariance().clone()
    b_high = CVMBonus(d, num_envs=n)
    b_low = CVMBonus(d, num_envs=n)
    b_high.sigma_raw.copy_(cvm.sigma_raw)
    b_low.sigma_raw.copy_(cvm.sigma_raw)
    step = 0.5
    bh = b_high.bonus((step * e[0]).expand(n, d).contiguous())
    bl = b_low.bonus((step * e[1]).expand(n, d).contiguous())
    assert torch.all(bl > bh + 1.0), (bl, bh)
    # Eq. 13: u^T Sigma^-1 u = sum alpha_i^2 / lambda_i.
    lam, q = torch.linalg.eigh(high[0].double())
    u = step * e[1].double()
    alpha = q.T @ u
    torch.testing.assert_close(
        bl[0].double(), torch.log1p((alpha.square() / lam).sum()), rtol=1e-4, atol=1e-4
    )


@pytest.mark.parametrize("share", ["per_env", "shared"])
def test_scan_equals_repeated_calls(share):
    U = rand_u(25, 4, 6, seed=7).float()
    a = CVMBonus(6, num_envs=4, share=share)
    b = CVMBonus(6, num_envs=4, share=share)
    sa = a.scan(U)
    sb = torch.stack([b.bonus(U[t]) for t in range(U.shape[0])])
    torch.testing.assert_close(sa, sb, rtol=0, atol=0)
    torch.testing.assert_close(a.sigma_raw, b.sigma_raw, rtol=0, atol=0)


def test_scan_episodic_resets_equal_manual_resets():
    U = rand_u(30, 4, 3, seed=8)
    g = torch.Generator().manual_seed(9)
    dones = torch.rand(30, 4, generator=g) < 0.15
    dones[5, 2] = True
    ep = CVMBonus(3, beta=0.2, num_envs=4, episodic=True, dtype=F64)
    got = ep.scan(U, dones)
    man = CVMBonus(3, beta=0.2, num_envs=4, episodic=True, dtype=F64)
    ref = []
    for t in range(30):
        ref.append(man.bonus(U[t]))
        man.reset(dones[t])
    torch.testing.assert_close(got, torch.stack(ref), rtol=0, atol=0)
    # After a reset the next bonus is against ridge * I again.
    torch.testing.assert_close(got[6, 2], torch.log1p(U[6, 2].square().sum() / 1e-3))
    # Non-episodic ignores dones.
    plain = CVMBonus(3, beta=0.2, num_envs=4, dtype=F64)
    assert not torch.allclose(plain.scan(U, dones)[6, 2], got[6, 2])


def test_finite_for_zero_huge_and_long_streams():
    n, d = 4, 32
    cvm = CVMBonus(d, num_envs=n)
    zero = cvm.bonus(torch.zeros(n, d))
    assert torch.all(zero == 0)
    g = torch.Generator().manual_seed(10)
    # |u| = 1e6, rank-deficient history (two directions), then tiny and zero steps.
    dirs = torch.randn(2, d, generator=g)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    huge = (dirs[torch.randint(0, 2, (200, n), generator=g)] * 1e6).float()
    b = cvm.scan(huge)
    assert torch.isfinite(b).all() and torch.isfinite(cvm.logdet()).all()
    small = cvm.scan(torch.randn(50, n, d, generator=g) * 1e-4)
    assert torch.isfinite(small).all()
    assert torch.isfinite(cvm.bonus(torch.zeros(n, d))).all()
    # Exact mode with huge steps grows Sigma without bound: still finite in float32.
    ex = CVMBonus(d, mode="exact", num_envs=n)
    assert torch.isfinite(ex.scan(huge)).all() and torch.isfinite(ex.logdet()).all()


def test_long_stream_stays_finite_and_bounded():
    # 10k EMA steps of a (non-stationary) stream; beyond ~1/beta * log(1/eps) steps the EMA
    # forgets its start, so this covers the state of an arbitrarily long run.
    n, d = 2, 32
    cvm = CVMBonus(d, num_envs=n, validate=False)
    g = torch.Generator().manual_seed(11)
    for k in range(10):
        scale = 10.0 ** ((k % 7) - 3)
        b = cvm.scan(torch.randn(1000, n, d, generator=g) * scale)
        assert torch.isfinite(b).all()
    assert torch.isfinite(cvm.logdet()).all()
    assert int(cvm.steps[0]) == 10_000


def test_non_finite_raises_and_leaves_state():
    cvm = CVMBonus(3, num_envs=4)
    cvm.bonus(torch.ones(4, 3))
    before = cvm.state_dict()
    u = torch.ones(4, 3)
    u[1, 0] = float("nan")
    u[3, 2] = float("inf")
    with pytest.raises(ValueError, match=r"env indices \[1, 3\]"):
        cvm.bonus(u)
    U = torch.ones(5, 4, 3)
    U[4, 2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"env indices \[2\] at steps \[4\]"):
        cvm.scan(U)
    for k, v in cvm.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)


def test_state_dict_roundtrip_and_reset():
    U = rand_u(20, 3, 4, seed=12).float()
    a = CVMBonus(4, num_envs=3)
    a.scan(U)
    b = CVMBonus(4, num_envs=3)
    b.load_state_dict(a.state_dict())
    nxt = rand_u(5, 3, 4, seed=13).float()
    torch.testing.assert_close(a.scan(nxt), b.scan(nxt), rtol=0, atol=0)
    a.reset(torch.tensor([False, True, False]))
    assert torch.all(a.sigma_raw[1] == 0) and a.sigma_raw[0].abs().sum() > 0
    torch.testing.assert_close(a.logdet()[1], torch.tensor(4 * math.log(1e-3)))
    a.reset()
    assert torch.all(a.sigma_raw == 0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="mode"):
        CVMBonus(3, mode="window")
    with pytest.raises(ValueError, match="share"):
        CVMBonus(3, share="global")
    with pytest.raises(ValueError, match="beta"):
        CVMBonus(3, beta=0.0)
    with pytest.raises(ValueError, match="ridge"):
        CVMBonus(3, ridge=0.0)
    with pytest.raises(ValueError, match="episodic"):
        CVMBonus(3, share="shared", episodic=True)
    with pytest.raises(ValueError, match="num_envs=2"):
        CVMBonus(3, num_envs=2).bonus(torch.zeros(3, 3))


# ----------------------------------------------------------------------------- registered modules

SPEC = EnvSpec(obs_shapes={"state": (4,)}, action_shape=(2,), num_actions=None, num_envs=3)
SMALL = {"hidden": 32, "batch_size": 32, "probe_size": 16}


def walk_batch(t=8, n=3, version=0, seed=0, latents=None, reward=0.0):
    """A random walk in the first two state dims (actions are the steps); (T, N) time-major."""
    g = torch.Generator().manual_seed(seed)
    actions = 0.3 * torch.randn(t, n, 2, generator=g)
    start = torch.randn(n, 4, generator=g)
    steps = torch.cat([actions, torch.zeros(t, n, 2)], dim=-1)
    traj = start + torch.cat([torch.zeros(1, n, 4), steps.cumsum(0)], dim=0)  # (T+1, N, 4)
    done = torch.zeros(t, n, dtype=torch.bool)
    done[t // 2, 0] = True
    return RolloutBatch(
        obs={"state": traj[:-1]},
        next_obs={"state": traj[1:]},
        actions=actions,
        rewards=torch.full((t, n), reward),
        terminated=done,
        truncated=torch.zeros(t, n, dtype=torch.bool),
        latents=latents,
        policy_version=version,
    )


def test_make_cvm_compute_is_frozen_encoder_then_scan():
    torch.manual_seed(0)
    mod = make("cvm", SPEC, **SMALL)
    assert isinstance(mod, CVM) and mod.latent_dim is None and mod.phi_dim == 32
    batch = walk_batch()
    params = [p.clone() for p in mod.parameters()]
    ref = CVMBonus(32, beta=0.01, ridge=1e-3, num_envs=3)
    with torch.no_grad():
        dphi = mod.phi(batch.next_obs) - mod.phi(batch.obs)
    b = mod.compute(batch)
    assert b.shape == (8, 3) and b.dtype == torch.float32
    torch.testing.assert_close(b, ref.scan(dphi), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(mod.cov.sigma_raw, ref.sigma_raw, rtol=1e-6, atol=1e-8)
    for p, q in zip(params, mod.parameters(), strict=True):  # encoder frozen in compute
        assert torch.equal(p, q)
    # Stateful: the same rollout again earns a different (smaller) bonus.
    assert (mod.compute(batch).sum() < b.sum()).item()


def test_update_trains_encoder_and_reports_metrics():
    torch.manual_seed(1)
    mod = make("cvm", SPEC, **SMALL)
    batch = walk_batch()
    mod.compute(batch)
    before = [p.clone() for p in mod.phi.parameters()]
    assert mod.update(batch) is None  # C1: diagnostics only through metrics()
    stats = mod.metrics()
    for key in ("logdet", "logdet_growth", "drift", "drift_normalized", "encoder_loss", "metric_loss", "var_loss"):
        assert isinstance(stats[key], torch.Tensor) and stats[key].dim() == 0, key
    assert stats["drift"] > 0.0  # the encoder moved; the probe was taken before the update
    assert stats["logdet_growth"] > 0.0
    assert any(not torch.equal(p, q) for p, q in zip(before, mod.phi.parameters(), strict=True))
    m = mod.metrics()
    assert set(m) >= {"logdet", "logdet_growth", "drift"} and all(v.dim() == 0 for v in m.values())
    # Frozen encoder (lr = 0): drift is exactly zero.
    frozen = make("cvm", SPEC, lr=0.0, **SMALL)
    frozen.compute(batch)
    frozen.update(batch)
    assert frozen.metrics()["drift"] == 0.0
    frozen.update(walk_batch(version=1, seed=1))
    assert frozen.metrics()["drift"] == 0.0


def test_encoder_steps_per_update_are_the_baselines_budget_and_a_kwarg():
    """Each update takes num_updates encoder steps (default 16, as every baseline's encoder; Table 8's "one
    update per policy update" as one step per PPO iteration left a 10M-step run with 153 in all); the loss
    reported is their mean; a bad count is refused by name."""
    batch = walk_batch()
    for name in ("cvm", "cvm-dyn", "cvm-tem"):
        counts = {}
        for n in (None, 1, 3):
            mod = make(name, SPEC, **SMALL, **({} if n is None else {"num_updates": n}))
            mod.compute(batch)
            mod.update(batch)
            mod.update(walk_batch(version=1, seed=1))
            counts[n] = [int(s["step"]) for s in mod.optimizer.state_dict()["state"].values()]
        assert set(counts[None]) == {32} and set(counts[1]) == {2} and set(counts[3]) == {6}, (name, counts)
    one, three = make("cvm", SPEC, **SMALL, num_updates=1, seed=3), make("cvm", SPEC, **SMALL, num_updates=3, seed=3)
    for mod in (one, three):
        mod.compute(batch)
        mod.update(batch)
    assert one.metrics()["encoder_loss"] != three.metrics()["encoder_loss"]  # more steps, another mean loss
    for bad in (0, -2, 1.5, True, "16"):
        with pytest.raises(ValueError, match=f"num_updates .* got {bad!r}"):
            make("cvm", SPEC, **SMALL, num_updates=bad)


def test_mixture_buffer_keeps_last_k_snapshots_and_nopm_only_current():
    torch.manual_seed(2)
    pm = make("cvm", SPEC, K=2, **SMALL)
    nopm = make("cvm-nopm", SPEC, **SMALL)
    for v in range(4):
        b = walk_batch(version=v, seed=v)
        for mod in (pm, nopm):
            mod.compute(b)
            mod.update(b)
    ver = pm.buffer.versions()
    assert set(ver[ver >= 0].tolist()) == {2, 3}
    ver = nopm.buffer.versions()
    assert set(ver[ver >= 0].tolist()) == {3}


def test_state_dict_roundtrip_resumes_identically():
    torch.manual_seed(3)
    a = make("cvm", SPEC, **SMALL)
    for v in range(2):
        b = walk_batch(version=v, seed=v)
        a.compute(b)
        a.update(b)
    c = make("cvm", SPEC, **SMALL)
    blob = io.BytesIO()
    torch.save(a.state_dict(), blob)  # as a checkpoint file would hold it
    blob.seek(0)
    c.load_state_dict(torch.load(blob, weights_only=True))
    nxt = walk_batch(version=2, seed=9)
    torch.testing.assert_close(a.compute(nxt), c.compute(nxt), rtol=0, atol=0)
    a.update(nxt)
    c.update(nxt)
    ma, mc = a.metrics(), c.metrics()
    assert set(ma) == set(mc) and all(torch.equal(ma[k], mc[k]) for k in ma)


@pytest.mark.parametrize("name", ["cvm-exact", "cvm-dyn", "cvm-tem", "cvm-ld"])
def test_ablations_run(name):
    torch.manual_seed(4)
    mod = make(name, SPEC, **SMALL)
    batch = walk_batch()
    b = mod.compute(batch)
    assert b.shape == (8, 3) and torch.isfinite(b).all()
    mod.update(batch)
    stats = mod.metrics()
    assert stats["drift"] > 0 and "logdet_growth" in stats
    if name == "cvm-ld":
        with torch.no_grad():
            dphi = mod.phi(batch.next_obs) - mod.phi(batch.obs)
        torch.testing.assert_close(mod.compute(batch), dphi.norm(dim=-1))
    if name == "cvm-exact":
        assert mod.cov.mode == "exact"
    kind = {"cvm-dyn": DynamicsEncoder, "cvm-tem": TemporalDistanceEncoder}.get(name, BehavioralEncoder)
    assert isinstance(mod.encoder, kind)


def test_cvm_ds_declares_latent_and_uses_batch_latents():
    torch.manual_seed(5)
    mod = make("cvm-ds", SPEC, latent_dim=8, **SMALL)
    assert mod.latent_dim == 8
    z = mod.latent().clone()
    assert z.shape == (3, 8)
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(3))
    mod.observe_step(torch.tensor([False, True, False]))
    z2 = mod.latent()
    assert torch.equal(z2[0], z[0]) and torch.equal(z2[2], z[2]) and not torch.equal(z2[1], z[1])
    lat = z2.expand(8, 3, 8).contiguous()
    batch = walk_batch(latents=lat)
    with torch.no_grad():
        dphi = mod.phi(batch.next_obs) - mod.phi(batch.obs)
    torch.testing.assert_close(mod.compute(batch), (dphi * lat).sum(-1))
    with pytest.raises(ValueError, match="latents"):
        mod.compute(walk_batch())


def test_overrides_and_unknown_names():
    mod = make("cvm", SPEC, beta=0.2, K=3, ridge=1e-2, latent_dim=8, **SMALL)
    assert (mod.cov.beta, mod.buffer.K, mod.cov.ridge, mod.phi_dim) == (0.2, 3, 1e-2, 8)
    names = set(registry_names())
    assert {"cvm", "cvm-exact", "cvm-nopm", "cvm-dyn", "cvm-tem", "cvm-ld", "cvm-ds"} <= names
    with pytest.raises(ValueError, match=r"cvm-typo.*Did you mean 'cvm-tem'\?.*Valid names: .*cvm-exact"):
        make("cvm-typo", SPEC)
    with pytest.raises(ValueError, match="encoder must be one of"):
        make("cvm", SPEC, encoder="vae")
    with pytest.raises(ValueError, match="bonus must be one of"):
        make("cvm", SPEC, bonus="rnd")


def test_episodic_variant_resets_at_dones():
    torch.manual_seed(6)
    mod = make("cvm", SPEC, episodic=True, **SMALL)
    batch = walk_batch()
    b = mod.compute(batch)
    with torch.no_grad():
        dphi = mod.phi(batch.next_obs) - mod.phi(batch.obs)
    # Env 0 finished at step 4, so step 5 is scored against ridge * I.
    torch.testing.assert_close(b[5, 0], torch.log1p(dphi[5, 0].square().sum() / 1e-3))


def test_reward_free_module_keeps_latent_spread():
    # Zero extrinsic reward, default objective (variance floor on): phi spreads out
    # instead of contracting to the constant fixed point of the r = 0 bisimulation target.
    torch.manual_seed(7)
    mod = make("cvm", SPEC, hidden=32, batch_size=64, probe_size=16, lr=1e-3)
    states = torch.randn(128, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        std0 = mod.phi({"state": states}).std(0).mean()
    for v in range(40):
        b = walk_batch(t=16, version=v, seed=v, reward=0.0)
        mod.compute(b)
        mod.update(b)
    stats = mod.metrics()
    with torch.no_grad():
        std = mod.phi({"state": states}).std(0)
    assert std.mean() > 2 * std0 and std.min() > 0.1, (std0, std)
    assert stats["logdet_growth"] > 0


def test_image_observations_end_to_end():
    # rgb (2 cameras, uint8) + state through the CNN encoder, the uint8 buffer and the drift probe.
    spec = EnvSpec(
        obs_shapes={"state": (3,), "rgb": (36, 36, 6)}, action_shape=(2,), num_actions=None, num_envs=2
    )
    torch.manual_seed(8)
    mod = make("cvm", spec, hidden=16, batch_size=8, probe_size=4, buffer_capacity=64)
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (5, 2, 36, 36, 6), dtype=torch.uint8, generator=g)
    state = torch.randn(5, 2, 3, generator=g)
    batch = RolloutBatch(
        obs={"state": state[:-1], "rgb": rgb[:-1]},
        next_obs={"state": state[1:], "rgb": rgb[1:]},
        actions=torch.randn(4, 2, 2, generator=g),
        rewards=torch.zeros(4, 2),
        terminated=torch.zeros(4, 2, dtype=torch.bool),
        truncated=torch.zeros(4, 2, dtype=torch.bool),
    )
    b = mod.compute(batch)
    assert b.shape == (4, 2) and torch.isfinite(b).all() and (b > 0).all()
    mod.update(batch)
    assert mod.metrics()["drift"] > 0
    assert mod.buffer.sample(3)["obs"]["rgb"].dtype == torch.uint8


def test_score_trajectories_telescopes_per_trajectory_in_exact_mode():
    # Offline regime: Sigma runs along each trajectory from ridge * I; in exact mode a trajectory's
    # bonuses sum to log det(ridge I + sum_t dphi dphi^T) - d log ridge (Prop. 3), per trajectory.
    torch.manual_seed(9)
    mod = make("cvm-exact", SPEC, latent_dim=6, dtype="float64", **SMALL)
    warm = walk_batch()
    mod.compute(warm)
    mod.update(warm)
    cov_before = mod.cov.sigma_raw.clone()
    m_traj, t = 5, 12  # M = 5 trajectories != num_envs = 3
    traj = walk_batch(t=t, n=m_traj, seed=3)
    traj.terminated[:] = False
    traj.terminated[7, 2] = True  # trajectory 2 has 8 steps, then padding
    b = mod.score_trajectories(traj)
    assert b.shape == (t, m_traj) and torch.all(b[8:, 2] == 0)
    with torch.no_grad():
        dphi = (mod.phi(traj.next_obs) - mod.phi(traj.obs)).double()  # (T, M, d)
    for i in range(m_traj):
        steps = 8 if i == 2 else t
        u = dphi[:steps, i]
        expected = torch.linalg.slogdet(1e-3 * torch.eye(6, dtype=F64) + u.T @ u)[1] - 6 * math.log(1e-3)
        torch.testing.assert_close(b[:steps, i].double().sum(), expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(mod.cov.sigma_raw, cov_before, rtol=0, atol=0)  # rollout Sigma untouched
    # The rollout's compute instead continues from the carried-over covariance: a different number.
    assert not torch.allclose(mod.compute(walk_batch(t=12, seed=3)).sum(0).double(), b[:, :3].double().sum(0))


def test_non_finite_input_is_left_out_and_counted_without_a_host_read():
    """validate="report" (what every non-CPU device does): no raise, no host read; the non-finite env steps get
    bonus 0 and leave their env's Sigma as it was; the others are exactly what a clean call gives."""
    torch.manual_seed(0)
    n, d = 3, 4
    U = torch.randn(5, n, d)
    bad = U.clone()
    bad[2, 1, 0] = float("nan")
    bad[4, 2, 3] = float("inf")
    rep = CVMBonus(d, num_envs=n, validate="report")
    out = rep.scan(bad)
    assert int(rep.nonfinite_inputs) == 2 and torch.isfinite(out).all()
    assert out[2, 1] == 0 and out[4, 2] == 0
    # env 0 never saw a bad step: bit-identical to a clean scan
    clean = CVMBonus(d, num_envs=n, validate=True)
    ref = clean.scan(U)
    assert torch.equal(out[:, 0], ref[:, 0]) and torch.equal(rep.sigma_raw[0], clean.sigma_raw[0])
    # env 1: its Sigma skipped step 2 exactly
    skip = CVMBonus(d, num_envs=1, validate=True)
    keep_steps = [0, 1, 3, 4]
    skip.scan(U[keep_steps][:, 1:2])
    assert torch.allclose(rep.sigma_raw[1], skip.sigma_raw[0]) and int(rep.steps[1]) == 4
    with pytest.raises(ValueError, match="non-finite displacement u for env indices"):
        CVMBonus(d, num_envs=n, validate=True).scan(bad)  # the CPU default still names them
    with pytest.raises(ValueError, match="validate must be"):
        CVMBonus(d, num_envs=n, validate="sometimes")
