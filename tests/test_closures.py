"""The KTGF closures (paper eqs. 5-14) against hand-computed values, across array
libraries, and in their limits."""

import dataclasses

import numpy as np
import pytest
import torch

from cfd import closures
from cfd.scene import Effects, load_scene

MATERIAL = load_scene("pipe").material

# Worked by hand (calculator, math.sqrt) from the paper's formulas at two states.
HAND = {
    (0.1, 1e-4): dict(g0=2.1807563860131354, p_kin=0.02, p_col=0.01700989981090246,
                      mu_s=0.002332238492491642, lambda_s=0.0007677446632401692,
                      k_s=0.010064724908030499, gamma_s=0.02399202072625531),
    (0.5, 1e-2): dict(g0=13.487154112537395, p_kin=10.0, p_col=262.9995051944792,
                      mu_s=0.9358273068417474, lambda_s=1.1870526504715133,
                      k_s=3.5595695930272493, gamma_s=3709.539532723482),
}


@pytest.mark.parametrize("state", sorted(HAND))
def test_values_match_hand_computation(state):
    eps_s, theta_s = state
    fields = closures.derived_fields(np.array(eps_s), np.array(theta_s), MATERIAL)
    for name, expected in HAND[state].items():
        assert float(fields[name]) == pytest.approx(expected, rel=1e-12), name


def test_numpy_fipy_torch_agree():
    from fipy import CellVariable, Grid2D

    rng = np.random.default_rng(7)
    eps = rng.uniform(0.001, 0.6, size=12)
    theta = 10.0 ** rng.uniform(-8, 0, size=12)
    mesh = Grid2D(nx=3, ny=4)
    by_numpy = closures.derived_fields(eps, theta, MATERIAL)
    by_torch = closures.derived_fields(torch.tensor(eps), torch.tensor(theta), MATERIAL)
    by_fipy = closures.derived_fields(CellVariable(mesh=mesh, value=eps),
                                      CellVariable(mesh=mesh, value=theta), MATERIAL)
    for name, values in by_numpy.items():
        np.testing.assert_allclose(by_torch[name].numpy(), values, rtol=1e-13, err_msg=name)
        np.testing.assert_allclose(np.asarray(by_fipy[name].value), values, rtol=1e-13, err_msg=name)


def test_no_dissipation_for_elastic_particles():
    elastic = dataclasses.replace(MATERIAL, restitution=1.0)
    gamma = closures.dissipation(np.array([0.05, 0.3, 0.6]), np.array([1e-3, 1e-2, 1.0]), elastic)
    assert np.all(gamma == 0.0)


def test_g0_is_guarded_at_and_beyond_packing():
    eps = np.array([0.629, 0.63, 0.7, 1.0])
    g0 = closures.radial_distribution(eps, MATERIAL)
    assert np.all(np.isfinite(g0))
    assert np.all(np.diff(g0) >= 0) and g0[0] < g0[1]
    # torch: finite values and finite gradients at packing
    eps_t = torch.tensor([0.3, 0.63, 0.9], dtype=torch.float64, requires_grad=True)
    g0_t = closures.radial_distribution(eps_t, MATERIAL)
    g0_t.sum().backward()
    assert torch.isfinite(g0_t).all() and torch.isfinite(eps_t.grad).all()


def test_g0_grows_without_bound_towards_packing_and_is_one_when_dilute():
    assert closures.radial_distribution(1e-12, MATERIAL) == pytest.approx(1.0, abs=1e-3)
    assert closures.radial_distribution(0.6299, MATERIAL) > 1e3


def test_collisional_pressure_follows_the_effect_switch():
    eps, theta = np.array(0.4), np.array(0.01)
    with_col = closures.solids_pressure(eps, theta, MATERIAL, Effects())
    without = closures.solids_pressure(eps, theta, MATERIAL, Effects(collisional_stress=False))
    assert without == pytest.approx(closures.kinetic_pressure(eps, theta, MATERIAL))
    assert with_col - without == pytest.approx(closures.collisional_pressure(eps, theta, MATERIAL))


@pytest.mark.parametrize("name", sorted(closures.DERIVED_FIELDS))
def test_every_closure_is_positive_and_scales_with_temperature(name):
    closure = closures.DERIVED_FIELDS[name]
    eps = np.linspace(0.01, 0.6, 7)
    low, high = closure(eps, 1e-4, MATERIAL), closure(eps, 4e-4, MATERIAL)
    assert np.all(low > 0)
    # p ~ Theta, transport coefficients ~ Theta^(1/2), gamma ~ Theta^(3/2)
    exponent = {"p_kin": 1.0, "p_col": 1.0, "gamma_s": 1.5}.get(name, 0.5)
    np.testing.assert_allclose(high / low, 4.0 ** exponent, rtol=1e-12)
