"""The stability suite: every hard case on the 20 x 140 grid states what it is known to
do (``[expect]`` in its scene file), and runs to its own end time to show it: a
finishing case leaves a bounded, conservative, unclipped field; a jam stops with the
named physical reason and no file. Never a NaN in a file."""

import numpy as np
import pytest

from cfd.errors import PhysicalJam, SolverFailure
from cfd.scene import OUTCOMES, builtin_scene_names, load_scene
from pipeline import cfd_stage, io

STABILITY = [name for name in builtin_scene_names() if name.startswith("stability_")]


def test_the_suite_covers_the_hard_cases():
    assert {name.removeprefix("stability_") for name in STABILITY} >= {
        "dense_inlet", "near_packing", "inelastic", "nearly_elastic", "cold_inlet", "fast_inlet",
        "large_first_step", "gravity_against", "gravity_against_fast", "gravity_along", "johnson_jackson",
        "hopper_like"}


@pytest.mark.parametrize("name", STABILITY)
def test_every_case_states_its_outcome(name):
    expect = load_scene(name).expect
    assert expect.outcome in OUTCOMES and len(expect.reason) > 20


def _meets_its_outcome(name, tmp_path):
    scene = load_scene(name)
    if scene.expect.outcome == "jams":
        with pytest.raises(PhysicalJam) as stop:
            cfd_stage.run_cfd(scene, tmp_path, progress=False)
        message = str(stop.value)
        assert name in message and "t = " in message and "physical stop, not a numerical one" in message
        assert not (tmp_path / "reference" / f"{name}.nc").exists()
        return
    try:
        path = cfd_stage.run_cfd(scene, tmp_path, progress=False)
    except SolverFailure as failure:
        pytest.fail(f"{name} is expected to finish ({scene.expect.reason}): {failure}")
    dataset = io.read_field(path)
    eps, theta = dataset["eps_s"].values, dataset["theta_s"].values
    for field in ("eps_s", "u_x", "u_z", "theta_s"):
        assert np.all(np.isfinite(dataset[field].values)), field
    assert 0.0 < eps.min() and eps.max() < scene.material.eps_max and theta.min() > 0.0
    assert abs(dataset.attrs["mass_balance_relative"]) < 1e-4
    for clip in ("clip_eps_low", "clip_eps_high", "clip_theta_low"):
        assert dataset.attrs[clip] == 0, clip
    assert dataset.attrs["dt_first_attempt_s"] == scene.solver.dt_initial
    return dataset


@pytest.mark.parametrize("name", [n for n in STABILITY
                                  if n not in ("stability_large_first_step", "stability_gravity_against_fast")])
def test_case_meets_its_stated_outcome(name, tmp_path):
    _meets_its_outcome(name, tmp_path)


def test_the_large_first_step_is_taken_then_cut(tmp_path):
    """dt_initial = 1e-2 s is really tried (no silent replacement by dx/u), the
    adaptive control rejects and cuts it, and both are recorded in the file."""
    dataset = _meets_its_outcome("stability_large_first_step", tmp_path)
    assert dataset.attrs["dt_first_attempt_s"] == 1e-2
    assert dataset.attrs["steps_rejected"] >= 1


def test_the_fast_climb_is_the_ballistic_one(tmp_path):
    """Between free-slip walls only gravity slows the dilute, cold inflow: each row
    carries the inlet's mass flux and moves at u_z(z) = sqrt(u_in^2 - 2 g z), the
    frictionless climb that lets 5 m/s pass the channel (u^2/2g = 1.27 m > 0.84 m)."""
    scene = load_scene("stability_gravity_against_fast")
    dataset = _meets_its_outcome("stability_gravity_against_fast", tmp_path)
    u_in, g = scene.inlet.u_z, -scene.effects.gravity[1]
    z = dataset["z"].values[:, None]
    ballistic = np.sqrt(u_in**2 - 2.0 * g * z)
    u_z, eps = dataset["u_z"].values, dataset["eps_s"].values
    assert np.max(np.abs(u_z / ballistic - 1.0)) < 0.02
    flux = (eps * u_z).mean(axis=1)  # of cell-centre values: the upwind faces' flux to O(dz)
    assert np.max(np.abs(flux / (scene.inlet.eps_s * u_in) - 1.0)) < 1e-2
    assert u_z[-1].mean() < 0.6 * u_in and eps[-1].mean() > 1.6 * scene.inlet.eps_s
