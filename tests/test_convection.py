"""The convection schemes: the limiters' TVD properties, boundedness across a step,
second-order accuracy on a smooth profile, the deferred correction in both backends,
a uniform flow kept exactly, and upwind left as it was (to rounding across CPUs)."""

import dataclasses

import numpy as np
import pytest

from cfd import faces as fc
from cfd import solver
from cfd.linear import DirectBackend, Dirichlet, Equation, FipyBackend, convection_correction
from cfd.scene import load_scene, parse_scene
from test_solver_backends import random_equation

LIMITED = [scheme for scheme in fc.CONVECTION_SCHEMES if scheme != "upwind"]


@pytest.mark.parametrize("scheme", LIMITED)
def test_limiters_lie_in_the_tvd_region_and_are_second_order_on_smooth_data(scheme):
    """Sweby's region: 0 <= L(a, b) <= 2 min(|a|, |b|)-bounded multiples, zero at
    extrema, and L(a, a) = a (the exact increment of a linear profile)."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=1000), rng.normal(size=1000)
    slope = fc.limited_slope(scheme, a, b)
    same = a * b > 0
    assert np.all(slope[~same] == 0.0)
    assert np.all(slope[same] / a[same] >= 0.0)
    assert np.all(np.abs(slope) <= 2.0 * np.minimum(np.abs(a), np.abs(b)) + 1e-15)
    np.testing.assert_allclose(fc.limited_slope(scheme, a, a), a, rtol=1e-15)


def test_limiters_by_hand():
    a, b = np.array([1.0]), np.array([3.0])
    assert fc.limited_slope("minmod", a, b)[0] == 1.0
    assert fc.limited_slope("van_leer", a, b)[0] == pytest.approx(2 * 3 / 4)
    assert fc.limited_slope("mc", a, b)[0] == 2.0      # min(2, 6, 2)
    assert fc.limited_slope("mc", a, np.array([1.5]))[0] == 1.25
    assert fc.limited_slope("koren", a, b)[0] == pytest.approx(5 / 3)   # min(2, 6, 5/3)
    assert fc.limited_slope("koren", b, a)[0] == 2.0                    # min(6, 2, 7/3)


def test_koren_face_values_of_a_quadratics_cell_averages_are_exact_inside():
    """Koren's limiter, where it does not limit, is the kappa = 1/3 scheme: from the
    cell averages of a quadratic it gives the face-centre values exactly (third order),
    with the flow either way; van Leer's does not."""
    nz, nx, dz = 12, 3, 0.1
    lower = np.arange(nz) * dz

    def antiderivative(z):
        return z + z**2 + z**3 / 3.0       # of (1 + z)^2, rising monotonically

    averages = (antiderivative(lower + dz) - antiderivative(lower)) / dz
    cell = np.repeat(averages[:, None], nx, axis=1)
    exact = (1.0 + np.arange(nz + 1) * dz) ** 2
    flux = np.ones((nz + 1, nx))
    np.testing.assert_allclose(fc.z_convected(cell, flux, "koren", 1.0)[2:-1, 0], exact[2:-1], rtol=1e-13)
    np.testing.assert_allclose(fc.z_convected(cell, -flux, "koren", 1.0)[1:-2, 0], exact[1:-2], rtol=1e-13)
    van_leer = fc.z_convected(cell, flux, "van_leer", 1.0)[2:-1, 0]
    assert np.max(np.abs(van_leer - exact[2:-1])) > 1e-4


@pytest.mark.parametrize("scheme", LIMITED)
def test_face_values_of_a_linear_profile_are_exact_inside(scheme):
    """MUSCL face values of phi = 3 + 2 z are the face-centre values wherever the
    upwind cell has an upwind neighbour (first order only next to the inlet)."""
    nz, nx, dz = 12, 4, 0.1
    z = (np.arange(nz) + 0.5) * dz
    cell = np.repeat((3.0 + 2.0 * z)[:, None], nx, axis=1)
    flux = np.ones((nz + 1, nx))
    faces = fc.z_convected(cell, flux, scheme, inlet_value=3.0)
    exact = 3.0 + 2.0 * np.arange(nz + 1) * dz
    np.testing.assert_allclose(faces[2:-1, 0], exact[2:-1], rtol=1e-14)
    # against the flow, the same from the other side
    faces = fc.z_convected(cell, -flux, scheme, inlet_value=3.0)
    np.testing.assert_allclose(faces[1:-2, 0], exact[1:-2], rtol=1e-14)


def test_upwind_scheme_is_the_upwind_rule():
    rng = np.random.default_rng(1)
    cell = rng.normal(size=(5, 6))
    fx, fz = rng.normal(size=(5, 7)), rng.normal(size=(6, 6))
    assert np.array_equal(fc.x_convected(cell, fx, "upwind"), fc.x_upwind(cell, fx))
    assert np.array_equal(fc.z_convected(cell, fz, "upwind", 0.4), fc.z_upwind(cell, fz, 0.4))


def _transport(scheme, steps=60, sweeps=60):
    """A step in phi carried along z at Courant number 0.4 by implicit Euler with the
    scheme's deferred correction, sweeps converged each step (the correction is a
    fixed-point iteration: after 12 sweeps the step over- and undershoots by 3e-7, after
    60 by 3e-14); returns the profiles."""
    nx, nz, dz = 2, 80, 0.01
    velocity, dt = 1.0, 0.4 * 0.01
    backend = DirectBackend(nx, nz, dz, dz, {"phi": Dirichlet()}, convection=scheme)
    phi = np.zeros((nz, nx))
    phi[5:20] = 1.0
    flux_z = np.zeros((nz + 1, nx))
    flux_z[1:-1] = velocity
    diagonal = np.full((nz, nx), 1.0 / dt)
    diagonal[-1] += velocity / dz            # the outlet carries the cell value out
    history = [phi]
    for _ in range(steps):
        guess = phi
        for _ in range(sweeps):
            guess = backend.solve("phi", Equation(diagonal, phi / dt, np.zeros((nz, nx + 1)), flux_z), guess)
        phi = guess
        history.append(phi)
    return np.array(history)


@pytest.mark.parametrize("scheme", LIMITED)
def test_a_step_stays_bounded_and_sharper_than_upwind(scheme):
    """No new extrema across a step (TVD), and a sharper front than upwind's."""
    profiles = _transport(scheme)
    # bounded to what 60 sweeps leave of the fixed-point iteration (mc converges slowest)
    assert profiles.min() >= -1e-9 and profiles.max() <= 1.0 + 1e-9
    variation = np.abs(np.diff(profiles[:, :, 0], axis=1)).sum(axis=1)
    assert np.all(variation <= variation[0] + 1e-10)

    def smeared(history):
        final = history[-1, :, 0]
        return int(np.count_nonzero((final > 0.05) & (final < 0.95)))

    assert smeared(profiles) < smeared(_transport("upwind"))


@pytest.mark.parametrize("scheme", LIMITED)
@pytest.mark.parametrize("seed", [0, 1])
def test_direct_deferred_correction_matches_fipys_limited_term(scheme, seed):
    """One solve: the direct backend's correction equals FiPy's explicit MUSCL term
    (VanLeerConvectionTerm machinery at vanishing Courant number) to round-off."""
    from fipy import Grid2D

    nx, nz, dx, dz = 6, 9, 0.01, 0.02
    rng = np.random.default_rng(seed)
    mesh = Grid2D(dx=dx, dy=dz, nx=nx, ny=nz)
    dirichlet = {"walls_and_inlet": Dirichlet(inlet=1.5, walls=0.3), "free": Dirichlet()}
    direct = DirectBackend(nx, nz, dx, dz, dirichlet, convection=scheme)
    theirs_backend = FipyBackend(mesh, nx, nz, dirichlet, list(dirichlet), {}, convection=scheme)
    for name in dirichlet:
        equation = random_equation(rng, nx, nz)
        guess = rng.uniform(0.0, 1.0, (nz, nx))
        assert np.abs(convection_correction(equation, guess, scheme, dx, dz)).max() > 1e-3
        ours = direct.solve(name, equation, guess)
        theirs = theirs_backend.solve(name, equation, guess)
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12 * np.abs(theirs).max())


def _short(scene, end):
    return dataclasses.replace(scene, time=dataclasses.replace(scene.time, end=end, average_start=end / 2,
                                                               average_end=end))


def test_backends_agree_on_solver_steps_with_van_leer():
    """Both backends through the whole solver (pipe_tiny, 0.05 s with van Leer): the
    same steps and sweeps, the fields to 1e-8 (the direct backend's reused-factor
    solves stop at a relative residual of 1e-12)."""
    scene = _short(load_scene("pipe_tiny"), 0.05)
    assert scene.solver.convection == "van_leer"
    ours = solver.run(scene, backend="direct")
    theirs = solver.run(scene, backend="fipy")
    assert ours.state.step == theirs.state.step
    assert ours.state.counters["sweeps_total"] == theirs.state.counters["sweeps_total"]
    for name in solver.PRIMARY:
        scale = np.abs(theirs.mean[name]).max()
        np.testing.assert_allclose(ours.mean[name], theirs.mean[name], rtol=0, atol=1e-8 * scale)


UNIFORM_SCENE = """
name = "uniform"
[geometry]
width = 0.06
height = 0.2
[grid]
nx = 8
nz = 20
[material]
particle_diameter = 1.2e-3
particle_density = 2000.0
restitution = 1.0
wall_restitution = 1.0
eps_max = 0.63
[inlet]
eps_s = 0.2
u_z = 1.5
theta_s = 1.0e-3
[walls]
velocity = "free-slip"
[time]
end = 0.05
average_start = 0.025
average_end = 0.05
[solver]
convection = "{scheme}"
"""


@pytest.mark.parametrize("scheme", fc.CONVECTION_SCHEMES)
def test_a_uniform_flow_is_kept_exactly(scheme):
    """Elastic particles in plug flow between free-slip walls: a steady solution of
    the equations, which every scheme keeps to round-off."""
    scene = parse_scene(UNIFORM_SCENE.format(scheme=scheme))
    result = solver.run(scene)
    for name, value in (("eps_s", 0.2), ("u_z", 1.5), ("theta_s", 1.0e-3)):
        np.testing.assert_allclose(result.state.fields[name], value, rtol=1e-10)
    assert np.abs(result.state.fields["u_x"]).max() < 1e-10


def _tiny_signature(convection):
    """pipe_tiny with ``convection`` to 0.2 s: centreline and wall eps_s, core u_z and
    wall Theta at three heights, and the steps taken."""
    text = load_scene("pipe_tiny").source_text.replace('convection = "van_leer"', f'convection = "{convection}"')
    result = solver.run(_short(parse_scene(text), 0.2))
    mean, rows = result.mean, [20, 70, 139]
    observed = np.concatenate([mean["eps_s"][rows, 9], mean["eps_s"][rows, 0], mean["u_z"][rows, 9],
                               mean["theta_s"][rows, 0]])
    return observed, result.state.step


def test_upwind_pipe_tiny_is_unchanged():
    """The upwind scheme gives the numbers of the solver before the convection
    schemes existed, to rounding: the stored numbers were made on an Intel Xeon, and on
    an AMD EPYC numpy's SIMD kernels sum in another order, so 11 of the 12 differ there
    in the last bit (at most 1.0e-15 relative). Any change of the scheme moves them by
    orders more than the 1e-12 allowed."""
    observed, steps = _tiny_signature("upwind")
    np.testing.assert_allclose(observed, UPWIND_TINY_0_2_S, rtol=1e-12)
    assert steps == UPWIND_TINY_STEPS


def test_van_leer_pipe_tiny_is_the_committed_references_solver():
    """The solver that made results/reference/pipe.nc (van Leer, SOLVER_VERSION 3)
    still gives its numbers: a short pipe_tiny run against values stored when the
    reference was made. A change here means the committed reference is stale."""
    observed, steps = _tiny_signature("van_leer")
    np.testing.assert_allclose(observed, VAN_LEER_TINY_0_2_S, rtol=1e-12)
    assert steps == VAN_LEER_TINY_STEPS


#: pipe_tiny, upwind, t = 0..0.2 s, averaged over [0.1, 0.2] s, made by commit f6a0164
#: (before this module's schemes); see test_upwind_pipe_tiny_is_unchanged.
UPWIND_TINY_0_2_S = [0.10746216256874826, 0.3018109915781265, 0.30244634135268705, 0.024730390777423342,
                     0.015514934260090707, 0.015532309391184421, 1.9980016429733356, 1.9718705210588987,
                     1.9740611724425612, 0.327664174818885, 0.3099780232691494, 0.310217936598734]
UPWIND_TINY_STEPS = 56
#: The same with van Leer convection, made by the code that made the committed
#: results/reference/pipe.nc.
VAN_LEER_TINY_0_2_S = [0.10048908189949399, 0.3220382450217542, 0.32268077710724746, 0.02685660340018744,
                       0.016247420496823088, 0.016258338544989117, 1.9999783880125273, 1.995612173474738,
                       1.996632763600907, 0.26930073423976, 0.2682837326390372, 0.268521278445117]
VAN_LEER_TINY_STEPS = 77
