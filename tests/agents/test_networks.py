"""The shared networks: one MLP builder, one conv encoder (policy and every phi), ActorCritic on images."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cvm_bench.agents.intrinsic import make, names
from cvm_bench.agents.networks import (
    ActorCritic,
    ImageEncoder,
    ObsEncoder,
    SpatialSoftmax,
    encode_chunked,
    make_phi,
    mlp,
)
from cvm_bench.agents.types import EnvSpec

STATE_SPEC = EnvSpec(obs_shapes={"state": (6,)}, action_shape=(2,), num_actions=None, num_envs=4)
TINY = EnvSpec({"state": (5,), "rgb": (16, 16, 3), "depth": (16, 16, 1)}, (2,), None, 2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def image_obs(spec, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in spec.obs_shapes.items():
        if k == "rgb":
            out[k] = torch.randint(0, 256, (b, *shape), dtype=torch.uint8, generator=g)
        elif k == "depth":
            out[k] = torch.randint(0, 3000, (b, *shape), dtype=torch.int16, generator=g)
        else:
            out[k] = torch.randn(b, *shape, generator=g)
    return out


def test_mlp_layers_and_the_two_initialisations():
    net = mlp(4, 16, 3, hidden_layers=2, activation=nn.Tanh)
    kinds = [type(m) for m in net]
    assert kinds == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh, nn.Linear]
    ppo = mlp(16, 16, 16, hidden_layers=1, activation=nn.Tanh, out_gain=0.5)
    w_hidden, w_out = ppo[0].weight, ppo[2].weight  # orthogonal: W W^T = gain^2 I
    torch.testing.assert_close(w_hidden @ w_hidden.T, 2.0 * torch.eye(16), atol=1e-5, rtol=0)
    torch.testing.assert_close(w_out @ w_out.T, 0.25 * torch.eye(16), atol=1e-5, rtol=0)
    assert torch.all(ppo[0].bias == 0)
    assert not torch.allclose(net[0].weight @ net[0].weight.T, torch.eye(16)[:16, :16] * 2)


def test_image_encoder_nature_cnn_and_small_images():
    big = ImageEncoder(EnvSpec({"rgb": (64, 48, 6)}, (2,), None, 1), out_dim=32)
    convs = [m for m in big.cnn if isinstance(m, nn.Conv2d)]
    assert [(c.kernel_size[0], c.stride[0], c.out_channels) for c in convs] == [(8, 4, 32), (4, 2, 64), (3, 1, 64)]
    small = ImageEncoder(TINY, out_dim=32)
    convs = [m for m in small.cnn if isinstance(m, nn.Conv2d)]
    assert [(c.kernel_size[0], c.stride[0]) for c in convs] == [(4, 2), (3, 1), (3, 1)]
    assert convs[0].in_channels == 4  # rgb (3) + depth (1), one stack over all cameras
    obs = image_obs(TINY)
    out = small(obs)
    assert out.shape == (3, 32) and out.dtype == torch.float32 and torch.all(out >= 0)
    for key in ("rgb", "depth"):  # both image modalities reach the feature
        alt = dict(obs, **{key: torch.zeros_like(obs[key])})
        assert not torch.allclose(small(alt), out), key
    with pytest.raises(ValueError, match="12x12"):
        ImageEncoder(EnvSpec({"depth": (8, 8, 1)}, (2,), None, 1))


def test_spatial_softmax_gives_each_maps_expected_position():
    ss = SpatialSoftmax(5, 9)
    maps = torch.full((2, 3, 5, 9), -1e4)
    maps[0, 0, 0, 0] = maps[0, 1, 4, 8] = maps[0, 2, 2, 4] = 0.0  # one peak each: corners and centre
    maps[1] = 0.0  # flat maps: the image centre
    maps[1, 1, 1, 2] = maps[1, 1, 3, 6] = 10.0  # two equal peaks: their midpoint (x = 0, y = 0)
    out = ss(maps).reshape(2, 3, 2)  # (x, y) in [-1, 1], x along the width
    want = torch.tensor([[[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    torch.testing.assert_close(out, want, atol=1e-3, rtol=0)
    # a lower temperature sharpens a soft peak towards its argmax
    soft = torch.zeros(1, 1, 5, 9)
    soft[0, 0, 4, 8] = 2.0
    far = ss(soft)[0, 0].item()
    with torch.no_grad():
        ss.log_temperature.fill_(-3.0)
    assert ss(soft)[0, 0].item() > far + 0.5 and ss(soft)[0, 0].item() == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("spec", [EnvSpec({"rgb": (64, 48, 6)}, (2,), None, 1), TINY])
def test_image_encoder_spatial_softmax_arch(spec):
    enc = ImageEncoder(spec, out_dim=24, arch="spatial_softmax")
    convs = [m for m in enc.cnn if isinstance(m, nn.Conv2d)]
    big = min(spec.obs_shapes["rgb"][:2]) >= 36
    assert [(c.kernel_size[0], c.stride[0], c.out_channels) for c in convs] == [
        (8 if big else 3, 4 if big else 1, 32), (3, 1, 32), (1, 1, ImageEncoder.KEYPOINTS)]
    assert isinstance(enc.cnn[-1], SpatialSoftmax) and enc.proj[0].in_features == 2 * ImageEncoder.KEYPOINTS
    obs = image_obs(spec)
    out = enc(obs)
    assert out.shape == (3, 24) and out.dtype == torch.float32 and torch.all(out >= 0)
    keypoints = enc.cnn(torch.cat([obs[k].float() for k in enc.keys], -1).permute(0, 3, 1, 2))
    assert keypoints.abs().max() <= 1.0  # expected positions lie in the image
    out.sum().backward()  # every parameter, the temperature too, gets a gradient
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in enc.parameters())
    assert enc.cnn[-1].log_temperature.grad != 0
    # the same init draws as NatureCNN's up to its layers: the default arch is unchanged by the option
    torch.manual_seed(0)
    a = ImageEncoder(spec, 24)
    torch.manual_seed(0)
    b = ImageEncoder(spec, 24, arch="nature")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(ValueError, match="arch='resnet'; valid values: nature, spatial_softmax"):
        ImageEncoder(spec, arch="resnet")
    fused = ObsEncoder(spec, image_arch="spatial_softmax")
    assert fused.image.arch == "spatial_softmax" and fused(obs).shape[0] == 3


def test_depth_millimetres_and_metres_are_the_same_input():
    spec = EnvSpec({"depth": (16, 16, 1)}, (2,), None, 1)
    enc = ImageEncoder(spec, out_dim=8)
    mm = torch.randint(0, 5000, (2, 16, 16, 1), dtype=torch.int16)
    torch.testing.assert_close(enc({"depth": mm}), enc({"depth": mm.float() / 1000.0}))


def test_actor_critic_acts_on_uint8_images():
    torch.manual_seed(0)
    ac = ActorCritic(TINY, hidden_dim=32, hidden_layers=1)
    assert isinstance(ac.encoder.image, ImageEncoder)
    obs = image_obs(TINY, b=4)
    action, logprob, values = ac.act(obs, generator=torch.Generator().manual_seed(0))
    assert action.shape == (4, 2) and logprob.shape == (4,) and values.shape == (4, 1)
    lp, ent, v = ac.score_actions(obs, action.detach())
    (lp.sum() + v.sum()).backward()
    assert ac.encoder.image.cnn[0].weight.grad.abs().sum() > 0  # the policy trains its conv encoder


@pytest.mark.parametrize("name", [n for n in names() if n != "ppo"])
def test_every_method_encodes_images_with_the_one_conv_encoder(name):
    m = make(name, TINY, hidden=16)
    encoders = [x for x in m.modules() if isinstance(x, ImageEncoder)]
    assert encoders, f"{name} has no ImageEncoder"
    inside = {id(c) for e in encoders for c in e.modules()}
    stray = [x for x in m.modules() if isinstance(x, nn.Conv2d) and id(x) not in inside]
    assert not stray, f"{name} has a conv layer outside ImageEncoder"


def test_make_phi_state_shapes_and_leading_dims():
    phi = make_phi(STATE_SPEC, latent_dim=32, hidden=64)
    x = torch.randn(5, 6)
    out = phi({"state": x})
    assert out.shape == (5, 32) and out.dtype == torch.float32
    out3 = phi({"state": x.reshape(5, 1, 6).expand(5, 3, 6)})
    assert out3.shape == (5, 3, 32)
    torch.testing.assert_close(out3[:, 1], out)


def test_make_phi_images_multi_camera_with_state():
    spec = EnvSpec({"state": (7,), "rgb": (48, 40, 6), "depth": (48, 40, 2)}, (3,), None, 2)
    phi = make_phi(spec, latent_dim=16, hidden=32)
    obs = image_obs(spec)
    z = phi(obs)
    assert z.shape == (3, 16) and torch.isfinite(z).all()
    for key in ("state", "rgb", "depth"):  # every modality reaches the output
        alt = dict(obs, **{key: torch.zeros_like(obs[key])})
        assert not torch.allclose(phi(alt), z), key
    lead = {k: v.unsqueeze(0).expand(2, *v.shape) for k, v in obs.items()}  # (2, 3, ...) leading dims
    torch.testing.assert_close(phi(lead)[1], z)


def test_make_phi_bad_inputs_name_the_problem():
    spec = EnvSpec(obs_shapes={"rgb": (64, 64, 3)}, action_shape=(), num_actions=5, num_envs=2)
    phi = make_phi(spec)
    assert phi({"rgb": torch.zeros(2, 64, 64, 3, dtype=torch.uint8)}).shape == (2, 32)
    with pytest.raises(ValueError, match="rgb"):
        phi({"rgb": torch.zeros(2, 32, 64, 3, dtype=torch.uint8)})
    with pytest.raises(ValueError, match="pointcloud"):
        make_phi(EnvSpec(obs_shapes={"pointcloud": (10, 3)}, action_shape=(1,), num_actions=None, num_envs=1))
    with pytest.raises(ValueError, match="share H, W"):
        make_phi(EnvSpec({"rgb": (16, 16, 3), "depth": (20, 16, 1)}, (1,), None, 1))
    with pytest.raises(ValueError, match="empty"):
        make_phi(EnvSpec({}, (1,), None, 1))


def test_encode_chunked_matches_one_pass():
    phi = make_phi(STATE_SPEC, latent_dim=8, hidden=16)
    x = {"state": torch.randn(37, 6)}
    with torch.no_grad():
        torch.testing.assert_close(encode_chunked(phi, x, chunk=10), phi(x))
