"""Johnson-Jackson walls and the frictional stress: their limits, hand values of the
closures, and that a switch adds nothing where its physics does not act."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from cfd import closures, solver
from cfd.errors import BadInput
from cfd.linear import REUSE_TOLERANCE
from cfd.scene import Friction, load_scene, parse_scene
from pinn.network import Fields
from pinn.residuals import AutogradCalculus, wall_points, wall_residuals

BASE = load_scene("pipe_tiny")


def channel(walls=None, friction=None, effects=None, material=None, end=0.3):
    """A 10 x 70 pipe_tiny channel to ``end`` with the given parts replaced."""
    scene = dataclasses.replace(
        BASE, grid=dataclasses.replace(BASE.grid, nx=10, nz=70),
        time=dataclasses.replace(BASE.time, end=end, average_start=end / 2, average_end=end))
    parts = {"walls": walls, "friction": friction, "effects": effects, "material": material}
    return dataclasses.replace(scene, **{k: v for k, v in parts.items() if v is not None})


def walls(velocity, theta="adiabatic", specularity=0.0):
    return dataclasses.replace(BASE.walls, velocity=velocity, theta=theta, specularity=specularity)


def mean(scene):
    return solver.run(scene).mean


@pytest.fixture(scope="module")
def wall_runs():
    runs = {
        "no-slip": mean(channel(walls("no-slip"))),
        "free-slip": mean(channel(walls("free-slip"))),
        "jj-0": mean(channel(walls("johnson-jackson", specularity=0.0))),
        "jj-0.5": mean(channel(walls("johnson-jackson", specularity=0.5))),
        # beyond the physical [0, 1]: the limit of a wall coefficient C -> infinity
        "jj-1e9": mean(channel(walls("johnson-jackson", specularity=1e9))),
    }
    return runs


#: RMS scale below which a field counts as zero: u_x of these symmetric channels is
#: round-off (1e-16 m/s), measured against the inlet speed.
FLOORS = {"u_x": BASE.inlet.u_z}


def _relative(a, b, name=""):
    scale = max(float(np.sqrt(np.mean(b ** 2))), FLOORS.get(name, 0.0))
    return float(np.sqrt(np.mean((a - b) ** 2))) / scale


def test_zero_specularity_is_free_slip(wall_runs):
    for name in solver.PRIMARY:
        assert _relative(wall_runs["jj-0"][name], wall_runs["free-slip"][name], name) < 1e-12, name


def test_a_large_wall_coefficient_approaches_no_slip(wall_runs):
    for name in ("u_z", "eps_s", "theta_s"):
        assert _relative(wall_runs["jj-1e9"][name], wall_runs["no-slip"][name]) < 1e-5, name
    # and it is a limit, not the no-slip code path: the free-slip field is far away
    assert _relative(wall_runs["free-slip"]["u_z"], wall_runs["no-slip"]["u_z"]) > 1e-2


def test_partial_slip_lies_between_the_limits(wall_runs):
    wall = {name: run["u_z"][:, 0] for name, run in wall_runs.items()}
    assert np.all(wall["no-slip"] < wall["jj-0.5"]) and np.all(wall["jj-0.5"] < wall["free-slip"])


def test_johnson_jackson_energy_flux_limits():
    """Elastic walls without slip exchange no granular energy: the adiabatic wall. With
    e_w < 1 the wall collisions cool the wall cells."""
    elastic = dataclasses.replace(BASE.material, wall_restitution=1.0)
    adiabatic = mean(channel(walls("johnson-jackson", "adiabatic", 0.0), material=elastic))
    flux = mean(channel(walls("johnson-jackson", "johnson-jackson", 0.0), material=elastic))
    for name in solver.PRIMARY:
        assert _relative(flux[name], adiabatic[name], name) < 1e-12, name
    inelastic = dataclasses.replace(BASE.material, wall_restitution=0.5)
    cooled = mean(channel(walls("johnson-jackson", "johnson-jackson", 0.0), material=inelastic))
    assert np.all(cooled["theta_s"][:, 0] < adiabatic["theta_s"][:, 0])


def test_slip_heats_the_wall():
    """At equal wall restitution 1, the slip work C u_w^2 is a granular energy source."""
    elastic = dataclasses.replace(BASE.material, wall_restitution=1.0)
    adiabatic = mean(channel(walls("johnson-jackson", "adiabatic", 0.5), material=elastic))
    heated = mean(channel(walls("johnson-jackson", "johnson-jackson", 0.5), material=elastic))
    assert np.all(heated["theta_s"][:, 0] > adiabatic["theta_s"][:, 0])


# ----------------------------------------------------------------- the closures by hand

MATERIAL = BASE.material  # eps_max 0.63


def test_johnson_jackson_plastic_pressure_by_hand():
    friction = Friction(model="johnson-jackson", eps_min=0.5)
    # 0.05 Pa (0.6 - 0.5)^2 / (0.63 - 0.6)^5 = 0.05 * 0.01 / 2.43e-8
    assert closures.frictional_pressure(0.6, friction, MATERIAL) == pytest.approx(20576.13, rel=1e-6)
    assert closures.frictional_pressure(0.45, friction, MATERIAL) == 0.0
    eps = np.array([0.49, 0.5, 0.55, 0.6, 0.62, 0.629])
    pressure = closures.frictional_pressure(eps, friction, MATERIAL)
    assert pressure[0] == pressure[1] == 0.0 and np.all(np.diff(pressure[1:]) > 0)


def test_schaeffer_plastic_pressure_by_hand():
    friction = Friction(model="schaeffer", eps_min=0.59)
    assert closures.frictional_pressure(0.6, friction, MATERIAL) == pytest.approx(1e24 * 1e-20, rel=1e-6)


def test_strain_rate_invariant_of_simple_shear_and_of_pure_extension():
    # simple shear du_z/dx = g: D_xz = g/2, I_2D = g^2 / 4
    assert closures.strain_rate_invariant(0.0, 0.0, 4.0, 0.0) == pytest.approx(4.0)
    # planar extension du_x/dx = a = -du_z/dz: 1/6 (4a^2 + a^2 + a^2) = a^2
    assert closures.strain_rate_invariant(3.0, 0.0, 0.0, -3.0) == pytest.approx(9.0)


def test_frictional_shear_stress_reaches_the_coulomb_yield():
    """In simple shear the stress mu_f g tends to p_f sin(phi) as the shear grows
    (Coulomb friction); at vanishing shear mu_f tends to its ceiling."""
    friction = Friction(eps_min=0.5, angle=30.0, viscosity_max=1e3)
    yield_stress = closures.frictional_pressure(0.6, friction, MATERIAL) * math.sin(math.radians(30.0))
    for shear, tolerance in ((1e4, 2e-3), (1e6, 2e-5)):
        mu = closures.frictional_viscosity(0.6, shear ** 2 / 4.0, friction, MATERIAL)
        assert mu * shear == pytest.approx(yield_stress, rel=tolerance)
    assert closures.frictional_viscosity(0.6, 0.0, friction, MATERIAL) == pytest.approx(1e3, rel=1e-4)
    assert closures.frictional_viscosity(0.4, 1.0, friction, MATERIAL) == 0.0


def test_friction_changes_nothing_below_its_onset():
    """With the onset above every solid fraction of the dilute flow, frictional_stress
    on gives the field of frictional_stress off, bit for bit."""
    plain = mean(channel())
    assert plain["eps_s"].max() < 0.6
    friction_on = dataclasses.replace(BASE.effects, frictional_stress=True)
    with_friction = mean(channel(effects=friction_on, friction=Friction(eps_min=0.6)))
    for name in solver.PRIMARY:
        np.testing.assert_array_equal(with_friction[name], plain[name])


def test_the_open_outlet_carries_no_frictional_pressure():
    """A uniform dense bed has no pressure gradient inside; at the open outlet the
    frictional pressure p_f, a stress of enduring contacts, is not carried across, so
    the outlet row alone feels it as a push outwards, -p_f / dz; the kinetic-collisional
    pressure keeps its zero-gradient outlet, and without friction nothing changes."""
    friction = Friction(eps_min=0.5)
    dense = channel(friction=friction, effects=dataclasses.replace(BASE.effects, frictional_stress=True))
    eps = np.full((dense.grid.nz, dense.grid.nx), 0.6)
    theta = np.full_like(eps, 1e-3)
    p_f = closures.frictional_pressure(0.6, friction, dense.material)
    assert p_f > 1e3
    for scene, push in ((dense, -p_f / dense.dz), (channel(), 0.0)):
        numerics = solver.KTGFSolver(scene)
        p = numerics.pressure(eps, theta)
        grad_x, grad_z = numerics.pressure_gradient(p, numerics.outlet_pressure(p, eps, theta))
        assert np.all(grad_x == 0.0) and np.all(grad_z[:-1] == 0.0)
        np.testing.assert_allclose(grad_z[-1], push, rtol=1e-12, atol=0.0)
    # the references made before this outlet are stale only where friction is on
    assert solver.solver_version(dense) != solver.solver_version(channel()) == solver.SOLVER_VERSION


def test_friction_and_wall_keys_are_validated():
    text = (BASE.source_text.replace('theta = "adiabatic"', 'theta = "adiabatic"\nspecularity = 1.5'))
    with pytest.raises(BadInput, match="walls.specularity"):
        parse_scene(text, origin="bad.toml")
    for table, problem in (('[friction]\nmodel = "coulomb"\n', "friction.model"),
                           ("[friction]\nangle = 95.0\n", "friction.angle"),
                           ("[friction]\neps_min = 0.7\n", "friction.eps_min"),
                           ('[expect]\noutcome = "explodes"\n', "expect.outcome")):
        with pytest.raises(BadInput, match=problem):
            parse_scene(BASE.source_text + "\n" + table, origin="bad.toml")


@pytest.fixture(scope="module")
def dense_bed():
    """stability_dense_inlet on 10 x 70 cells at t = 0.4 s: a frictional bed (eps up
    to 0.60, above eps_min = 0.5) fed at 0.5 from the inlet; run with the SIMPLE
    correction, 8 sweeps and exact linear solves."""
    dense = load_scene("stability_dense_inlet")
    scene = dataclasses.replace(
        dense, grid=dataclasses.replace(dense.grid, nx=10, nz=70),
        time=dataclasses.replace(dense.time, end=0.4, average_start=0.3, average_end=0.4),
        solver=dataclasses.replace(dense.solver, correction="simple", max_sweeps=8,
                                   linear_tolerance=REUSE_TOLERANCE))
    fields = solver.run(scene).state.fields
    assert fields["eps_s"].max() > 0.59
    return scene, fields


def _step(scene, fields, dt, correction):
    """One step to a sweep tolerance of 1e-9: (fields, sweeps), or the StepTrip."""
    tight = dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, correction=correction,
                                                                  tolerance=1e-9, max_sweeps=200))
    try:
        new, sweeps, _ = solver.KTGFSolver(tight).advance(fields, dt, solver.initial_state(tight).counters)
    except solver.StepTrip as trip:
        return trip
    return new, sweeps


def test_simplec_changes_the_sweeps_not_the_step(dense_bed):
    """SIMPLEC's correction coefficient leaves Rhie-Chow and every equation as they
    were: a step converged tightly lands on the same fields as SIMPLE's (measured at
    dt = 5e-4 s: 5e-9 of u_x's RMS, 1e-9 of theta_s's, 2e-10 and below for u_z and
    eps_s). Where Schaeffer's viscosity is large, the SIMPLE correction hardly moves
    the bed, and at dt = 2e-3 s its sweeps diverge; SIMPLEC's converge (in 147 sweeps)."""
    scene, fields = dense_bed
    (simple, _), (simplec, _) = (_step(scene, fields, 5e-4, c) for c in ("simple", "simplec"))
    for name in solver.PRIMARY:
        assert _relative(simplec[name], simple[name], name) < 1e-7, name
    assert isinstance(_step(scene, fields, 2e-3, "simple"), solver.StepTrip)
    long_step = _step(scene, fields, 2e-3, "simplec")
    assert not isinstance(long_step, solver.StepTrip), long_step
    assert np.all(long_step[0]["eps_s"] < scene.material.eps_max)


def test_backends_agree_with_slip_walls_and_friction():
    """The FiPy-terms backend and the direct assembly through the solver on the dense
    standpipe (Johnson-Jackson walls, both conditions; frictional stress acting above
    eps 0.5, inlet 0.55), 10 x 70 cells for 0.02 s: the same steps and sweeps, the
    fields to 1e-8."""
    hopper = load_scene("stability_hopper_like")
    scene = dataclasses.replace(
        hopper, grid=dataclasses.replace(hopper.grid, nx=10, nz=70),
        time=dataclasses.replace(hopper.time, end=0.02, average_start=0.01, average_end=0.02))
    ours, theirs = solver.run(scene, backend="direct"), solver.run(scene, backend="fipy")
    assert ours.mean["eps_s"].max() > scene.friction.eps_min
    assert ours.state.step == theirs.state.step
    assert ours.state.counters["sweeps_total"] == theirs.state.counters["sweeps_total"]
    for name in solver.PRIMARY:
        scale = max(float(np.abs(theirs.mean[name]).max()), FLOORS.get(name, 0.0))
        np.testing.assert_allclose(ours.mean[name], theirs.mean[name], rtol=0, atol=1e-8 * scale)


# -- the wall conditions as PINN residuals (the ``walls`` preset method) --------------------
# (jets against nested autograd: tests/test_residuals.py, beside the equations' own)
FREE_SLIP = dataclasses.replace(BASE, walls=walls("free-slip"))


def _fields_of(points, u_z, theta, eps=0.3):
    """Fields of closed forms in x at ``points`` (requires_grad), for autograd."""
    x = points[:, 0]
    return Fields(0.0 * x, u_z(x), eps + 0.0 * x, theta(x))


def _wall_residuals_of(scene, u_z, theta, eps=0.3):
    points = torch.tensor(wall_points(scene), dtype=torch.float64, requires_grad=True)
    fields = _fields_of(points, u_z, theta, eps)
    return wall_residuals(fields, torch.sign(points[:, 0]).detach(), scene, AutogradCalculus(points))


def test_wall_residuals_vanish_on_fields_that_meet_the_condition():
    """No slip: u_z = 0 at the walls; free slip and adiabatic: zero normal gradients at
    the walls (even fields flat there), whatever the values."""
    half = 0.5 * BASE.geometry.width
    no_slip = _wall_residuals_of(BASE, lambda x: 2.0 * (1.0 - (x / half) ** 2), lambda x: 0.01 + 0.0 * x)
    assert float(no_slip["momentum_z"].abs().max()) < 1e-15
    assert float(no_slip["momentum_x"].abs().max()) == 0.0 and float(no_slip["energy"].abs().max()) == 0.0
    free = _wall_residuals_of(FREE_SLIP, lambda x: 1.5 + ((x / half) ** 2 - 1.0) ** 2,
                              lambda x: 0.05 + 0.02 * ((x / half) ** 2 - 1.0) ** 2)
    assert float(free["momentum_z"].abs().max()) < 1e-15 and float(free["energy"].abs().max()) < 1e-15


def test_wall_residuals_read_the_outward_normal():
    """An even field hotter towards both walls gives the same positive adiabatic
    residual k dTh/dn at x = -W/2 and +W/2 (the outward normal flips with the wall), and
    a no-slip residual that is u_z / u0 at both."""
    half = 0.5 * BASE.geometry.width
    out = _wall_residuals_of(BASE, lambda x: 0.2 + 0.0 * x, lambda x: 0.01 + 0.04 * (x / half) ** 2)
    energy, left, right = out["energy"], slice(0, BASE.grid.nz), slice(BASE.grid.nz, None)
    assert float(energy.min()) > 0.0 and torch_allclose(energy[left], energy[right])
    assert torch_allclose(out["momentum_z"], 0.2 / BASE.inlet.u_z + 0.0 * energy)


def torch_allclose(a, b):
    return bool(torch.allclose(a, b, rtol=1e-13, atol=0.0))


def test_johnson_jackson_wall_residual_limits():
    """Specularity 0 is the free-slip residual; with elastic walls (e_w = 1, no wall
    dissipation) and no slip to heat them, the Johnson-Jackson energy flux is the
    adiabatic one; with slip, the heating C u_z^2 lowers the residual of a flat Theta by
    exactly that power, in units of rho u0^3."""
    half = 0.5 * BASE.geometry.width
    u_z = lambda x: 1.0 + 0.5 * (1.0 - (x / half) ** 2)  # noqa: E731 - closed forms of x
    theta = lambda x: 0.02 + 0.01 * (x / half) ** 2  # noqa: E731
    free = _wall_residuals_of(FREE_SLIP, u_z, theta)
    jj0 = _wall_residuals_of(dataclasses.replace(BASE, walls=walls("johnson-jackson", "johnson-jackson", 0.0),
                                                 material=dataclasses.replace(BASE.material, wall_restitution=1.0)),
                             u_z, theta)
    for equation in free:
        assert torch_allclose(jj0[equation], free[equation]), equation
    jj = dataclasses.replace(BASE, walls=walls("johnson-jackson", "johnson-jackson", 0.5),
                             material=dataclasses.replace(BASE.material, wall_restitution=1.0))
    flat = _wall_residuals_of(jj, u_z, lambda x: 0.02 + 0.0 * x)
    slip = closures.wall_slip_coefficient(0.3, 0.02, jj.material, 0.5)
    rho, u0 = jj.material.particle_density, jj.inlet.u_z
    assert np.allclose(flat["energy"].detach().numpy(), -slip * 1.0 / (rho * u0 ** 3), rtol=1e-12)
