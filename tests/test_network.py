"""The network of SPEC section 4: architecture, initialisation, input scaling, guards."""

from __future__ import annotations

import pytest
import torch

from cfd.scene import load_scene
from pinn.network import FRACTION_OUTPUT_BIAS, GranularPINN
from pinn.residuals import residual_scales, jet_residuals


@pytest.fixture(scope="module")
def scene():
    return load_scene("pipe")


def test_architecture_and_initialisation(scene):
    model = GranularPINN.for_scene(scene, generator=torch.Generator().manual_seed(0))
    shapes = [tuple(layer.weight.shape) for layer in model.layers]
    assert shapes == [(60, 2)] + [(60, 60)] * 4 + [(4, 60)]
    for layer in model.layers[:-1]:
        assert torch.count_nonzero(layer.bias) == 0
    assert model.layers[-1].bias.tolist() == pytest.approx([0.0, 0.0, FRACTION_OUTPUT_BIAS, 0.0])
    hidden = model.layers[2].weight.detach()
    assert float(hidden.std()) == pytest.approx((2.0 / 120.0) ** 0.5, rel=0.1)  # Xavier normal


def test_initial_fraction_is_near_the_papers_prior(scene):
    """With tiny weights the output is its bias: eps_max * sigmoid(-0.1) ~ 0.30."""
    model = GranularPINN.for_scene(scene)
    with torch.no_grad():
        model.layers[-1].weight.zero_()
    fields = model(torch.tensor([[0.0, 0.4]]))
    assert float(fields.eps_s) == pytest.approx(0.63 * torch.sigmoid(torch.tensor(-0.1)).item())
    assert float(fields.u_x) == 0.0 and float(fields.u_z) == 0.0


def test_input_scaling_maps_the_domain_to_the_unit_square(scene):
    model = GranularPINN.for_scene(scene)
    corners = torch.tensor([[-0.06, 0.0], [0.06, 0.84]])
    scaled = corners * model.input_scale + model.input_offset
    assert torch.allclose(scaled, torch.tensor([[-1.0, -1.0], [1.0, 1.0]]), atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bias", [-1e4, -50.0, 50.0, 1e4])
def test_extreme_preactivations_stay_admissible_without_nan_gradients(scene, dtype, bias):
    model = GranularPINN.for_scene(scene, generator=torch.Generator().manual_seed(1)).to(dtype)
    with torch.no_grad():
        model.layers[-1].bias[2:] = bias
    points = torch.tensor([[-0.05, 0.1], [0.0, 0.4], [0.05, 0.8]], dtype=dtype)
    fields = model(points)
    eps_max = scene.material.eps_max
    assert bool(((fields.eps_s > 0) & (fields.eps_s < eps_max)).all())
    assert bool((fields.theta_s > 0).all())
    residuals = jet_residuals(model, points, scene)
    scales = residual_scales(scene)
    loss = sum(((residuals[k] / scales[k]) ** 2).mean() for k in residuals) + fields.eps_s.sum()
    loss.backward()
    for parameter in model.parameters():
        assert bool(torch.isfinite(parameter.grad).all())


def test_jet_values_equal_plain_values(scene):
    model = GranularPINN.for_scene(scene, generator=torch.Generator().manual_seed(2)).double()
    points = torch.tensor([[0.01, 0.2], [-0.03, 0.7]], dtype=torch.float64)
    for plain, jet in zip(model(points), model.forward_jets(points)):
        assert torch.allclose(plain, jet.value, rtol=1e-14, atol=1e-15)
