"""``pipeline study cost --cfd``: the grid x convection-scheme ladder, its conservative
averaging, the observed order and Richardson arithmetic, and a real one-grid ladder."""

import numpy as np
import pytest

from cfd.errors import BadInput
from cfd.scene import load_scene
from pipeline import cfd_cost
from pipeline.cli import main


def test_conservative_averaging_keeps_the_mean_of_every_coarse_cell():
    fine = np.arange(4 * 6, dtype=float).reshape(4, 6)
    coarse = cfd_cost.coarsened(fine, 2)
    assert coarse.shape == (2, 3)
    assert coarse[0, 0] == np.mean([0, 1, 6, 7])
    assert coarse.sum() * 4 == fine.sum()


def test_observed_order_and_richardson_by_hand():
    # errors 4e-2, 1e-2: differences shrink by 4, order 2
    assert cfd_cost.observed_order(0.40, 0.44, 0.45) == pytest.approx(2.0)
    assert cfd_cost.observed_order(0.40, 0.44, 0.43) is None   # not monotone: no order


def test_l2_order_and_the_finest_fields_error_on_a_manufactured_ladder():
    """f_h = F + c h^p G on three grids, F and G linear (so their averages onto every
    coarser grid are exact and their norms hardly depend on the grid): the study reads
    back p and the finest field's true distance from F."""
    import xarray as xr

    z, x = np.meshgrid((np.arange(32) + 0.5) / 32, (np.arange(16) + 0.5) / 16, indexing="ij")
    # linear in x and z: the cell averages are the centre values on every grid
    exact = {name: 1.0 + 0.5 * x + (0.1 + k) * z for k, name in enumerate(cfd_cost.COMPARED)}
    shape = {name: 1.0 + 0.2 * x - (0.1 + k) * z for k, name in enumerate(cfd_cost.COMPARED)}
    orders = {"u_z": 2.0, "eps_s": 1.0, "theta_s": 1.5}
    c = 1e-4
    ladder = {}
    for nx, factor in ((4, 4), (8, 2), (16, 1)):
        ladder[nx] = xr.Dataset({
            name: (("z", "x"), cfd_cost.coarsened(exact[name] + c * (16 / nx) ** orders[name] * shape[name],
                                                  factor))
            for name in cfd_cost.COMPARED})
    result = cfd_cost.l2_convergence(ladder)
    assert result["l2_grids"] == [4, 8, 16]
    for name, p in orders.items():
        assert result["l2_order"][name] == pytest.approx(p, rel=1e-2)
        true_error = np.linalg.norm(ladder[16][name].values - exact[name]) / np.linalg.norm(exact[name])
        assert result["l2_error_finest"][name] == pytest.approx(true_error, rel=1e-2)
    assert cfd_cost.l2_convergence({8: ladder[8], 16: ladder[16]}) == {}


def test_grids_must_refine_by_two():
    assert cfd_cost.parse_grids("40x280,20x140") == ((20, 140), (40, 280))
    with pytest.raises(BadInput, match="refine the one before by 2"):
        cfd_cost.parse_grids("20x140,80x560")
    with pytest.raises(BadInput, match="not NXxNZ"):
        cfd_cost.parse_grids("20by140")


def test_a_rung_is_the_scene_on_another_grid_with_another_scheme():
    scene = cfd_cost.rung_scene(load_scene("pipe"), 40, 280, "upwind")
    assert (scene.grid.nx, scene.grid.nz, scene.solver.convection) == (40, 280, "upwind")
    assert scene.name == "pipe_40x280_upwind"
    assert scene.material == load_scene("pipe").material and scene.effects == load_scene("pipe").effects


def test_a_rung_of_a_scene_without_a_solver_table(tmp_path):
    text = "\n".join(line for line in load_scene("pipe_tiny").source_text.splitlines()
                     if not line.startswith(("[solver]", "dt_", "tolerance", "max_sweeps", "checkpoint_",
                                             "convection")))
    path = tmp_path / "bare.toml"
    path.write_text(text)
    scene = cfd_cost.rung_scene(load_scene(path), 40, 280, "van_leer")
    assert scene.solver.convection == "van_leer" and scene.grid.nx == 40


def test_a_real_one_grid_ladder_runs_tabulates_and_then_skips(tmp_path, capsys):
    """pipe_tiny's grid with both schemes (about 15 s): van Leer is its own truth (L2
    0); upwind differs; a second call runs nothing."""
    args = ["study", "cost", "--cfd", "--scene", "pipe_tiny", "--grids", "20x140", "--out", str(tmp_path)]
    assert main(args) == 0
    rows = (tmp_path / "studies" / "cost_cfd_pipe_tiny.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:9] == ["nx", "nz", "convection", "wall_s", "steps", "sweeps", "l2_u_z", "l2_eps_s", "l2_theta_s"]
    table = {row.split(",")[2]: dict(zip(header, row.split(","))) for row in rows[1:]}
    assert set(table) == {"upwind", "van_leer"}
    assert float(table["van_leer"]["l2_eps_s"]) == 0.0
    assert float(table["upwind"]["l2_eps_s"]) > 1e-3
    # each rung's consistency with the steady equations, as check --residual reads it:
    # on 20 x 140 several per cent or more, and the second-order field satisfies the
    # axial momentum balance better than upwind's (measured 0.059 against 0.110)
    for scheme, row in table.items():
        residuals = [float(row[name]) for name in cfd_cost.RESIDUALS]
        assert all(0.01 < value < 1.0 for value in residuals), (scheme, residuals)
    assert float(table["van_leer"]["residual_momentum_z"]) < 0.7 * float(table["upwind"]["residual_momentum_z"])
    assert (tmp_path / "studies" / "cost_cfd_pipe_tiny.png").read_bytes().startswith(b"\x89PNG")
    capsys.readouterr()
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.count("up to date") == 2 and " cfd " not in out
    # one scheme asked for: it is up to date, and the table still holds both, against
    # the second-order field of the first call
    assert main(args + ["--schemes", "upwind"]) == 0
    rows = (tmp_path / "studies" / "cost_cfd_pipe_tiny.csv").read_text().splitlines()
    assert {row.split(",")[2] for row in rows[1:]} == {"upwind", "van_leer"}
