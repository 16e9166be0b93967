"""Rectified flow's two parameterisations and the action normalisation they work in."""

import pytest
import torch

from e3flow.config import E3FlowConfig
from e3flow.generative import RectifiedFlow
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
