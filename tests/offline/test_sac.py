"""cvm_bench/offline/sac.py on tiny hand-built inputs (no simulator): the losses term by term, what SAC+BC and BC
learn, the Polyak targets, the Q normalisation, input standardisation and the optimiser state."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from cvm_bench.agents.types import EnvSpec
from cvm_bench.offline.sac import SACBC, SACConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def discrete_spec(dim: int = 2, actions: int = 3) -> EnvSpec:
    return EnvSpec(obs_shapes={"state": (dim,)}, action_shape=(), num_actions=actions, num_envs=1, domain="navigation")


def continuous_spec(dim: int = 2, actions: int = 2) -> EnvSpec:
    return EnvSpec(obs_shapes={"state": (dim,)}, action_shape=(actions,), num_actions=None, num_envs=1)


def make(spec: EnvSpec, seed: int = 0, **cfg) -> SACBC:
    torch.manual_seed(seed)
    cfg.setdefault("hidden", (32,))
    bounds = {} if spec.num_actions is not None else dict(action_low=-torch.ones(spec.action_dim),
                                                           action_high=torch.ones(spec.action_dim))
    return SACBC(spec, SACConfig(**cfg), **bounds)


def batch(obs, actions, rewards, terminated, next_obs=None) -> dict:
    obs = torch.as_tensor(obs, dtype=torch.float32)
    return {"obs": {"state": obs}, "next_obs": {"state": obs if next_obs is None else torch.as_tensor(next_obs).float()},
            "actions": torch.as_tensor(actions), "rewards": torch.as_tensor(rewards, dtype=torch.float32),
            "terminated": torch.as_tensor(terminated, dtype=torch.bool)}


def fit(model: SACBC, b: dict, updates: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        out = model.update(b, g)
    return out


# --- configuration ---------------------------------------------------------------------------------
def test_config_is_checked_and_presets_follow_the_tables():
    with pytest.raises(ValueError, match="SACConfig.algo='td3'; valid values: sac_bc, bc"):
        SACConfig(algo="td3")
    with pytest.raises(ValueError, match="SACConfig.batch_size=0 must be >= 1"):
        SACConfig(batch_size=0)
    for bad in (dict(tau=0.0), dict(tau=1.5), dict(gamma=1.1), dict(init_alpha=0.0)):
        with pytest.raises(ValueError, match="tau in"):
            SACConfig(**bad)
    assert SACConfig.preset("navigation").hidden == (256, 256)  # Table 6
    assert SACConfig.preset("manipulation").hidden == (256, 256, 256)  # Table 7
    assert SACConfig.preset("manipulation", hidden=[8, 8], bc_weight=2.0) == SACConfig(hidden=(8, 8), bc_weight=2.0)
    with pytest.raises(ValueError, match=r"unknown offline_kwargs key\(s\) \['betta'\]; valid keys: algo, hidden"):
        SACConfig.preset("navigation", betta=1.0)
    with pytest.raises(ValueError, match="unknown domain 'space'"):
        SACConfig.preset("space")


def test_target_entropy_defaults_to_the_tables():
    assert make(discrete_spec(actions=4)).target_entropy == pytest.approx(0.98 * math.log(4))
    assert make(continuous_spec(actions=3)).target_entropy == -3.0
    assert make(discrete_spec(), target_entropy=0.5).target_entropy == 0.5


def test_states_are_standardised_and_constant_dims_zeroed():
    spec = discrete_spec(dim=3)
    model = SACBC(spec, SACConfig(hidden=(8,)), state_mean=torch.tensor([1.0, 5.0, 0.0]),
                  state_std=torch.tensor([2.0, 0.0, 1e-4]))
    torch.testing.assert_close(model.state_std, torch.tensor([2.0, math.inf, 1e-2]))  # never varied: inf; tiny: floored
    feat = model.features({"state": torch.tensor([[3.0, 123.0, 0.01], [1.0, -7.0, 0.0]])})
    torch.testing.assert_close(feat, torch.tensor([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]]))


# --- the losses, term by term ----------------------------------------------------------------------
def test_discrete_critic_loss_is_the_soft_bellman_error_against_the_target_critics():
    spec = discrete_spec(dim=2, actions=3)
    model = make(spec, gamma=0.9, init_alpha=0.3)
    with torch.no_grad():  # targets that differ from the critics: a loss that bootstraps from Q, not Q', shows
        for p in model.target_critics.parameters():
            p.add_(0.3 * torch.randn_like(p))
    g = torch.Generator().manual_seed(1)
    obs, next_obs = torch.randn(6, 2, generator=g), torch.randn(6, 2, generator=g)
    b = batch(obs, [0, 1, 2, 2, 1, 0], [1.0, 0.0, 0.5, -1.0, 2.0, 0.0], [0, 0, 1, 0, 1, 0], next_obs)
    ref = copy.deepcopy(model)
    with torch.no_grad():
        alpha = ref.log_alpha.exp()
        logp = F.log_softmax(ref.actor(next_obs), dim=-1)
        q_next = torch.stack([c(next_obs) for c in ref.target_critics]).min(0).values
        v_next = (logp.exp() * (q_next - alpha * logp)).sum(-1)
        y = b["rewards"] + 0.9 * (~b["terminated"]).float() * v_next
        q = torch.stack([c(obs) for c in ref.critics])[:, torch.arange(6), b["actions"]]
        expected = (q - y).pow(2).mean(1).sum()
    out = model.update(b, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["offline/critic_loss"], expected)
    torch.testing.assert_close(out["offline/q_mean"], q.mean())
    torch.testing.assert_close(out["offline/alpha"], alpha)


def test_polyak_targets_follow_the_critics_at_rate_tau():
    model = make(discrete_spec(), tau=0.25)
    with torch.no_grad():
        for p in model.target_critics.parameters():
            p.add_(1.0)
    before = [p.clone() for p in model.target_critics.parameters()]
    model.update(batch(torch.randn(4, 2), [0, 1, 2, 0], [1.0, 0.0, 0.0, 1.0], [1, 1, 1, 1]),
                 torch.Generator().manual_seed(0))
    for old, new, critic in zip(before, model.target_critics.parameters(), model.critics.parameters()):
        torch.testing.assert_close(new, 0.75 * old + 0.25 * critic)
        assert not new.requires_grad


def test_continuous_log_prob_is_the_tanh_gaussians():
    model = make(continuous_spec(dim=2, actions=2))
    feat = torch.randn(64, 2)
    a, logp, mean, log_std = model._policy(feat, torch.Generator().manual_seed(0))
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()])
    torch.testing.assert_close(logp, dist.log_prob(a.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1), atol=1e-3, rtol=1e-4)
    assert (a.abs() < 1).all()


@pytest.mark.parametrize("q_normalize, ratio", [(True, 1.0), (False, 10.0)])
def test_q_normalisation_makes_the_actors_q_term_scale_free(q_normalize, ratio):
    """Q x10 (the critics' last layers): the actor's loss is unchanged when normalised, x10 when not."""
    cfg = dict(q_normalize=q_normalize, bc_weight=0.0, init_alpha=1e-6, actor_lr=0.0, critic_lr=0.0, alpha_lr=0.0)
    b = batch(torch.randn(8, 2), [0, 1, 2, 0, 1, 2, 0, 1], torch.ones(8), torch.ones(8))
    losses = []
    for scale in (1.0, 10.0):
        model = make(discrete_spec(), **cfg)
        with torch.no_grad():
            for critics in (model.critics, model.target_critics):
                for c in critics:
                    c[-1].weight.mul_(scale)
                    c[-1].bias.mul_(scale)
        losses.append(float(model.update(b, torch.Generator().manual_seed(0))["offline/actor_loss"]))
    assert abs(losses[0]) > 1e-3
    assert losses[1] == pytest.approx(ratio * losses[0], rel=1e-3)


# --- what the learners learn -----------------------------------------------------------------------
def test_discrete_sac_learns_the_soft_q_values_and_the_rewarded_action():
    """Two states, every action in the data: s0 -> s1 pays 0 (not terminal), s1 pays 1 for action 2 and ends.

    Q(s1, .) = (0, 0, 1): no bootstrap past a termination; Q(s0, .) = gamma V(s1) = gamma (alpha tiny);
    the policy (no BC term) takes action 2 in s1."""
    s0, s1 = [1.0, 0.0], [0.0, 1.0]
    b = batch([s0] * 3 + [s1] * 3, [0, 1, 2, 0, 1, 2], [0, 0, 0, 0, 0, 1], [0, 0, 0, 1, 1, 1],
              next_obs=[s1] * 6)
    model = make(discrete_spec(), gamma=0.5, tau=0.3, bc_weight=0.0, init_alpha=1e-3, alpha_lr=0.0,
                 actor_lr=3e-2, critic_lr=3e-2)
    fit(model, b, 150)
    obs = {"state": torch.tensor([s0, s1])}
    with torch.no_grad():
        q = torch.stack([c(model.features(obs)) for c in model.critics]).min(0).values
    torch.testing.assert_close(q, torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 1.0]]), atol=0.05, rtol=0)
    assert model.act(obs)[1] == 2
    with torch.no_grad():
        assert F.softmax(model.actor(model.features(obs)), -1)[1, 2] > 0.9


def test_bc_reproduces_the_dataset_actions_and_trains_nothing_else():
    model = make(discrete_spec(), algo="bc", actor_lr=3e-2)
    critics, log_alpha = copy.deepcopy(model.critics.state_dict()), model.log_alpha.detach().clone()
    states = [[1.0, 0.0], [0.0, 1.0]]
    # the rewards favour the other action: BC must ignore them
    out = fit(model, batch(states, [0, 2], [-5.0, -5.0], [1, 1]), 50)
    assert model.act({"state": torch.tensor(states)}).tolist() == [0, 2]
    assert set(out) == {"offline/actor_loss", "offline/bc_loss", "offline/entropy"}
    assert all(torch.equal(v, critics[k]) for k, v in model.critics.state_dict().items())
    assert torch.equal(model.log_alpha.detach(), log_alpha)


def test_continuous_bc_hits_the_dataset_actions_in_the_action_bounds():
    spec = continuous_spec(dim=2, actions=2)
    torch.manual_seed(0)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 4.0])
    model = SACBC(spec, SACConfig(algo="bc", hidden=(32,), actor_lr=1.5e-2), action_low=low, action_high=high)
    states, targets = [[1.0, 0.0], [0.0, 1.0]], torch.tensor([[1.0, 3.0], [-1.5, 0.5]])
    fit(model, batch(states, targets, [0.0, 0.0], [1, 1]), 250)
    obs = {"state": torch.tensor(states)}
    torch.testing.assert_close(model.act(obs), targets, atol=0.05, rtol=0)  # the mean, in env units
    sampled = model.act({"state": torch.tensor(states * 50)}, deterministic=False,
                        generator=torch.Generator().manual_seed(0))
    assert ((sampled >= low) & (sampled <= high)).all()


def test_the_mse_bc_loss_is_the_squared_error_of_the_deterministic_action_in_the_normalised_box():
    spec = continuous_spec(dim=2, actions=2)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 4.0])
    torch.manual_seed(0)
    model = SACBC(spec, SACConfig(algo="bc", bc_loss="mse", hidden=(16,)), action_low=low, action_high=high)
    states, targets = torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[1.0, 3.0], [-1.5, 0.5]])
    with torch.no_grad():
        _, _, mu, _ = model._policy(model.features({"state": states}))
    want = (torch.tanh(mu) - (targets - (low + high) / 2) / ((high - low) / 2)).pow(2).sum(-1).mean()
    out = model.update(batch(states, targets, [0.0, 0.0], [1, 1]), torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["offline/bc_loss"], want)
    with pytest.raises(ValueError, match="bc_loss='l1'.*nll, mse"):
        SACConfig(bc_loss="l1")
    with pytest.raises(ValueError, match="bc_labels='teacher'.*executed, expert"):
        SACConfig(bc_labels="teacher")


@pytest.mark.parametrize("bc_loss", ["nll", "mse"])
def test_bc_actions_are_the_bc_terms_labels_and_the_critic_keeps_the_executed_ones(bc_loss):
    """A minibatch's ``bc_actions`` replace ``actions`` in the BC term only: the BC loss equals the one of a batch
    whose actions are the labels, and the critic loss the one of the executed actions."""
    spec = continuous_spec(dim=2, actions=2)
    states = [[1.0, 0.0], [0.0, 1.0]]
    executed, labels = torch.tensor([[0.5, -0.5], [0.2, 0.1]]), torch.tensor([[0.4, -0.3], [0.0, 0.2]])
    outs = {}
    for name, acts, bc in (("split", executed, labels), ("labels", labels, None), ("executed", executed, None)):
        model = make(spec, seed=3, bc_loss=bc_loss)
        b = batch(states, acts, [1.0, 0.0], [0, 1], next_obs=[[0.0, 1.0], [1.0, 1.0]])
        if bc is not None:
            b["bc_actions"] = bc
        outs[name] = model.update(b, torch.Generator().manual_seed(0))
    torch.testing.assert_close(outs["split"]["offline/bc_loss"], outs["labels"]["offline/bc_loss"])
    torch.testing.assert_close(outs["split"]["offline/critic_loss"], outs["executed"]["offline/critic_loss"])
    assert not torch.allclose(outs["labels"]["offline/bc_loss"], outs["executed"]["offline/bc_loss"])


def test_optimiser_state_round_trip_continues_identically():
    """What a resumed offline run relies on: weights + optimisers + generator decide the next updates."""
    b = batch(torch.randn(8, 2), [0, 1, 2, 0, 1, 2, 0, 1], torch.rand(8), torch.zeros(8))
    a = make(discrete_spec())
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        a.update(b, g)
    saved, optim, g_state = copy.deepcopy(a.state_dict()), copy.deepcopy(a.optim_state()), g.get_state()
    rest_a = [a.update(b, g)["offline/critic_loss"] for _ in range(2)]
    c = make(discrete_spec(), seed=99)  # other initial weights
    c.load_state_dict(saved)
    c.load_optim_state(optim)
    g.set_state(g_state)
    rest_c = [c.update(b, g)["offline/critic_loss"] for _ in range(2)]
    assert rest_a == rest_c
    for pa, pc in zip(a.parameters(), c.parameters()):
        assert torch.equal(pa, pc)


# --- images --------------------------------------------------------------------------------------------
def test_random_shift_is_a_replicate_padded_crop_drawn_per_image():
    from cvm_bench.offline.sac import random_shift

    g = torch.Generator().manual_seed(0)
    x = torch.arange(2 * 6 * 5 * 3, dtype=torch.int64).reshape(2, 6, 5, 3).to(torch.uint8)
    out = random_shift(x, 2, g)
    assert out.shape == x.shape and out.dtype == torch.uint8
    padded = torch.nn.functional.pad(x.permute(0, 3, 1, 2).float(), (2, 2, 2, 2), mode="replicate").permute(0, 2, 3, 1)
    for i in range(2):  # each image is the padded one cropped at some offset in [0, 4]^2
        crops = [padded[i, dy:dy + 6, dx:dx + 5] for dy in range(5) for dx in range(5)]
        assert any(torch.equal(c.to(torch.uint8), out[i]) for c in crops)
    again = random_shift(x, 2, torch.Generator().manual_seed(0))
    assert torch.equal(out, again) and torch.equal(random_shift(x, 0, g), x)
    many = torch.stack([random_shift(x[:1], 2, g)[0] for _ in range(40)])
    assert len({tuple(m.flatten().tolist()) for m in many}) > 5  # the offsets vary


def _image_batch():
    """A tiny image + proprio spec (16x16 rgb, 3-d state, 2-d actions) and a batch of 8 transitions."""
    from cvm_bench.agents.types import EnvSpec

    spec = EnvSpec({"state": (3,), "rgb": (16, 16, 3)}, (2,), None, 1, torch.device("cpu"), "manipulation")
    g = torch.Generator().manual_seed(1)
    b = {"obs": {"state": torch.randn(8, 3, generator=g), "rgb": torch.randint(0, 255, (8, 16, 16, 3), generator=g,
                                                                              dtype=torch.uint8)},
         "actions": torch.rand(8, 2, generator=g) * 2 - 1, "rewards": torch.randn(8, generator=g),
         "terminated": torch.zeros(8, dtype=torch.bool)}
    b["next_obs"] = {k: v.clone() for k, v in b["obs"].items()}
    return spec, b


def test_image_sac_bc_updates_its_encoder_and_state_only_data_is_not_augmented():
    from cvm_bench.agents.types import EnvSpec
    from cvm_bench.offline.sac import SACBC, SACConfig

    spec, b = _image_batch()
    torch.manual_seed(0)
    model = SACBC(spec, SACConfig(hidden=(32,), batch_size=8), -torch.ones(2), torch.ones(2))
    before = [p.clone() for p in model.encoder.parameters()]
    out = fit(model, b, 3)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert any(not torch.equal(p0, p) for p0, p in zip(before, model.encoder.parameters()))  # the conv learns
    torch.manual_seed(0)  # BC alone (no critic): the BC term trains the encoder
    bc = SACBC(spec, SACConfig(algo="bc", hidden=(32,), batch_size=8), -torch.ones(2), torch.ones(2))
    before = [p.clone() for p in bc.encoder.parameters()]
    fit(bc, b, 3)
    assert any(not torch.equal(p0, p) for p0, p in zip(before, bc.encoder.parameters()))
    # state-only data: shift_pad changes nothing (no draw from the generator)
    sspec = EnvSpec({"state": (3,)}, (2,), None, 1, torch.device("cpu"), "manipulation")
    sb = {**b, "obs": {"state": b["obs"]["state"]}, "next_obs": {"state": b["next_obs"]["state"]}}
    results = []
    for pad in (0, 4):
        torch.manual_seed(0)
        m = SACBC(sspec, SACConfig(hidden=(32,), batch_size=8, shift_pad=pad), -torch.ones(2), torch.ones(2))
        fit(m, sb, 3)
        results.append([p.clone() for p in m.parameters()])
    assert all(torch.equal(a, c) for a, c in zip(*results))


def test_image_encoder_option_builds_both_encoders_with_it_and_they_learn():
    from cvm_bench.agents.networks import SpatialSoftmax
    from cvm_bench.offline.sac import SACBC, SACConfig

    spec, b = _image_batch()
    torch.manual_seed(0)
    model = SACBC(spec, SACConfig(hidden=(32,), batch_size=8, image_encoder="spatial_softmax"), -torch.ones(2),
                  torch.ones(2))
    for enc in (model.encoder, model.target_encoder):
        assert enc.image.arch == "spatial_softmax" and isinstance(enc.image.cnn[-1], SpatialSoftmax)
    before = [p.clone() for p in model.encoder.parameters()]
    out = fit(model, b, 3)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert all(not torch.equal(p0, p) for p0, p in zip(before, model.encoder.parameters()))  # temperature too
    with pytest.raises(ValueError, match="image_encoder='vit'; valid values: nature, spatial_softmax"):
        SACConfig(image_encoder="vit")


@pytest.mark.parametrize("chunk", [1, 4])
def test_encoder_grad_critic_bc_adds_the_bc_terms_gradient_to_the_encoders_step_only(chunk):
    """One update: "critic+bc" steps the image encoder on critic loss + lambda_BC * BC, so the encoder moves
    differently from "critic" (DrQ: the actor reads detached features) while the critics and the actor, whose
    gradients the BC term does not reach through the encoder's step, move the same; with lambda_BC = 0 the two
    settings give the same bits. On state-only data (no encoder parameters) the option changes no bit."""
    spec, b = _image_batch()
    if chunk > 1:
        b["bc_actions"] = b["actions"][:, None].expand(8, chunk, 2).contiguous()

    def one_update(grad: str, bc_weight: float, data: dict = b, sp: EnvSpec = spec) -> dict[str, list[torch.Tensor]]:
        torch.manual_seed(0)
        m = SACBC(sp, SACConfig(hidden=(32,), batch_size=8, encoder_grad=grad, action_chunk=chunk,
                                bc_weight=bc_weight, bc_loss="mse" if chunk > 1 else "nll"),
                  -torch.ones(2), torch.ones(2))
        out = fit(m, data, 1)
        assert all(torch.isfinite(v).all() for v in out.values())
        return {k: [p.detach().clone() for p in getattr(m, k).parameters()] for k in ("encoder", "critics", "actor")}

    def same(x: list[torch.Tensor], y: list[torch.Tensor]) -> bool:
        return all(torch.equal(p, q) for p, q in zip(x, y, strict=True))

    drq, both = one_update("critic", 1.0), one_update("critic+bc", 1.0)
    assert same(drq["critics"], both["critics"]) and same(drq["actor"], both["actor"])
    assert not same(drq["encoder"], both["encoder"])
    drq0, both0 = one_update("critic", 0.0), one_update("critic+bc", 0.0)
    assert all(same(drq0[k], both0[k]) for k in drq0)
    sspec = EnvSpec({"state": (3,)}, (2,), None, 1, torch.device("cpu"), "manipulation")
    sb = {**b, "obs": {"state": b["obs"]["state"]}, "next_obs": {"state": b["next_obs"]["state"]}}
    s1, s2 = one_update("critic", 1.0, sb, sspec), one_update("critic+bc", 1.0, sb, sspec)
    s3 = one_update("bc", 1.0, sb, sspec)
    assert all(same(s1[k], s2[k]) and same(s1[k], s3[k]) for k in s1)
    # "bc": the BC term alone steps the encoder; the critics read detached features, so they (and the actor) move
    # as with the other settings, the encoder as with neither; with lambda_BC = 0 it does not move at all
    bc_only, bc_only0 = one_update("bc", 1.0), one_update("bc", 0.0)
    assert same(drq["critics"], bc_only["critics"]) and same(drq["actor"], bc_only["actor"])
    assert not same(bc_only["encoder"], drq["encoder"]) and not same(bc_only["encoder"], both["encoder"])
    torch.manual_seed(0)
    fresh = SACBC(spec, SACConfig(hidden=(32,), batch_size=8, action_chunk=chunk), -torch.ones(2), torch.ones(2))
    assert same(bc_only0["encoder"], [p.detach() for p in fresh.encoder.parameters()])
    assert not same(drq0["encoder"], bc_only0["encoder"])
    with pytest.raises(ValueError, match="encoder_grad='actor'.*critic, critic\\+bc, bc"):
        SACConfig(encoder_grad="actor")


def test_policy_ema_averages_the_acting_weights_and_training_reads_the_live_ones():
    """policy_ema = d: after every update the average moves to d * average + (1 - d) * weights (actor and encoder);
    act and act_chunk read the average, the updates the live weights, which move exactly as without it."""
    spec, b = _image_batch()
    b["bc_actions"] = b["actions"][:, None].expand(8, 3, 2).contiguous()
    obs = b["obs"]

    def model(ema: float) -> SACBC:
        torch.manual_seed(0)
        return SACBC(spec, SACConfig(hidden=(32,), action_chunk=3, bc_loss="mse", encoder_grad="critic+bc",
                                     policy_ema=ema), -torch.ones(2), torch.ones(2))

    live, avg = model(0.0), model(0.75)
    assert live.ema is None and not any(k.startswith("ema.") for k in live.state_dict())
    names = ("encoder", "actor")
    expect = {k: [p.detach().clone() for p in getattr(avg, k).parameters()] for k in names}
    gl, ga = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    for _ in range(3):
        live.update(b, gl)
        avg.update(b, ga)
        expect = {k: [e.lerp(p.detach(), 0.25) for e, p in zip(expect[k], getattr(avg, k).parameters())]
                  for k in names}
    for k in names:  # the live weights as without the average; the average by the recurrence
        assert all(torch.equal(p, q) for p, q in zip(getattr(live, k).parameters(), getattr(avg, k).parameters()))
        assert all(torch.allclose(e, p, atol=1e-7) for e, p in zip(expect[k], avg.ema[k].parameters()))
        assert not all(torch.equal(e, p) for e, p in zip(avg.ema[k].parameters(), getattr(avg, k).parameters()))
    acting = copy.deepcopy(live)  # the live model with the averaged weights put in: acts as the averaged one
    acting.encoder.load_state_dict(avg.ema["encoder"].state_dict())
    acting.actor.load_state_dict(avg.ema["actor"].state_dict())
    assert torch.equal(avg.act_chunk(obs), acting.act_chunk(obs)) and torch.equal(avg.act(obs), acting.act(obs))
    assert not torch.equal(avg.act(obs), live.act(obs))
    with pytest.raises(ValueError, match=r"policy_ema=1.0 must be in \[0, 1\)"):
        SACConfig(policy_ema=1.0)
