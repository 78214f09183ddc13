"""The steady residuals: jets against nested autograd, exact solutions, and consistency
of the same residual code on gridded fields (finite-difference jets)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from cfd.scene import Effects, Friction, load_scene
from pinn.jets import Jet
from pinn.network import Fields, GranularPINN
from pinn.residuals import (EQUATIONS, JET_CALCULUS, autograd_residuals, autograd_wall_residuals,
                            axis_derivatives, finite_difference_residuals, jet_residuals, jet_wall_residuals,
                            residual_scales, steady_residuals, wall_points)

REPOSITORY = Path(__file__).resolve().parents[1]
BASE = load_scene("pipe")

#: One scene per effect switched off, plus gravity on: the residual must honour each.
EFFECT_VARIANTS = {
    "paper": BASE.effects,
    "gravity": dataclasses.replace(BASE.effects, gravity=(0.0, -9.81)),
    "gravity_x": dataclasses.replace(BASE.effects, gravity=(3.0, 0.0)),
    "no_collisional_stress": dataclasses.replace(BASE.effects, collisional_stress=False),
    "no_bulk_viscosity": dataclasses.replace(BASE.effects, bulk_viscosity=False),
    "no_conduction": dataclasses.replace(BASE.effects, conduction=False),
    "no_dissipation": dataclasses.replace(BASE.effects, dissipation=False),
    "none": Effects(collisional_stress=False, bulk_viscosity=False, conduction=False, dissipation=False),
}


def scene_with(effects: Effects | None = None, restitution: float | None = None):
    scene = BASE if effects is None else dataclasses.replace(BASE, effects=effects)
    if restitution is not None:
        scene = dataclasses.replace(scene, material=dataclasses.replace(scene.material, restitution=restitution))
    return scene


def random_network(seed: int) -> GranularPINN:
    generator = torch.Generator().manual_seed(seed)
    model = GranularPINN.for_scene(BASE, generator=generator, hidden_layers=3, hidden_width=20).double()
    with torch.no_grad():
        for layer in model.layers:
            layer.bias.copy_(0.3 * torch.randn(layer.bias.shape, generator=generator, dtype=torch.float64))
        model.layers[-1].bias[1] += 2.0  # a flow along z, as in the pipe
        model.layers[-1].bias[3] -= 5.0  # theta ~ 1e-2 m2 s-2
    return model


def random_points(n: int, seed: int) -> torch.Tensor:
    unit = torch.rand((n, 2), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return unit * torch.tensor([0.12, 0.84], dtype=torch.float64) - torch.tensor([0.06, 0.0], dtype=torch.float64)


@pytest.mark.parametrize("variant", sorted(EFFECT_VARIANTS))
def test_jet_residuals_match_nested_autograd(variant):
    scene = scene_with(EFFECT_VARIANTS[variant])
    model = random_network(sorted(EFFECT_VARIANTS).index(variant))
    points = random_points(50, 3)
    by_jets = jet_residuals(model, points, scene)
    by_autograd = autograd_residuals(model, points, scene)
    for equation in EQUATIONS:
        expected = by_autograd[equation].detach()
        error = float((by_jets[equation].detach() - expected).abs().max() / expected.abs().max())
        assert error < 1e-10, f"{variant} {equation}: relative error {error:.2e}"


@pytest.mark.parametrize("model_name, eps_min", [("johnson-jackson", 0.2), ("schaeffer", 0.25)])
def test_frictional_stress_jets_match_nested_autograd(model_name, eps_min):
    """The frictional terms (plastic pressure, Schaeffer's strain-rate dependent
    viscosity) through jets equal nested autograd; the onset is set low so that the
    random network's eps_s (about 0.3) lies mostly in the frictional range."""
    scene = dataclasses.replace(BASE, effects=dataclasses.replace(BASE.effects, frictional_stress=True),
                                friction=Friction(model=model_name, eps_min=eps_min))
    model = random_network(11)
    points = random_points(60, 7)
    by_jets = jet_residuals(model, points, scene, terms=True)
    by_autograd = autograd_residuals(model, points, scene, terms=True)
    for equation in ("momentum_x", "momentum_z"):
        friction = by_autograd[equation]["friction"].detach()
        assert int((friction != 0).sum()) >= 30, "the frictional term should act at most points"
        error = float((by_jets[equation]["friction"].detach() - friction).abs().max() / friction.abs().max())
        assert error < 1e-10, f"{model_name} {equation}: relative error {error:.2e}"
    plain = jet_residuals(model, points, dataclasses.replace(scene, effects=BASE.effects), terms=True)
    for equation in EQUATIONS:
        assert "friction" not in plain[equation]
        for term, values in plain[equation].items():
            assert torch.equal(values.detach() if isinstance(values, torch.Tensor) else values.value.detach(),
                               _value(by_jets[equation][term])), f"{equation} {term} changed by friction"


#: One scene per wall model the PINN's wall residuals build.
WALL_SCENES = {
    "no-slip": BASE,
    "free-slip": dataclasses.replace(BASE, walls=dataclasses.replace(BASE.walls, velocity="free-slip")),
    "johnson-jackson": load_scene("stability_johnson_jackson"),
    "johnson-jackson with friction": dataclasses.replace(
        load_scene("stability_hopper_like"), friction=Friction(model="johnson-jackson", angle=28.5, eps_min=0.1)),
}


@pytest.mark.parametrize("name", sorted(WALL_SCENES))
def test_wall_residual_jets_match_nested_autograd(name):
    scene = WALL_SCENES[name]
    model = random_network(3)
    points = torch.tensor(wall_points(scene)[::7], dtype=torch.float64)
    jet, reference = jet_wall_residuals(model, points, scene), autograd_wall_residuals(model, points, scene)
    assert set(jet) == {"momentum_x", "momentum_z", "energy"}
    for equation in jet:
        scale = float(reference[equation].detach().abs().max())
        assert scale > 0.0 and float((jet[equation] - reference[equation]).detach().abs().max()) <= 1e-10 * scale


def _value(item):
    return item.detach() if isinstance(item, torch.Tensor) else item.value.detach()


def test_training_gradients_match_nested_autograd():
    """The weight gradient of the residual loss is the same through either derivative path."""
    scene = scene_with()
    points = random_points(40, 4)
    scales = residual_scales(scene)
    gradients = []
    for residuals_of in (jet_residuals, autograd_residuals):
        model = random_network(5)
        residuals = residuals_of(model, points, scene)
        sum(((residuals[k] / scales[k]) ** 2).mean() for k in EQUATIONS).backward()
        gradients.append(torch.cat([p.grad.ravel() for p in model.parameters()]))
    assert float((gradients[0] - gradients[1]).abs().max() / gradients[1].abs().max()) < 1e-10


def uniform_network(u_x: float, u_z: float, fraction_preactivation: float, temperature_preactivation: float):
    model = GranularPINN.for_scene(BASE).double()
    with torch.no_grad():
        for layer in model.layers:
            layer.weight.zero_()
        model.layers[-1].bias.copy_(torch.tensor([u_x, u_z, fraction_preactivation, temperature_preactivation]))
    return model


@pytest.mark.parametrize("variant", sorted(EFFECT_VARIANTS))
def test_uniform_flow_at_unit_restitution_is_an_exact_solution(variant):
    """Uniform eps, u, theta with e = 1 (no dissipation): every residual vanishes; with
    gravity only the weight is left in the momentum balance."""
    scene = scene_with(EFFECT_VARIANTS[variant], restitution=1.0)
    model = uniform_network(0.3, 2.0, -1.0, -6.0)
    points = random_points(30, 6)
    eps = float(model(points[:1]).eps_s.detach())
    rho = scene.material.particle_density
    g_x, g_z = scene.effects.gravity
    expected = {"mass": 0.0, "momentum_x": -eps * rho * g_x, "momentum_z": -eps * rho * g_z, "energy": 0.0}
    for residuals in (jet_residuals(model, points, scene), autograd_residuals(model, points, scene)):
        for equation in EQUATIONS:
            values = residuals[equation].detach()
            assert torch.allclose(values, torch.full_like(values, expected[equation]), rtol=1e-12, atol=1e-300), \
                f"{variant} {equation}"


def test_uniform_flow_with_inelastic_collisions_only_dissipates():
    scene = scene_with(restitution=0.95)
    model = uniform_network(0.0, 2.0, -1.0, -6.0)
    points = random_points(10, 7)
    balance = steady_residuals(model.forward_jets(points), scene, JET_CALCULUS, terms=True)
    assert float(balance["energy"]["dissipation"].min()) > 0.0
    for equation, terms in balance.items():
        for name, value in terms.items():
            if (equation, name) != ("energy", "dissipation"):
                assert float(torch.as_tensor(value).abs().max()) == 0.0, (equation, name)


# -- the same residual on gridded fields ------------------------------------------------
def manufactured_fields(x, z):
    """A smooth pipe-like field in plain arithmetic, so it runs on numpy grids and on jets."""
    s = x * (2.0 / 0.12)
    zeta = z / 0.84
    return {
        "u_x": -0.05 * s * (1.0 - s * s) / (1.0 + 3.0 * zeta),
        "u_z": 2.0 * (1.0 - 0.5 * s * s) * (1.0 + 0.1 * zeta),
        "eps_s": 0.1 + 0.2 * (1.0 - s * s) * zeta / (0.2 + zeta),
        "theta_s": 1e-3 * (1.0 + 4.0 * s * s) / (1.0 + 2.0 * zeta),
    }


def exact_residuals(x: np.ndarray, z: np.ndarray, scene) -> dict[str, np.ndarray]:
    xx, zz = np.meshgrid(x, z)
    ones = torch.ones(xx.size, dtype=torch.float64)
    zeros = torch.zeros(xx.size, dtype=torch.float64)
    x_jet = Jet((torch.as_tensor(xx.ravel()), ones, zeros, zeros, zeros, zeros))
    z_jet = Jet((torch.as_tensor(zz.ravel()), zeros, ones, zeros, zeros, zeros))
    fields = manufactured_fields(x_jet, z_jet)
    residuals = steady_residuals(Fields(**fields), scene, JET_CALCULUS)
    return {k: v.numpy().reshape(xx.shape) for k, v in residuals.items()}


def _difference_errors(grids, spacing=np.linspace):
    """Largest error of the finite-difference residuals of the manufactured field
    against its exact ones, relative to the exact residual's largest value, per
    equation, on ``grids`` points per axis, at the points of the coarsest grid two or
    more cells from its edges."""
    scene = scene_with()
    errors = []
    for count in grids:
        refinement = (count - 1) // (grids[0] - 1)
        x = spacing(-0.05, 0.05, count)
        z = spacing(0.2, 0.6, count)
        xx, zz = np.meshgrid(x, z)
        by_differences = finite_difference_residuals(x, z, manufactured_fields(xx, zz), scene)
        exact = exact_residuals(x, z, scene)
        interior = (slice(2 * refinement, -2 * refinement, refinement),) * 2  # the same points on every grid
        errors.append({k: np.abs(by_differences[k] - exact[k])[interior].max() / np.abs(exact[k]).max()
                       for k in EQUATIONS})
    return errors


def test_finite_difference_residuals_converge_at_fourth_order_on_a_uniform_grid():
    errors = _difference_errors((21, 41))
    for equation in EQUATIONS:
        order = np.log2(errors[0][equation] / errors[1][equation])
        assert errors[1][equation] < 1e-5, equation
        assert order > 3.8, f"{equation}: observed order {order:.2f}"


def test_finite_difference_residuals_converge_at_second_order_on_a_stretched_grid():
    """A geometric grid (each step 1.5 % longer than the last, so refined grids keep the
    coarse points only approximately; compared at the coarse grid's points anyway, since
    the stretch is smooth) falls back to numpy's second-order differences."""
    def stretched(start, stop, count):
        steps = 1.015 ** (np.arange(count - 1) * 20.0 / (count - 1))
        return start + (stop - start) * np.concatenate([[0.0], np.cumsum(steps)]) / steps.sum()

    errors = _difference_errors((21, 41), spacing=stretched)
    for equation in EQUATIONS:
        order = np.log2(errors[0][equation] / errors[1][equation])
        assert 1.8 < order < 2.3, f"{equation}: observed order {order:.2f}"
    # the stretched axis is not given the uniform five-point stencils: second-order
    # differences are exact for a quadratic on any grid, edges included (f' = 2x, f'' = 2),
    # which the five-point ones with a mean step would not be
    x = stretched(0.0, 1.0, 11)
    first, second = axis_derivatives(x ** 2, x, axis=0)
    assert np.allclose(first, 2.0 * x, rtol=0.0, atol=1e-9)
    assert np.allclose(second, 2.0, rtol=0.0, atol=1e-7)


def test_axis_derivatives_are_exact_for_a_quartic_inside_a_uniform_grid():
    """The five-point stencils differentiate polynomials up to degree 4 exactly: for
    f = x^4, f' = 4 x^3 and f'' = 12 x^2 to round-off at every point two cells from the
    edges; next to an edge the second derivative is the compact three-point one."""
    x = np.linspace(0.0, 1.0, 11)
    values = np.repeat((x ** 4)[None, :], 3, axis=0)
    first, second = axis_derivatives(values, x, axis=1)
    assert np.allclose(first[:, 2:-2], 4.0 * x[2:-2] ** 3, rtol=0.0, atol=1e-12)
    assert np.allclose(second[:, 2:-2], 12.0 * x[2:-2] ** 2, rtol=0.0, atol=1e-10)
    # next to the edge the compact stencil: (f2 - 2 f1 + f0) / h^2 by hand at x = 0.1
    assert second[0, 1] == pytest.approx((0.2 ** 4 - 2.0 * 0.1 ** 4) / 0.01, rel=1e-12)
    # along the other axis, three points (numpy's second-order differences): a constant
    along_z, _ = axis_derivatives(values, np.array([0.0, 1.0, 2.0]), axis=0)
    assert np.allclose(along_z, 0.0)


def _reference(name: str = "pipe") -> Path:
    return REPOSITORY / "results" / "reference" / f"{name}.nc"


def developed_region_balance(path: Path) -> dict[str, dict[str, float]]:
    """RMS over the developed region (:mod:`pinn.consistency`: z > 0.15 m, two cells
    off the walls and the outlet) of each residual, of its largest term, and for
    momentum of the residual with the paper's printed sign of div(tau)."""
    from pinn.consistency import developed_region, equation_balance
    from pipeline import io

    reference = io.read_field(path)
    scene = load_scene(reference.attrs.get("scene", "pipe"))
    x, z = reference["x"].values, reference["z"].values
    balance = equation_balance(x, z, {name: reference[name].values for name in Fields._fields}, scene)
    region = developed_region(x, z, 0.15)

    def rms(values):
        return float(np.sqrt(np.mean(values[region] ** 2)))

    result = {}
    for equation, terms in balance.items():
        residual = sum(terms.values())
        entry = {"residual": rms(residual),
                 "largest_term": max(rms(term) for name, term in terms.items() if name != "carried_mass_imbalance")}
        if equation.startswith("momentum"):
            entry["paper_sign"] = rms(residual - 2.0 * terms["stress"])
        result[equation] = entry
    return result


@pytest.mark.skipif(not _reference().is_file(), reason="no CFD reference results/reference/pipe.nc yet")
def test_cfd_reference_satisfies_the_pinn_residual_in_the_developed_region():
    """The PINN's residual code on the CFD reference (finite-difference jets): small
    against the size of its terms, and the corrected sign of div(tau) fits the CFD
    field far better than the paper's printed one (a sign or closure mismatch between
    the two stages would show here). Measured on pipe.nc (80 x 560, van Leer) with the
    fourth-order differences: residual / largest term 0.059 (mass), 0.077 (x), 0.033 (z),
    0.042 (energy); the upwind 80 x 560 field gives 0.11, 0.10, 0.075, 0.060. The
    paper's sign fits 6x (x) and 17x (z) worse."""
    balance = developed_region_balance(_reference())
    for equation, entry in balance.items():
        assert entry["residual"] < 0.2 * entry["largest_term"], (equation, entry)
        if equation.startswith("momentum"):
            assert entry["residual"] < 0.5 * entry["paper_sign"], (equation, entry)
