"""The policy-mixture buffer (Eq. 6, App. C.6): the last K snapshots, capacity/K transitions each."""

from __future__ import annotations

import io

import pytest
import torch

from cvm_bench.agents.intrinsic import make
from cvm_bench.agents.intrinsic.mixture import PolicyMixtureBuffer, default_buffer_capacity, transition_bytes
from cvm_bench.agents.types import EnvSpec, RolloutBatch

STATE_SPEC = EnvSpec(obs_shapes={"state": (6,)}, action_shape=(2,), num_actions=None, num_envs=4)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def state_batch(t, n, version, d=6, seed=0, fill=None):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(t, n, d, generator=g) if fill is None else torch.full((t, n, d), float(fill))
    return RolloutBatch(obs={"state": obs}, next_obs={"state": obs + 0.1}, actions=torch.randn(t, n, 2, generator=g),
                        rewards=torch.zeros(t, n), terminated=torch.zeros(t, n, dtype=torch.bool),
                        truncated=torch.zeros(t, n, dtype=torch.bool), policy_version=version)


def indexed_batch(t, n, version, shapes):
    """Every observation carries its row index r = t * n + env (state[0] = r; images hold r % 256)."""
    r = torch.arange(t * n).reshape(t, n)
    obs = {}
    for k, shape in shapes.items():
        if k == "state":
            x = torch.zeros(t, n, *shape)
            x[..., 0] = r.float()
            x[..., 1] = float(version)
        else:
            dtype = torch.uint8 if k == "rgb" else torch.int16
            x = (r % 256).to(dtype).reshape(t, n, 1, 1, 1).expand(t, n, *shape)
        obs[k] = x
    return RolloutBatch(obs=obs, next_obs=obs, actions=torch.zeros(t, n, 2), rewards=r.float(),
                        terminated=torch.zeros(t, n, dtype=torch.bool), truncated=torch.zeros(t, n, dtype=torch.bool),
                        policy_version=version)


def check_k_snapshots(buf, versions, rows_per_rollout):
    ver = buf.versions()
    kept = ver[ver >= 0]
    assert sorted(set(kept.tolist())) == versions  # exactly the last K snapshots
    share = torch.stack([(kept == v).float().mean() for v in versions])
    assert torch.all((share - 1 / buf.K).abs() <= 0.01), share  # each 1/K of the buffer (+-1%)
    assert len(buf) == buf.capacity
    # Each snapshot is a uniform subsample of its whole rollout, not its newest rows.
    s = buf.sample(20_000, generator=torch.Generator().manual_seed(0))
    frac = torch.stack([(s["version"] == v).float().mean() for v in versions])
    assert torch.all((frac - 1 / buf.K).abs() < 0.02), frac  # w_k = 1/K
    r = s["rewards"] / (rows_per_rollout - 1)  # row index within its rollout, in [0, 1]
    assert abs(r.mean() - 0.5) < 0.02 and r.min() < 0.01 and r.max() > 0.99


def test_suite_scale_state_navigation():
    # N=512, T=128: 65536 transitions per rollout; the old ring of 1e5 rows kept ~2 snapshots.
    spec = EnvSpec({"state": (42,)}, (2,), None, 512, domain="navigation")
    buf = PolicyMixtureBuffer(None, spec, K=4, seed=0)
    assert buf.capacity == 100_000 and buf.slot_size == 25_000
    for v in range(6):
        buf.add(indexed_batch(128, 512, v, spec.obs_shapes))
    check_k_snapshots(buf, [2, 3, 4, 5], 128 * 512)
    s = buf.sample(4096, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(s["obs"]["state"][:, 1], s["version"].float())  # rows stay aligned
    torch.testing.assert_close(s["obs"]["state"][:, 0], s["rewards"])


@pytest.mark.parametrize("K", [2, 8])
def test_image_scale_manipulation_keeps_k_snapshots_as_uint8(K):
    # capacity 2e4 < T*N: the old ring held only the current rollout (cvm == cvm-nopm).
    shapes = {"state": (9,), "rgb": (32, 32, 3), "depth": (32, 32, 1)}
    spec = EnvSpec(shapes, (2,), None, 512, domain="manipulation")
    buf = PolicyMixtureBuffer(None, spec, K=K, seed=0)
    assert buf.capacity == 20_000
    for v in range(K + 1):
        buf.add(indexed_batch(48, 512, v, shapes))
    check_k_snapshots(buf, list(range(1, K + 1)), 48 * 512)
    s = buf.sample(64, generator=torch.Generator().manual_seed(2))
    assert s["obs"]["rgb"].dtype == torch.uint8 and s["next_obs"]["depth"].dtype == torch.int16
    assert buf._store["obs.rgb"].dtype == torch.uint8
    # rgb pixels are the row index mod 256 of the same transition
    assert torch.equal(s["obs"]["rgb"][:, 0, 0, 0].long(), s["obs"]["state"][:, 0].long() % 256)


def test_default_capacity_keys_on_domain_not_observation_type():
    nav_rgb = EnvSpec({"rgb": (16, 16, 3)}, (2,), None, 2, domain="navigation")
    manip_state = EnvSpec({"state": (9,)}, (2,), None, 2, domain="manipulation")
    assert default_buffer_capacity(nav_rgb) == 100_000 and default_buffer_capacity(manip_state) == 20_000
    with pytest.raises(ValueError, match=r"'kitchen'.*manipulation.*navigation"):
        default_buffer_capacity(EnvSpec({"state": (3,)}, (2,), None, 2, domain="kitchen"))
    assert make("cvm", nav_rgb, hidden=8).buffer.capacity == 100_000
    assert make("cvm", manip_state, hidden=8).buffer.capacity == 20_000
    # the docstring's figure: 2e4 transitions of three 128x128 rgb cameras ~ 5.9 GB
    three_cams = EnvSpec({"state": (30,), "rgb": (128, 128, 9)}, (14,), None, 1)
    assert abs(20_000 * transition_bytes(three_cams) / 1e9 - 5.9) < 0.05


def test_small_rollouts_fill_slots_partially_and_weights_stay_per_snapshot():
    buf = PolicyMixtureBuffer(1000, STATE_SPEC, K=4)
    for v in range(5):  # snapshots 0..4: snapshot 0 (the (K+1)-th back) must go
        buf.add(state_batch(8, 4, version=v, seed=v, fill=v))
    ver = buf.versions()
    assert set(ver[ver >= 0].tolist()) == {1, 2, 3, 4} and len(buf) == 4 * 32
    s = buf.sample(4000, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(s["obs"]["state"][:, 0], s["version"].float())
    frac = torch.bincount(s["version"], minlength=5)[1:].float() / 4000
    assert torch.all((frac - 0.25).abs() < 0.04), frac


def test_exp_weights_are_not_proportional_to_data_amount():
    buf = PolicyMixtureBuffer(10_000, STATE_SPEC, K=2, weights="exp", rho=0.25)
    buf.add(state_batch(50, 4, version=0, fill=0.0))  # 200 rows of snapshot 0
    buf.add(state_batch(2, 4, version=1, fill=1.0))  # 8 rows of snapshot 1 (newest)
    s = buf.sample(20_000, generator=torch.Generator().manual_seed(1))
    assert abs((s["version"] == 1).float().mean().item() - 0.8) < 0.02  # w = (1, 0.25) / 1.25
    torch.testing.assert_close(buf.mixture_weights(), torch.tensor([0.8, 0.2]))


def test_same_version_refreshes_its_slot():
    buf = PolicyMixtureBuffer(40, STATE_SPEC, K=2)
    buf.add(state_batch(5, 4, version=0, fill=0.0))
    buf.add(state_batch(5, 4, version=0, fill=7.0))
    ver = buf.versions()
    assert (ver == 0).sum() == 20 and (ver >= 0).sum() == 20
    assert torch.all(buf.sample(50, generator=torch.Generator().manual_seed(0))["obs"]["state"] == 7.0)


def test_state_dict_round_trip_is_exact():
    buf = PolicyMixtureBuffer(50, STATE_SPEC, K=2, seed=3)
    buf.add(state_batch(10, 4, version=0, seed=0))  # 40 rows, 25 kept
    blob = io.BytesIO()
    torch.save(buf.state_dict(), blob)
    blob.seek(0)
    other = PolicyMixtureBuffer(50, STATE_SPEC, K=2, seed=99)
    other.load_state_dict(torch.load(blob, weights_only=True))
    for b in (buf, other):  # the next subsample comes from the restored generator
        b.add(state_batch(10, 4, version=1, seed=1))
    for k in buf._store:
        assert torch.equal(buf._store[k], other._store[k]), k
    a = buf.sample(64, generator=torch.Generator().manual_seed(3))
    b = other.sample(64, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a["obs"]["state"], b["obs"]["state"]) and other.newest_version == 1


def test_bad_input():
    with pytest.raises(ValueError, match="weights"):
        PolicyMixtureBuffer(10, STATE_SPEC, weights="linear")
    with pytest.raises(ValueError, match="K"):
        PolicyMixtureBuffer(10, STATE_SPEC, K=0)
    with pytest.raises(ValueError, match="capacity"):
        PolicyMixtureBuffer(3, STATE_SPEC, K=4)
    buf = PolicyMixtureBuffer(100, STATE_SPEC)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4)
    buf.add(state_batch(2, 4, version=3))
    with pytest.raises(ValueError, match="older"):
        buf.add(state_batch(2, 4, version=2))
    img = EnvSpec({"rgb": (16, 16, 3)}, (2,), None, 2)
    bad = RolloutBatch({"rgb": torch.zeros(2, 2, 16, 16, 3)}, {"rgb": torch.zeros(2, 2, 16, 16, 3)},
                       torch.zeros(2, 2, 2), torch.zeros(2, 2), torch.zeros(2, 2, dtype=torch.bool),
                       torch.zeros(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="uint8"):
        PolicyMixtureBuffer(100, img).add(bad)
