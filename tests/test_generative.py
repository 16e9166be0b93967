"""Rectified flow's and DDPM/DDIM's parameterisations and the action normalisation they work in."""

import pytest
import torch

from e3flow.config import E3FlowConfig
from e3flow.generative import Diffusion, RectifiedFlow, make_method
from e3flow.policy import Normalizer


@pytest.fixture
def chunk():
    g = torch.Generator().manual_seed(0)
    return torch.randn(4, 16, 10, generator=g, dtype=torch.float64), torch.randn(4, 16, 10, generator=g, dtype=torch.float64)


def test_sample_prediction_integrates_to_the_predicted_chunk(chunk):
    a, x0 = chunk
    flow = RectifiedFlow(10, prediction="sample")
    oracle = lambda x, t: a  # noqa: E731 - the network that knows the clean chunk
    assert torch.allclose(flow.sample(oracle, x0), a, atol=1e-12)
    assert flow.loss(oracle, a, x0).item() == pytest.approx(0.0, abs=1e-24)
    # the velocity of a sample prediction is (a_hat - x_t) / (1 - t): reading the output as a velocity misses a
    assert not torch.allclose(RectifiedFlow(10, prediction="velocity").sample(oracle, x0), a, atol=1e-3)


def test_velocity_prediction_integrates_the_straight_path(chunk):
    a, x0 = chunk
    flow = RectifiedFlow(10, prediction="velocity")
    oracle = lambda x, t: a - x0  # noqa: E731 - the straight path's constant velocity
    assert torch.allclose(flow.sample(oracle, x0), a, atol=1e-12)
    assert flow.loss(oracle, a, x0).item() == pytest.approx(0.0, abs=1e-24)


def test_unknown_prediction_is_refused():
    with pytest.raises(ValueError, match="prediction"):
        E3FlowConfig(prediction="noise")
    with pytest.raises(ValueError, match="prediction"):
        RectifiedFlow(10, prediction="x")
    with pytest.raises(ValueError, match="for method 'rectified_flow'"):
        E3FlowConfig(prediction="epsilon")
    with pytest.raises(ValueError, match="for method 'ddim'"):
        E3FlowConfig(method="ddim", prediction="velocity")
    with pytest.raises(ValueError, match="prediction"):
        Diffusion(100, 10, True, prediction="velocity")


@pytest.mark.parametrize("method, steps", [("ddim", 10), ("ddpm", 100)])
def test_diffusion_sample_prediction_lands_on_the_predicted_chunk(chunk, method, steps):
    """The default for DDPM/DDIM: an exact network gives the clean chunk (and zero loss), one 0.01 off stays
    about 0.01 off."""
    a, x0 = chunk
    diffusion = make_method(E3FlowConfig(method=method))
    assert diffusion.prediction == "sample" and diffusion.steps == steps
    noise = torch.randn(a.shape[0], steps, *a.shape[1:], dtype=a.dtype, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(diffusion.sample(lambda x, t: a, x0, noise), a, atol=1e-9)
    assert diffusion.loss(lambda x, t: a, a, x0).item() == pytest.approx(0.0, abs=1e-24)
    assert (diffusion.sample(lambda x, t: a + 0.01, x0, noise) - a).abs().max() < 0.03


def test_epsilon_prediction_multiplies_the_first_steps_error_by_2000(chunk):
    """Why the default is "sample": the noise prediction trains on the noise, and its clean-chunk estimate at the
    first sampling step divides by sqrt(alpha_bar) = 4.9e-4 of the squared-cosine schedule."""
    a, x0 = chunk
    eps = Diffusion(100, 1, deterministic=True, prediction="epsilon")  # one step: the estimate is the sample
    assert eps.loss(lambda x, t: x0, a, x0).item() == pytest.approx(0.0, abs=1e-24)  # trains on the noise
    ab = eps.alpha_bar[-1].item()

    def noise_off(x, t):  # the noise that explains x given the clean chunk, 0.01 off
        return (x - ab ** 0.5 * a) / (1 - ab) ** 0.5 + 0.01

    err = (eps.sample(noise_off, x0) - a).abs().max().item()
    assert err == pytest.approx(0.01 * ((1 - ab) / ab) ** 0.5, rel=1e-6) and err > 20
    sample = Diffusion(100, 1, deterministic=True, prediction="sample")
    assert (sample.sample(lambda x, t: a + 0.01, x0) - a).abs().max().item() == pytest.approx(0.01)


def test_action_positions_get_unit_rms_and_the_cloud_keeps_the_unit_ball():
    g = torch.Generator().manual_seed(1)
    S, To, T = 64, 2, 16
    eef = torch.randn(S, To, 3, generator=g) * 0.02 + torch.tensor([0.3, 0.0, 0.2])
    action = torch.randn(S, T, 10, generator=g)
    action[..., :3] = eef[:, -1:] + 0.03 * torch.randn(S, T, 3, generator=g)
    n = Normalizer()
    n.fit(point_cloud=torch.randn(S, To, 8, 6, generator=g), eef_pos=eef, gripper=torch.rand(S, To, 2, generator=g),
          action=action)
    center = eef[:, -1]
    x = n.action(action, center)
    assert x[..., :3].square().mean().sqrt().item() == pytest.approx(1.0, rel=1e-5)  # unit per-axis RMS
    offsets = torch.cat([(action[..., :3] - center[:, None]).norm(dim=-1).flatten(),
                         (eef - center[:, None]).norm(dim=-1).flatten()])
    assert n.pos_scale.item() == pytest.approx(offsets.max().item())  # the cloud and eef: the unit ball
    assert torch.allclose(n.unnormalize_action(x, center)[..., :3], action[..., :3], atol=1e-6)
