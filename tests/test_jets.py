"""Forward Taylor jets against nested reverse-mode autograd (float64, to 1e-10)."""

from __future__ import annotations

import math

import pytest
import torch

from cfd import closures
from cfd.scene import load_scene
from pinn import jets
from pinn.jets import Jet
from pinn.network import GranularPINN

TOLERANCE = 1e-10


def random_network(seed: int, scene, width: int = 24, layers: int = 3) -> GranularPINN:
    """A float64 network with random weights and biases (not the paper's zero biases)."""
    generator = torch.Generator().manual_seed(seed)
    model = GranularPINN.for_scene(scene, generator=generator, hidden_layers=layers, hidden_width=width).double()
    with torch.no_grad():
        for layer in model.layers:
            layer.bias.copy_(0.3 * torch.randn(layer.bias.shape, generator=generator, dtype=torch.float64))
    return model


def random_points(scene, n: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    unit = torch.rand((n, 2), generator=generator, dtype=torch.float64)
    return unit * torch.tensor([scene.geometry.width, scene.geometry.height], dtype=torch.float64) \
        - torch.tensor([scene.geometry.width / 2, 0.0], dtype=torch.float64)


def autograd_derivatives(f: torch.Tensor, points: torch.Tensor) -> list[torch.Tensor]:
    """(f, f_x, f_z, f_xx, f_xz, f_zz) by nested reverse-mode autograd."""
    (gradient,) = torch.autograd.grad(f.sum(), points, create_graph=True)
    f_x, f_z = gradient[:, 0], gradient[:, 1]
    (grad_x,) = torch.autograd.grad(f_x.sum(), points, create_graph=True)
    (grad_z,) = torch.autograd.grad(f_z.sum(), points, create_graph=True)
    return [f, f_x, f_z, grad_x[:, 0], grad_x[:, 1], grad_z[:, 1]]


def assert_close(actual: torch.Tensor, expected: torch.Tensor, label: str) -> None:
    actual, expected = actual.detach(), expected.detach()
    scale = max(float(expected.abs().max()), 1e-300)
    error = float((actual - expected).abs().max()) / scale
    assert error < TOLERANCE, f"{label}: relative error {error:.3e}"


@pytest.fixture(scope="module")
def scene():
    return load_scene("pipe")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_network_jets_match_nested_autograd(scene, seed):
    model = random_network(seed, scene)
    points = random_points(scene, 64, seed)
    jet_fields = model.forward_jets(points)
    tracked = points.clone().requires_grad_(True)
    plain_fields = model(tracked)
    names = ("f", "f_x", "f_z", "f_xx", "f_xz", "f_zz")
    for field_name, jet, plain in zip(plain_fields._fields, jet_fields, plain_fields):
        expected = autograd_derivatives(plain, tracked)
        for name, actual, reference in zip(names, jet.parts, expected):
            assert_close(actual, reference, f"{field_name} {name}")


def test_closures_on_jets_match_autograd(scene):
    """Every closure, through pow with float exponents, division and the packing clamp."""
    model = random_network(7, scene)
    points = random_points(scene, 48, 7)
    jet_fields = model.forward_jets(points)
    tracked = points.clone().requires_grad_(True)
    fields = model(tracked)
    material = scene.material
    for name, closure in closures.DERIVED_FIELDS.items():
        jet = closure(jet_fields.eps_s, jet_fields.theta_s, material)
        expected = autograd_derivatives(closure(fields.eps_s, fields.theta_s, material), tracked)
        for component, actual, reference in zip(("f", "f_x", "f_z", "f_xx", "f_xz", "f_zz"), jet.parts, expected):
            assert_close(actual, reference, f"{name} {component}")


def test_arithmetic_rules_on_a_known_function():
    """f = x^2 z / (1 + z) ** 0.5 at a point, against hand derivatives."""
    x0, z0 = 0.7, 1.3
    x = Jet((torch.tensor([x0], dtype=torch.float64), torch.ones(1, dtype=torch.float64),
             *(torch.zeros(1, dtype=torch.float64) for _ in range(4))))
    z = Jet((torch.tensor([z0], dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
             torch.ones(1, dtype=torch.float64), *(torch.zeros(1, dtype=torch.float64) for _ in range(3))))
    f = x * x * z / (1.0 + z) ** 0.5
    s = 1.0 + z0
    g = z0 * s ** -0.5  # z / sqrt(1 + z)
    g_z = s ** -0.5 - 0.5 * z0 * s ** -1.5
    g_zz = -s ** -1.5 + 0.75 * z0 * s ** -2.5
    expected = [x0 ** 2 * g, 2 * x0 * g, x0 ** 2 * g_z, 2 * g, 2 * x0 * g_z, x0 ** 2 * g_zz]
    for actual, wanted in zip(f.parts, expected):
        assert math.isclose(float(actual), wanted, rel_tol=1e-13)


def test_clip_zeroes_derivatives_where_active():
    values = torch.tensor([-1.0, 0.5, 2.0], dtype=torch.float64)
    ones = torch.ones(3, dtype=torch.float64)
    jet = Jet((values, ones, 2 * ones, 3 * ones, 4 * ones, 5 * ones)).clip(0.0, 1.0)
    assert torch.equal(jet.value, torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64))
    for part in jet.parts[1:]:
        assert torch.equal(part == 0, torch.tensor([True, False, True]))
    assert jets.clip(values, 0.0, 1.0).tolist() == [0.0, 0.5, 1.0]


def test_derivative_lowers_the_order():
    parts = [torch.full((2,), float(k), dtype=torch.float64) for k in range(6)]
    jet = Jet(parts)
    assert jet.dx.order == 1 and jet.dx.parts[0][0] == 1 and jet.dx.parts[1][0] == 3 and jet.dx.parts[2][0] == 4
    assert jet.dz.parts[0][0] == 2 and jet.dz.parts[1][0] == 4 and jet.dz.parts[2][0] == 5
    first = jet.truncate(1)
    assert isinstance(first.dx, torch.Tensor) and first.dx[0] == 1
    assert (jet * first).order == 1


def test_reflected_operators_and_constants():
    value = torch.tensor([2.0], dtype=torch.float64)
    jet = Jet((value, torch.ones(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)))
    for result, expected_value, expected_dx in (
        (3.0 - jet, 1.0, -1.0), (3.0 / jet, 1.5, -0.75), (torch.tensor([3.0], dtype=torch.float64) * jet, 6.0, 3.0),
        (jet - 1.0, 1.0, 1.0), (-jet, -2.0, -1.0), (jet ** 3, 8.0, 12.0),
    ):
        assert math.isclose(float(result.value), expected_value) and math.isclose(float(result.dx), expected_dx)
