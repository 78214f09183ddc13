"""The committed reference ``results/reference/pipe.nc`` (issue 2 item 8, SPEC section
2), and the grid-convergence trend across the three built-in resolutions (slow)."""

from pathlib import Path

import numpy as np
import pytest

from cfd import solver
from cfd.scene import load_scene
from pipeline import cfd_stage, io

REFERENCE = Path(__file__).resolve().parents[1] / "results" / "reference" / "pipe.nc"
needs_reference = pytest.mark.skipif(not REFERENCE.is_file(), reason="results/reference/pipe.nc not built")


def _centre(values):
    nx = values.shape[1]
    return values[:, nx // 2 - 1: nx // 2 + 1].mean(axis=1)


@needs_reference
def test_committed_reference_is_current_and_valid():
    scene = load_scene("pipe")
    dataset = io.read_field(REFERENCE)
    assert cfd_stage.is_up_to_date(scene, REFERENCE)
    assert dataset.sizes == {"z": 560, "x": 80}
    assert dataset.attrs["averaging_window_start_s"] == 5.0 and dataset.attrs["averaging_window_end_s"] == 10.0
    assert dataset.attrs["wall_time_s"] > 0 and dataset.attrs["averaging_samples"] > 1


@needs_reference
def test_committed_reference_looks_like_the_papers():
    """Item 8: centreline eps near the outlet in [0.45, 0.56], wall-adjacent eps below
    0.04 (above the inlet section), core u_z at z = 0.74925 m in [1.80, 1.97] m/s, u_x
    strong only in the inlet section (here: its peak above 0.3 m is a third of the one
    below 0.15 m at most)."""
    dataset = io.read_field(REFERENCE)
    z = dataset["z"].values
    eps, u_z, u_x = (dataset[k].values for k in ("eps_s", "u_z", "u_x"))
    assert 0.45 <= _centre(eps)[-1] <= 0.56
    # the wall cells of the first rows touch the inlet (eps = 0.1); the paper's "about
    # 0.015 at the walls" describes the developing and developed section
    assert eps[z > 0.15][:, [0, -1]].max() < 0.04
    row = int(np.argmin(np.abs(z - 0.74925)))
    assert 1.80 <= _centre(u_z)[row] <= 1.97
    assert np.abs(u_x[z < 0.15]).max() > 3 * np.abs(u_x[z > 0.3]).max()
    assert dataset.attrs["mass_balance_relative"] < 1e-4
    # round-off, or the linear solves' own tolerance where the scene loosens it (pipe.toml: 1e-6)
    assert dataset.attrs["symmetry_relative"] < max(1e-8, load_scene("pipe").solver.linear_tolerance)


@pytest.mark.slow
def test_grid_convergence_trend():
    """Centreline eps at z ~ 0.75 m and the wall Theta at the outlet: the change from the
    20 x 140 to the 40 x 280 grid is larger than from 40 x 280 to 80 x 560."""
    values = []
    for name in ("pipe_tiny", "pipe_coarse"):
        scene = load_scene(name)
        result = solver.run(scene)
        row = int(np.argmin(np.abs(scene.z_centres - 0.75)))
        values.append((_centre(result.mean["eps_s"])[row], result.mean["theta_s"][-1, [0, -1]].mean()))
    if not REFERENCE.is_file():
        pytest.skip("the 80 x 560 reference is not built")
    dataset = io.read_field(REFERENCE)
    row = int(np.argmin(np.abs(dataset["z"].values - 0.75)))
    values.append((_centre(dataset["eps_s"].values)[row], dataset["theta_s"].values[-1, [0, -1]].mean()))
    values = np.array(values)
    print("centreline eps at z ~ 0.75 m, outlet wall Theta (20x140, 40x280, 80x560):", values.tolist())
    coarse_change = np.abs(values[1] - values[0])
    fine_change = np.abs(values[2] - values[1])
    assert np.all(fine_change < coarse_change), values


@pytest.mark.slow
def test_second_order_converges_faster_with_the_grid_than_upwind():
    """Observed order of the centreline eps_s at z = 0.75 m on 20x140 / 40x280 / 80x560:
    above 1.3 for van Leer, and above upwind's. The 80 x 560 van Leer field is the
    committed reference; the upwind one is run here (about 8 minutes)."""
    import dataclasses
    import math

    if not REFERENCE.is_file():
        pytest.skip("the 80 x 560 reference is not built")

    def centre_at_075(mean, z):
        return _centre(mean["eps_s"])[int(np.argmin(np.abs(z - 0.75)))]

    values = {"van_leer": [], "upwind": []}
    for name in ("pipe_tiny", "pipe_coarse", "pipe"):
        base = load_scene(name)
        for convection in values:
            if name == "pipe" and convection == "van_leer":
                dataset = io.read_field(REFERENCE)
                assert dataset.attrs["convection_scheme"] == "van_leer"
                values[convection].append(centre_at_075({"eps_s": dataset["eps_s"].values}, dataset["z"].values))
                continue
            scene = dataclasses.replace(base, solver=dataclasses.replace(base.solver, convection=convection))
            values[convection].append(centre_at_075(solver.run(scene).mean, scene.z_centres))
    order = {scheme: math.log2(abs(v[0] - v[1]) / abs(v[1] - v[2])) for scheme, v in values.items()}
    print("centreline eps at z = 0.75 m:", values, "observed order:", order)
    assert order["van_leer"] > 1.3
    assert order["van_leer"] > order["upwind"]
