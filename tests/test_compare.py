"""``pipeline compare A.nc B.nc``: the L2 relative difference (SPEC section 5) of two
field files, on fields whose answer is known (a field against itself, a uniform
scaling, a bump in one band, a 2x refinement of a piecewise-constant and of a
quadratic field, worked out by hand), its JSON contract (SPEC section 7) and its
one-line errors."""

import json

import numpy as np
import pytest

from _synthetic_fields import SCENE, synthetic_fields, synthetic_reference
from cfd.scene import load_scene
from pinn.consistency import z_bands
from pipeline import io
from pipeline.cli import main
from pipeline.compare import coarsened

#: The pipe_tiny grid refined by 2 in each direction, over the same domain.
FINE = load_scene("pipe_coarse")
PRIMARY = ("u_x", "u_z", "eps_s", "theta_s")
DERIVED = ("mu_s", "k_s", "gamma_s", "p_kin", "p_col")


def _write(path, fields, scene=SCENE, x=None, z=None):
    x = scene.x_centres if x is None else x
    z = scene.z_centres if z is None else z
    dataset = io.field_dataset(x, z, io.add_derived(fields, SCENE.material), title="test field",
                               source="tests", history="made by tests/test_compare.py",
                               attrs=io.scene_attributes(SCENE))
    return io.write_atomic(dataset, path)


def _compare(capsys, a, b, *extra):
    assert main(["compare", str(a), str(b), "--json", *extra]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    return json.loads(out[0])


@pytest.fixture()
def reference(tmp_path):
    return io.write_atomic(synthetic_reference(), tmp_path / "a.nc")


def test_a_field_against_itself_differs_by_exactly_zero(capsys, reference):
    result = _compare(capsys, reference, reference)
    assert set(result) == {"full_field", "bands", "grid"}
    assert result["grid"] == "20x140"
    assert set(result["full_field"]) == set(PRIMARY + DERIVED)
    assert all(value == 0.0 for value in result["full_field"].values())
    assert len(result["bands"]) == 8
    for band in result["bands"]:
        assert set(band) == {"z_from", "z_to", *PRIMARY, *DERIVED}
        assert all(band[name] == 0.0 for name in PRIMARY + DERIVED)
    assert result["bands"][0]["z_from"] == 0.0 and result["bands"][-1]["z_to"] == pytest.approx(0.84)
    assert [band["z_to"] for band in result["bands"][:-1]] == [band["z_from"] for band in result["bands"][1:]]


def test_u_z_scaled_by_one_per_cent_everywhere_reads_one_per_cent(tmp_path, capsys, reference):
    fields = synthetic_fields(SCENE.x_centres, SCENE.z_centres)
    fields["u_z"] = 1.01 * fields["u_z"]
    scaled = _write(tmp_path / "b.nc", fields)
    result = _compare(capsys, reference, scaled, "--bands", "4")
    assert result["full_field"]["u_z"] == pytest.approx(0.01, rel=1e-12)
    assert len(result["bands"]) == 4
    for figures in [result["full_field"], *result["bands"]]:
        assert figures["u_z"] == pytest.approx(0.01, rel=1e-12)
        # the derived fields depend on eps_s and theta_s alone
        assert all(figures[name] == 0.0 for name in ("u_x", "eps_s", "theta_s", *DERIVED))


def test_a_bump_in_one_band_shows_in_that_band_alone(tmp_path, capsys, reference):
    """theta_s + 1e-4 in the rows of band 5 of 8: that band reads 1e-4 over the RMS of
    its own theta_s, the full field 1e-4 sqrt(rows / 140) over the RMS of all of it,
    every other band 0."""
    x, z = SCENE.x_centres, SCENE.z_centres
    fields = synthetic_fields(x, z)
    truth = fields["theta_s"].copy()
    _, _, rows = z_bands(z, 8)[5]
    fields["theta_s"][rows] += 1e-4
    bumped = _write(tmp_path / "b.nc", fields)
    result = _compare(capsys, reference, bumped)
    expected_band = 1e-4 / np.sqrt(np.mean(truth[rows] ** 2))
    expected_full = 1e-4 * np.sqrt(rows.sum() / z.size) / np.sqrt(np.mean(truth ** 2))
    assert result["full_field"]["theta_s"] == pytest.approx(expected_full, rel=1e-9)
    for index, band in enumerate(result["bands"]):
        if index == 5:
            assert band["theta_s"] == pytest.approx(expected_band, rel=1e-9)
            assert band["gamma_s"] > 0.0 and band["p_kin"] > 0.0  # the derived ones follow theta_s
        else:
            assert all(band[name] == 0.0 for name in PRIMARY + DERIVED), index
        assert band["u_z"] == band["eps_s"] == 0.0


def _refined(values: np.ndarray) -> np.ndarray:
    return np.repeat(np.repeat(values, 2, axis=0), 2, axis=1)


def test_a_refined_copy_of_a_piecewise_constant_field_averages_back_to_it(tmp_path, capsys, reference):
    """Each coarse cell repeated 2 x 2 on the 40 x 280 grid: averaged back onto
    20 x 140, it is the coarse field again, whichever file is the finer one."""
    coarse = synthetic_fields(SCENE.x_centres, SCENE.z_centres)
    fine = _write(tmp_path / "fine.nc", {name: _refined(values) for name, values in coarse.items()}, FINE)
    result = _compare(capsys, reference, fine)
    assert result["grid"] == "20x140 (B averaged 2x2)"
    assert max(result["full_field"].values()) < 1e-15
    assert max(band[name] for band in result["bands"] for name in PRIMARY + DERIVED) < 1e-15
    assert _compare(capsys, fine, reference)["grid"] == "20x140 (A averaged 2x2)"


def test_a_refined_copy_of_a_quadratic_field_differs_by_the_average_of_its_curvature(tmp_path, capsys):
    """u_z = 1 + 100 x^2 and theta_s = 1e-3 + 0.01 z^2 at the cell centres of each grid.
    The mean of the four fine centres (X +- dx/4, Z +- dz/4) of a coarse cell is the
    coarse value plus 100 (dx/4)^2, resp. 0.01 (dz/4)^2 (dx, dz the coarse cells), so
    L2 = 100 (dx/4)^2 / RMS(u_z) and 0.01 (dz/4)^2 / RMS(theta_s); the linear u_x and
    eps_s average to their coarse values."""
    def quadratic(scene):
        x, z = np.meshgrid(scene.x_centres, scene.z_centres)
        return {"u_x": 0.01 * x, "u_z": 1.0 + 100.0 * x ** 2, "eps_s": 0.2 + 0.1 * z,
                "theta_s": 1e-3 + 0.01 * z ** 2}

    coarse_fields = quadratic(SCENE)
    coarse = _write(tmp_path / "coarse.nc", coarse_fields)
    fine = _write(tmp_path / "fine.nc", quadratic(FINE), FINE)
    result = _compare(capsys, coarse, fine, "--bands", "1")["full_field"]
    rms = {name: np.sqrt(np.mean(values ** 2)) for name, values in coarse_fields.items()}
    assert result["u_z"] == pytest.approx(100.0 * (SCENE.dx / 4) ** 2 / rms["u_z"], rel=1e-9)
    assert result["theta_s"] == pytest.approx(0.01 * (SCENE.dz / 4) ** 2 / rms["theta_s"], rel=1e-9)
    assert result["u_x"] < 1e-13 and result["eps_s"] < 1e-13


def test_coarsened_is_the_mean_of_the_fine_cells_each_coarse_cell_covers():
    fine = np.arange(4 * 6, dtype=float).reshape(4, 6)
    np.testing.assert_array_equal(coarsened(fine, 2), [[3.5, 5.5, 7.5], [15.5, 17.5, 19.5]])
    np.testing.assert_array_equal(coarsened(fine, (1, 3)), [[1.0, 4.0], [7.0, 10.0], [13.0, 16.0], [19.0, 22.0]])


def test_the_text_table_has_the_full_field_the_developed_flow_and_each_band(capsys, reference):
    assert main(["compare", str(reference), str(reference), "--bands", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "on 20x140" in out[0]
    body = [line.split() for line in out[4:]]
    assert [row[0] for row in body] == ["full", "developed", "z", "z", "z"]
    assert out[4 + 1].split()[:4] == ["developed", "z", ">", "0.15"]


def test_var_b_maps_one_file_and_var_maps_both(tmp_path, capsys, reference):
    """B stores u_z as ``W``: --var-b u_z=W reads it; --var u_z=W asks it of A too,
    which has no W, and says so naming A."""
    raw = io.open_dataset(reference).rename({"u_z": "W"})
    renamed = tmp_path / "renamed.nc"
    raw.to_netcdf(renamed)
    assert _compare(capsys, reference, renamed, "--var-b", "u_z=W")["full_field"]["u_z"] == 0.0
    assert main(["compare", str(reference), str(renamed), "--var", "u_z=W"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(reference) in err[0] and "'W'" in err[0]


def _raw(reference_path, change):
    raw = io.open_dataset(reference_path)
    change(raw)
    return raw


@pytest.mark.parametrize("case, message", [
    ("missing", "file not found"),
    ("not_netcdf", "not a readable NetCDF file"),
    ("unknown_var", "'NOPE' (given by --var u_z=NOPE) is missing"),
    ("no_theta", "variable 'theta_s' is missing"),
    ("nan", "NaN or inf values"),
])
def test_bad_inputs_are_one_line_naming_the_file(tmp_path, capsys, reference, case, message):
    bad = tmp_path / "bad.nc"
    extra = []
    if case == "not_netcdf":
        bad.write_text("u_z = 1.0\n")
    elif case == "unknown_var":
        bad = reference
        extra = ["--var-b", "u_z=NOPE"]
    elif case == "no_theta":
        _raw(reference, lambda raw: None).drop_vars("theta_s").to_netcdf(bad)
    elif case == "nan":
        def poison(raw):
            raw["u_z"].values[3, 4] = np.nan
        _raw(reference, poison).to_netcdf(bad)
    assert main(["compare", str(reference), str(bad), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert str(bad) in err[0] and message in err[0]


@pytest.mark.parametrize("nx, nz, height, why", [
    (30, 140, 0.84, "in x, 30 and 20 cells are not whole multiples"),
    (40, 280, 1.68, "in z, they span different domains"),
])
def test_grids_that_do_not_nest_are_one_line_naming_both_files(tmp_path, capsys, reference, nx, nz, height, why):
    x = -0.06 + (np.arange(nx) + 0.5) * 0.12 / nx
    z = (np.arange(nz) + 0.5) * height / nz
    other = _write(tmp_path / "other.nc", synthetic_fields(x, z), x=x, z=z)
    assert main(["compare", str(reference), str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert f"{reference} (20x140 cells" in err[0] and f"{other} ({nx}x{nz} cells" in err[0] and why in err[0]


@pytest.mark.parametrize("bands", ["0", "-3", "200"])
def test_bands_must_be_one_or_more_and_fit_the_grid(capsys, reference, bands):
    assert main(["compare", str(reference), str(reference), "--bands", bands]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--bands {bands}" in err[0]
