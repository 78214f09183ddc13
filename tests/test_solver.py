"""The FiPy-grid KTGF solver on small scenes: conservation, symmetry, bounds, the
effect switches, Haff's law, resume after a kill, and the shape of the pipe flow."""

import dataclasses

import numpy as np
import pytest

from cfd import closures, solver
from cfd.errors import SolverFailure
from cfd.scene import load_scene, parse_scene
from pipeline.score import l2_relative_error


def shortened(scene, end, start=None, **solver_settings):
    start = end / 2 if start is None else start
    scene = dataclasses.replace(scene, time=dataclasses.replace(scene.time, end=end, average_start=start,
                                                                average_end=end))
    if solver_settings:
        scene = dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, **solver_settings))
    return scene


def smaller(scene, nx, nz):
    return dataclasses.replace(scene, grid=dataclasses.replace(scene.grid, nx=nx, nz=nz))


@pytest.fixture(scope="module")
def steady_tiny():
    """pipe_tiny (20 x 140) to t = 3 s: about two flow-through times past steady."""
    scene = shortened(load_scene("pipe_tiny"), end=3.0, start=2.5)
    return scene, solver.run(scene)


def test_mass_in_equals_mass_out_at_steady_state(steady_tiny):
    scene, result = steady_tiny
    assert result.mass_in == pytest.approx(2000 * 0.1 * 2.0 * 0.12)
    assert abs(result.mass_out_final - result.mass_in) / result.mass_in < 1e-4


def test_symmetry_about_the_axis(steady_tiny):
    _, result = steady_tiny
    for name, values in result.mean.items():
        mirrored = -values[:, ::-1] if name == "u_x" else values[:, ::-1]
        assert np.max(np.abs(values - mirrored)) <= 1e-8 * np.max(np.abs(values)), name


def test_bounds(steady_tiny):
    scene, result = steady_tiny
    for fields in (result.mean, result.state.fields):
        assert np.all(np.isfinite(np.stack(list(fields.values()))))
        assert fields["eps_s"].min() > 0.0 and fields["eps_s"].max() < scene.material.eps_max
        assert fields["theta_s"].min() > 0.0
    counters = result.state.counters
    assert counters["clip_eps_low"] == counters["clip_eps_high"] == counters["clip_theta_low"] == 0


def test_the_flow_has_the_papers_shape(steady_tiny):
    """Particles migrate to the cold, dense core; the walls are dilute and hot; the
    cross-channel velocity lives in the inlet section (SPEC section 2)."""
    scene, result = steady_tiny
    eps, theta, u_x, u_z = (result.mean[k] for k in ("eps_s", "theta_s", "u_x", "u_z"))
    centre = [scene.grid.nx // 2 - 1, scene.grid.nx // 2]
    assert eps[-1, centre].mean() > 0.3 > 0.05 > eps[-1, 0]
    assert theta[-1, 0] > 10 * theta[-1, centre].mean()
    assert u_z[-1, centre].mean() > 1.5 > 0.5 > u_z[-1, 0]
    z = scene.z_centres
    assert np.abs(u_x[z < 0.15]).max() > 5 * np.abs(u_x[z > 0.4]).max()


def test_a_looser_linear_tolerance_moves_the_fields_less_than_the_sweep_tolerance():
    """``[solver] linear_tolerance`` stops each reused-factor solve early; the sweeps
    still converge every step to the same criterion, so the fields move, but by less
    than the sweep tolerance (pipe_tiny to 0.5 s, 1e-6 against the default 1e-12)."""
    scene = shortened(load_scene("pipe_tiny"), end=0.5)
    default, loose = solver.run(scene), solver.run(shortened(scene, end=0.5, linear_tolerance=1e-6))
    assert loose.state.step == default.state.step
    for name in solver.PRIMARY:
        moved = l2_relative_error(loose.mean[name], default.mean[name])
        assert 0.0 < moved < scene.solver.tolerance, name


def test_assembled_terms_follow_the_effects():
    pipe = load_scene("pipe")
    terms = solver.assembled_terms(pipe)
    assert "momentum: gravity" not in terms and "energy: dissipation" in terms
    bare = dataclasses.replace(pipe, effects=dataclasses.replace(
        pipe.effects, gravity=(0.0, -9.81), collisional_stress=False, bulk_viscosity=False,
        conduction=False, dissipation=False))
    terms = solver.assembled_terms(bare)
    assert "momentum: gravity" in terms
    for absent in ("momentum: collisional pressure", "momentum: bulk viscosity", "energy: conduction",
                   "energy: dissipation"):
        assert absent not in terms


# ---------------------------------------------------------------- effect switches

@pytest.fixture(scope="module")
def effect_runs():
    """A 10 x 70 channel to t = 0.6 s with each effect switched in turn."""
    base = shortened(smaller(load_scene("pipe_tiny"), 10, 70), end=0.6, start=0.5)
    variants = {
        "base": base.effects,
        # 1 m s-2: at -9.81 the 2 m/s inflow cannot climb past z = u^2/2g = 0.2 m, the
        # channel fills and packs (stability_gravity_against shows that case)
        "gravity_against": dataclasses.replace(base.effects, gravity=(0.0, -1.0)),
        "no_dissipation": dataclasses.replace(base.effects, dissipation=False),
        "no_conduction": dataclasses.replace(base.effects, conduction=False),
        "no_collisional_stress": dataclasses.replace(base.effects, collisional_stress=False),
        "no_bulk_viscosity": dataclasses.replace(base.effects, bulk_viscosity=False),
    }
    runs = {}
    for name, effects in variants.items():
        try:
            runs[name] = solver.run(dataclasses.replace(base, effects=effects)).mean
        except SolverFailure as failure:  # a named stop is an outcome too
            runs[name] = failure
    return runs


def _fields(runs, name):
    outcome = runs[name]
    if isinstance(outcome, SolverFailure):
        pytest.fail(f"{name}: {outcome}")
    return outcome


def test_gravity_against_the_flow_slows_the_core(effect_runs):
    base, slowed = _fields(effect_runs, "base"), _fields(effect_runs, "gravity_against")
    assert slowed["u_z"][-10:].max() < base["u_z"][-10:].max() - 0.01


def test_no_dissipation_gives_hotter_granular_temperature(effect_runs):
    hotter, base = _fields(effect_runs, "no_dissipation"), _fields(effect_runs, "base")
    assert hotter["theta_s"].mean() > 1.5 * base["theta_s"].mean()


def test_no_conduction_keeps_the_wall_heat_at_the_wall(effect_runs):
    base, insulated = _fields(effect_runs, "base"), _fields(effect_runs, "no_conduction")
    assert insulated["theta_s"][-10:, 0].mean() > base["theta_s"][-10:, 0].mean()


def test_without_collisional_pressure_the_core_packs(effect_runs):
    """Only the kinetic pressure eps rho Theta is left to resist the migration to the
    cold core, and it does not: the core runs into the packing ceiling (a named stop),
    or at least packs denser than with p_col."""
    outcome = effect_runs["no_collisional_stress"]
    if isinstance(outcome, SolverFailure):
        assert "eps_s" in str(outcome) and "packing ceiling" in str(outcome)
    else:
        assert outcome["eps_s"].max() > _fields(effect_runs, "base")["eps_s"].max()


def test_every_switch_changes_the_solution(effect_runs):
    base = _fields(effect_runs, "base")
    for name, fields in effect_runs.items():
        if name == "base" or isinstance(fields, SolverFailure):
            continue
        difference = max(np.max(np.abs(fields[k] - base[k])) / np.max(np.abs(base[k])) for k in base)
        assert difference > 1e-4, name


# ---------------------------------------------------------------- Haff's law

HAFF_SCENE = """
name = "haff"
description = "Homogeneous cooling: particles at rest, uniform eps and Theta"
[geometry]
width = 0.02
height = 0.2
[grid]
nx = 4
nz = 40
[material]
particle_diameter = 1.2e-3
particle_density = 2000.0
restitution = 0.9
wall_restitution = 0.9
[inlet]
eps_s = 0.3
u_z = 1.0e-9
theta_s = 1.0e-2
[walls]
velocity = "free-slip"
[time]
end = 0.06
average_start = 0.0
average_end = 0.06
[solver]
dt_initial = 1.0e-4
dt_max = 1.0e-4
tolerance = 1.0e-9
max_sweeps = 20
[effects]
conduction = false
"""


def test_homogeneous_cooling_follows_haffs_law():
    """3/2 rho eps dTh/dt = -gamma_s with gamma_s = G eps^2 Th^(3/2) gives
    Th(t) = Th0 / (1 + t/tau)^2, tau = 3 rho eps / (G eps^2 Th0^(1/2)) (Haff 1983)."""
    scene = parse_scene(HAFF_SCENE)
    eps0, theta0 = scene.inlet.eps_s, scene.inlet.theta_s
    rate = closures.dissipation(eps0, theta0, scene.material) / theta0 ** 1.5
    tau = 3.0 * scene.material.particle_density * eps0 / (rate * theta0 ** 0.5)
    state = solver.initial_state(scene)
    state.fields["u_z"][:] = 0.0
    numerics = solver.KTGFSolver(scene)
    dt, t, history = scene.solver.dt_max, 0.0, []
    while t < scene.time.end - 1e-12:
        state.fields, _, _ = numerics.advance(state.fields, dt, state.counters)
        t += dt
        history.append((t, state.fields["theta_s"][-5:].mean()))
    times, theta = np.array(history).T
    exact = theta0 / (1.0 + times / tau) ** 2
    assert times[-1] > 2.5 * tau  # Theta has fallen by an order of magnitude
    # backward Euler: first order, error about dt / tau relative
    np.testing.assert_allclose(theta, exact, rtol=5 * dt / tau)
    assert np.allclose(state.fields["eps_s"][-5:], eps0, rtol=1e-6)


# ---------------------------------------------------------------- resume

class Killed(Exception):
    pass


def test_resume_after_a_kill_equals_an_uninterrupted_run(tmp_path):
    from pipeline import cfd_stage

    scene = shortened(load_scene("pipe_tiny"), end=0.4, start=0.2, checkpoint_seconds=1e-9)
    uninterrupted = solver.run(scene)
    path = tmp_path / "checkpoint.h5"
    calls = {"n": 0}

    def checkpoint_then_die(state):
        cfd_stage.save_checkpoint(state, scene, path)
        calls["n"] += 1
        if state.t > 0.25:  # inside the window, so the averages are part of the state
            raise Killed

    with pytest.raises(Killed):
        solver.run(scene, checkpoint=checkpoint_then_die)
    resumed = solver.run(scene, state=cfd_stage.load_checkpoint(scene, path))
    assert resumed.samples == uninterrupted.samples
    for name in solver.PRIMARY:
        np.testing.assert_allclose(resumed.mean[name], uninterrupted.mean[name], rtol=1e-10,
                                   atol=1e-10 * np.abs(uninterrupted.mean[name]).max())
