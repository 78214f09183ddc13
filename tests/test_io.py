"""The NetCDF contract (SPEC section 6): contract files round-trip, files from other
solvers are brought to the contract form exactly, and every bad input is one
BadInput line naming the file, the variable and the problem."""

import numpy as np
import pytest
import xarray as xr

from _synthetic_fields import SCENE, mfix_style, synthetic_reference
from cfd import closures
from cfd.errors import BadInput
from pipeline import io

MATERIAL = SCENE.material


@pytest.fixture(scope="module")
def reference():
    return synthetic_reference()


def test_contract_file_round_trips(tmp_path, reference):
    path = io.write_atomic(reference, tmp_path / "field.nc")
    back = io.read_field(path)
    for name in io.VARIABLES:
        np.testing.assert_array_equal(back[name].values, reference[name].values)
        assert back[name].attrs["units"] == io.VARIABLES[name][0]
        assert back[name].attrs["long_name"]
    assert back.attrs["Conventions"] == "CF-1.10"
    assert back.attrs["scene_sha256"] == SCENE.content_hash
    assert not list(tmp_path.glob(".*tmp"))


def test_derived_fields_are_the_shared_closures(reference):
    expected = closures.shear_viscosity(reference.eps_s.values, reference.theta_s.values, MATERIAL)
    np.testing.assert_allclose(reference.mu_s.values, expected, rtol=1e-14)


def test_write_atomic_keeps_the_old_file_when_writing_fails(tmp_path, reference):
    path = io.write_atomic(reference, tmp_path / "field.nc")
    before = path.read_bytes()
    broken = reference.copy()
    broken.attrs["unwritable"] = {"a": 1}  # netCDF attributes cannot hold a dict
    with pytest.raises(Exception):
        io.write_atomic(broken, path)
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".*tmp"))


@pytest.mark.parametrize("units, expected, factor", [
    ("m", "m", 1.0), ("cm", "m", 1e-2), ("mm", "m", 1e-3), ("metres", "m", 1.0),
    ("m s-1", "m s-1", 1.0), ("m/s", "m s-1", 1.0), ("cm/s", "m s-1", 1e-2), ("cm s-1", "m s-1", 1e-2),
    ("m s^-1", "m s-1", 1.0), ("m s**-1", "m s-1", 1.0), ("mm/s", "m s-1", 1e-3),
    ("m2 s-2", "m2 s-2", 1.0), ("m^2/s^2", "m2 s-2", 1.0), ("(m/s)^2", "m2 s-2", 1.0),
    ("J/kg", "m2 s-2", 1.0), ("J kg-1", "m2 s-2", 1.0), ("cm2 s-2", "m2 s-2", 1e-4),
    ("1", "1", 1.0), ("", "1", 1.0), ("-", "1", 1.0), ("%", "1", 1e-2),
])
def test_units_are_converted_where_unambiguous(units, expected, factor):
    assert io.si_factor(units, expected) == pytest.approx(factor)


@pytest.mark.parametrize("units, expected", [
    ("furlong", "m"), ("m", "m s-1"), ("m s-1", "m"), ("K", "m2 s-2"), ("kg", "1"), ("m/", "m"),
    ("m/s/s", "m s-1"),
])
def test_units_of_another_dimension_or_unknown_are_refused(units, expected):
    assert io.si_factor(units, expected) is None


def test_mfix_style_file_on_another_grid_is_brought_to_the_contract(tmp_path, reference):
    mfix, truth = mfix_style(reference)
    io.write_atomic(mfix, tmp_path / "mfix.nc")
    field, notes = io.read_any_field(tmp_path / "mfix.nc", MATERIAL)
    assert field.eps_s.dims == ("z", "x")
    assert np.all(np.diff(field.z.values) > 0)
    np.testing.assert_allclose(field.z.values, truth.z.values, rtol=1e-12)
    np.testing.assert_allclose(field.x.values, truth.x.values, rtol=1e-12, atol=1e-15)
    for name in io.PRIMARY:
        np.testing.assert_allclose(field[name].values, truth[name].values, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(field.k_s.values, closures.conductivity(truth.eps_s.values, truth.theta_s.values,
                                                                       MATERIAL), rtol=1e-12)
    assert any("1 - EP_G" in note for note in notes)
    assert any("flipped" in note for note in notes)


def _openfoam_style(reference):
    """alpha.particles, U.particles as (y, x, component), Theta.particles, a length-1 z
    dim, as a 2-D OpenFOAM case sampled onto its cell centres would give."""
    u = np.stack([reference.u_x.values, reference.u_z.values, np.zeros_like(reference.u_x.values)], axis=-1)
    return xr.Dataset(
        {"alpha.particles": (("z", "y", "x"), reference.eps_s.values[None], {"units": "1"}),
         "U.particles": (("z", "y", "x", "component"), u[None], {"units": "m/s"}),
         "Theta.particles": (("z", "y", "x"), reference.theta_s.values[None], {"units": "m2/s2"})},
        coords={"x": ("x", reference.x.values, {"units": "m"}),
                "y": ("y", reference.z.values, {"units": "m"}),
                "z": ("z", [0.0], {"units": "m"})},
    )


def test_openfoam_style_vector_and_singleton_dim(tmp_path, reference):
    io.write_atomic(_openfoam_style(reference), tmp_path / "foam.nc")
    field, notes = io.read_any_field(tmp_path / "foam.nc", MATERIAL)
    for name in io.PRIMARY:
        np.testing.assert_allclose(field[name].values, reference[name].values, rtol=1e-14)
    assert any("U.particles[axial]" in note for note in notes)


def test_any_dimension_order_and_decreasing_x(tmp_path, reference):
    flipped = reference[list(io.PRIMARY)].isel(x=slice(None, None, -1)).transpose("x", "z")
    io.write_atomic(flipped, tmp_path / "t.nc")
    field, _ = io.read_any_field(tmp_path / "t.nc", MATERIAL)
    for name in io.PRIMARY:
        np.testing.assert_array_equal(field[name].values, reference[name].values)


def test_a_user_name_map_wins_over_aliases(tmp_path, reference):
    renamed = reference[list(io.PRIMARY)].rename(
        {"u_x": "vel_a", "u_z": "vel_b", "eps_s": "gas", "theta_s": "T", "x": "across", "z": "along"})
    renamed["gas"] = 1.0 - renamed["gas"]
    io.write_atomic(renamed, tmp_path / "odd.nc")
    with pytest.raises(BadInput, match="variable 'u_x' is missing"):
        io.read_any_field(tmp_path / "odd.nc", MATERIAL)
    name_map = io.parse_name_map(["u_x=vel_a", "u_z=vel_b", "eps_s=1-gas", "theta_s=T",
                                  "x=across", "z=along"])
    field, _ = io.read_any_field(tmp_path / "odd.nc", MATERIAL, name_map)
    for name in io.PRIMARY:
        np.testing.assert_allclose(field[name].values, reference[name].values, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("pair, problem", [
    ("eps_s", "expected NAME=SOURCE"), ("rho=EP_S", "'rho' is not one of"), ("eps_s=", "expected NAME=SOURCE"),
])
def test_bad_name_map_is_one_line(pair, problem):
    with pytest.raises(BadInput, match=problem):
        io.parse_name_map([pair])


def test_derived_fields_in_a_file_are_recomputed(tmp_path, reference):
    stale = reference.copy()
    stale["mu_s"] = stale["mu_s"] * 2.0
    stale = stale.drop_vars("k_s")
    io.write_atomic(stale, tmp_path / "stale.nc")
    field, _ = io.read_any_field(tmp_path / "stale.nc", MATERIAL)
    np.testing.assert_allclose(field.mu_s.values, reference.mu_s.values, rtol=1e-14)
    assert "k_s" in field


def test_truncated_file_is_bad_input(tmp_path, reference):
    path = io.write_atomic(reference, tmp_path / "whole.nc")
    data = path.read_bytes()
    (tmp_path / "cut.nc").write_bytes(data[: len(data) // 3])
    with pytest.raises(BadInput, match="cut.nc: not a readable NetCDF file"):
        io.open_dataset(tmp_path / "cut.nc")


def test_an_x_y_file_takes_v_s1_even_beside_an_out_of_plane_w_s1(tmp_path, reference):
    mfix, truth = mfix_style(reference)
    mfix["W_S1"] = xr.zeros_like(mfix["V_S1"])
    io.write_atomic(mfix, tmp_path / "mfix3.nc")
    field, notes = io.read_any_field(tmp_path / "mfix3.nc", MATERIAL)
    np.testing.assert_allclose(field.u_z.values, truth.u_z.values, rtol=1e-12)
    assert any(note.startswith("u_z     <- V_S1") for note in notes)
    xz = mfix.rename({"y": "z"})  # the same file with the axial coordinate called z: W_S1 is axial
    io.write_atomic(xz, tmp_path / "mfix_xz.nc")
    field, notes = io.read_any_field(tmp_path / "mfix_xz.nc", MATERIAL)
    assert any(note.startswith("u_z     <- W_S1") for note in notes)


def test_x_measured_from_the_wall_is_moved_to_the_centreline(tmp_path, reference):
    from_wall = reference[list(io.PRIMARY)].assign_coords(x=("x", reference.x.values + 0.06, {"units": "m"}))
    io.write_atomic(from_wall, tmp_path / "wall.nc")
    field, notes = io.read_any_field(tmp_path / "wall.nc", MATERIAL)
    np.testing.assert_allclose(field.x.values, reference.x.values, atol=1e-15)
    assert any("shifted by -0.06 m" in note for note in notes)
    off_centre = reference[list(io.PRIMARY)].assign_coords(x=("x", reference.x.values + 0.01, {"units": "m"}))
    io.write_atomic(off_centre, tmp_path / "off.nc")
    field, _ = io.read_any_field(tmp_path / "off.nc", MATERIAL)
    np.testing.assert_allclose(field.x.values, reference.x.values + 0.01)


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    """A writer killed mid-write leaves .<name>.<pid>.<random>.tmp; the next atomic
    write of that file removes it when the PID is gone, and leaves a live writer's."""
    import os
    import subprocess
    import sys

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    orphan = tmp_path / f".scores.json.{gone}.abc123.tmp"
    orphan.write_text("half")
    alive = tmp_path / f".scores.json.{os.getpid()}.def456.tmp"
    alive.write_text("in progress")
    other = tmp_path / f".model.h5.{gone}.xyz.tmp"
    other.write_text("half")
    io.write_bytes_atomic(b"{}\n", tmp_path / "scores.json")
    assert not orphan.exists() and alive.exists() and other.exists()
    assert (tmp_path / "scores.json").read_bytes() == b"{}\n"


def test_the_settings_keys_keep_their_canonical_forms():
    """Every committed output records one of these keys, so neither form may drift: the
    stages' compact JSON, and the training's json default separators (", ", ": ")."""
    parts = {"stage": "sample", "seed": 1, "noise": 0.05, "files": ["ab", None]}
    # sha256 of {"files":["ab",null],"noise":0.05,"seed":1,"stage":"sample"}
    assert io.settings_sha256(parts) == "3a4f6ce9d9b87174a9b781fa27bc3788c7b399ec89d3561c1545b45cfdf4f194"
    # sha256 of {"files": ["ab", null], "noise": 0.05, "seed": 1, "stage": "sample"}
    assert io.settings_sha256(parts, compact=False) == (
        "0a8afbfd3d34adf826d899c9e3ec1d81f519066b6b5476e7e32e5e4fe0dad218")
