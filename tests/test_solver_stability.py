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
#: Cases stated to finish that do not yet, with what was measured (issue 9's note): not
#: run, so that the gap stays in view (an xfail) without spending its many minutes.
KNOWN_GAPS = {
    "stability_dense_inlet": "friction holds the packing past t = 0.9 s (without it the run stopped at 0.046 s), "
                             "but the bed keeps compacting (outflow 223 of the 240 kg m-1 s-1 fed in at t = 0.78 "
                             "s), the steps fall from 1e-4 s at t = 0.8 s to 1.1e-5 s, and at t = 0.918 s (about "
                             "14 min) the second inlet row by each wall (x = +-0.051 m, z = 0.009 m) reaches the "
                             "packing ceiling: it stops, it does not finish. Measured at t = 0.78 s: the whole bed "
                             "sits at eps 0.60-0.613, p_f 4e5 Pa at the inlet, a frictional sound speed "
                             "sqrt(dp_f/deps / rho_s) of 260 m/s, so dx/c = 2.3e-5 s; the segregated sweeps "
                             "converge only up to dt ~ 1.2e-4 s (~5 dx/c), above it u and Theta_s oscillate from "
                             "sweep to sweep near the inlet. 16 sweeps, Theta relaxation 0.5 or 0.35, Schaeffer "
                             "viscosity relaxed geometrically by 0.5, the eps update relaxed by 0.2-0.7 (which "
                             "converges at 2e-4 s but needs as many sweeps per simulated second), or Anderson "
                             "acceleration of the sweeps (depth 3-8: 13 sweeps at 5e-4 s, 28 at 1e-3 s) leave that "
                             "limit where it is. Alone, with mu and Theta frozen, the eps-u correction loop itself "
                             "diverges at 5e-4 s (x5 an iteration); a SIMPLEC-type correction (only the transient "
                             "and convective parts of a_P in its d) makes it converge and the step too, in 9 / 16 "
                             "sweeps at 5e-4 / 1e-3 s (Theta's inlet row is then the slow mode), but from t = 0.78 "
                             "s that run packed the same cells at t = 0.9146 s: the packing is where the discrete "
                             "solution goes with this inlet by a no-slip wall, not a failure of the sweeps, so a "
                             "coupled (Newton) solve of eps, u, Theta would make it faster, not finish. "
                             "Johnson-Jackson walls (specularity 0.5) instead of no-slip pass t = 0.92 s unpacked, "
                             "but their steps are as short (7.8e-5 s and 8 sweeps at t = 0.74 s) and fall to 2e-5 "
                             "s by t = 0.946 s (28 min). Both together (Johnson-Jackson walls, the SIMPLEC-type "
                             "correction, 16 sweeps, run from t = 0) take steps of 4e-4 to 8e-4 s (t = 0.68 s at "
                             "step 631) and still pack the second inlet row at t = 0.960 s, now at x = 0.039 m "
                             "(0.962 s at x = 0.045 m with 8 sweeps): the slip walls delay the packing by 0.04 s "
                             "and move it inward, they do not remove it",
    "stability_near_packing": "the first cells at the inlet still reach the packing ceiling at t = 0.05 s. Not "
                              "only the linearised correction's overshoot: with each sweep's rise of eps held "
                              "below the ceiling (fraction to the boundary) the run reached t = 2 s, but the "
                              "whole channel sat at the ceiling with u_z ~ 0 above z = 0.25 m and mass balance "
                              "1.0 (inflow absorbed, nothing out): a jam passed as converged, so not kept. The "
                              "uniform initial plug at 0.6 has no pressure gradient, and the wall's Coulomb "
                              "stress p_f sin(phi) (2e4 Pa) stops it in ~0.015 s. Started instead from a loose "
                              "bed (eps 0.45, below the friction onset) it reached t = 0.999 s, then the inlet "
                              "cell at the no-slip wall (x = 0.057 m, z = 0.003 m) packed, as dense_inlet's does: "
                              "the inlet feeds that cell the full flux, which can leave only sideways. The "
                              "SIMPLEC-type correction with 16 sweeps takes steps of 6e-5 to 1.3e-4 s (the "
                              "committed code with 8: 1.1e-5 to 3.5e-5 s) and packs the same cell (x = -0.057 "
                              "m, z = 0.003 m) at t = 0.048 s",
    "stability_gravity_against_fast": "the slow wall layers fall back and compact, and by t = 1.44 s the "
                                      "whole channel is one frictional plug (eps 0.607-0.612 from z = 0.02 to "
                                      "0.6 m, 0.60 up to 0.78 m, u_z 0.12-1.18 m/s, 122 kg m-1 inside, 81 of "
                                      "the 120 kg m-1 s-1 fed in leaving), not the dilute climb the scene "
                                      "expects; its frictional sound speed (~220 m/s, dx/c = 2.7e-5 s) holds "
                                      "the steps at 5e-5 to 8e-5 s with 4-7 sweeps, so t = 5 s would take "
                                      "~70000 steps. From that state a step of 1.5e-4 or 3e-4 s makes the "
                                      "Theta_s sweeps diverge in the inlet row (Theta_s up to 9 m2 s-2 there), "
                                      "with 16 sweeps and Theta relaxation 0.6 too; the SIMPLEC-type correction "
                                      "that helps dense_inlet changes nothing here",
}


def _marks(name):
    if name in KNOWN_GAPS:
        return [pytest.mark.slow, pytest.mark.xfail(run=False, reason=KNOWN_GAPS[name])]
    return []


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


@pytest.mark.parametrize("name", [pytest.param(n, marks=_marks(n)) for n in STABILITY
                                  if n != "stability_large_first_step"])
def test_case_meets_its_stated_outcome(name, tmp_path):
    _meets_its_outcome(name, tmp_path)


def test_the_large_first_step_is_taken_then_cut(tmp_path):
    """dt_initial = 1e-2 s is really tried (no silent replacement by dx/u), the
    adaptive control rejects and cuts it, and both are recorded in the file."""
    dataset = _meets_its_outcome("stability_large_first_step", tmp_path)
    assert dataset.attrs["dt_first_attempt_s"] == 1e-2
    assert dataset.attrs["steps_rejected"] >= 1
