"""The `pipeline` command: every bad input of issue 4 stops with exit status 2 and
one line on stderr naming the file, the variable and the problem, with no traceback
and nothing under results/ changed."""

import shutil
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

from _synthetic_fields import FakeStages, mfix_style, synthetic_reference
from pipeline import io
from pipeline.cli import main


@pytest.fixture(scope="module")
def reference():
    return synthetic_reference()


@pytest.fixture(scope="module")
def finished_results(tmp_path_factory, reference):
    """A results tree with a finished run of an external file named external.nc."""
    root = tmp_path_factory.mktemp("finished")
    mfix, _ = mfix_style(reference)
    io.write_atomic(mfix, root / "external.nc")
    with pytest.MonkeyPatch.context() as patch:
        FakeStages().install(patch)
        assert main(["run", "all", "--scene", "pipe_tiny", "--reference", str(root / "external.nc"),
                     "--out", str(root / "results")]) == 0
    return root / "results"


def _snapshot(root):
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in root.rglob("*")}


def _contract(reference):
    return reference[list(io.PRIMARY)].copy(deep=True)


def _with_value(name, index, value):
    def make(reference):
        dataset = _contract(reference)
        dataset[name].values[index] = value
        return dataset
    return make


def _missing(reference):
    return _contract(reference).drop_vars("theta_s")


def _non_monotone(reference):
    dataset = _contract(reference)
    z = dataset.z.values.copy()
    z[[10, 11]] = z[[11, 10]]
    return dataset.assign_coords(z=("z", z, {"units": "m"}))


def _repeated_coordinate(reference):
    dataset = _contract(reference)
    z = dataset.z.values.copy()
    z[11] = z[10]
    return dataset.assign_coords(z=("z", z, {"units": "m"}))


def _staggered(reference):
    dataset = _contract(reference)
    x_face = np.linspace(-0.06, 0.06, dataset.sizes["x"] + 1)
    u_face = np.zeros((dataset.sizes["z"], x_face.size))
    dataset = dataset.drop_vars("u_x")
    dataset["u_x"] = (("z", "x_face"), u_face, {"units": "m s-1"})
    return dataset.assign_coords(x_face=("x_face", x_face, {"units": "m"}))


def _three_d(reference):
    dataset = _contract(reference)
    return xr.concat([dataset, dataset, dataset], dim="time").transpose("time", "z", "x")


def _unknown_units(reference):
    dataset = _contract(reference)
    dataset["u_z"].attrs["units"] = "furlongs per fortnight"
    return dataset


def _no_units(reference):
    dataset = _contract(reference)
    del dataset["theta_s"].attrs["units"]
    return dataset


def _curvilinear(reference):
    dataset = _contract(reference).rename({"x": "i", "z": "j"})
    grid_x, grid_z = np.meshgrid(reference.x.values, reference.z.values)
    grid_x = grid_x * (1.0 + 0.1 * grid_z)  # a channel that widens: not rectilinear
    return dataset.assign_coords(x=(("j", "i"), grid_x, {"units": "m"}),
                                 z=(("j", "i"), grid_z, {"units": "m"}))


def _no_coordinates(reference):
    return _contract(reference).drop_vars(["x", "z"])


def _text_variable(reference):
    dataset = _contract(reference)
    dataset["u_x"] = (("z", "x"), np.full(dataset.u_x.shape, "fast", dtype=object), {"units": "m s-1"})
    return dataset


BAD_FILES = {
    "no coordinates": (_no_coordinates, "coordinate for dimension 'z' is missing"),
    "text variable": (_text_variable, "cannot be read as a field"),
    "missing variable": (_missing, "variable 'theta_s' is missing"),
    "NaN": (_with_value("eps_s", (3, 4), np.nan), "'eps_s' (eps_s) has 1 NaN or inf values"),
    "inf": (_with_value("u_z", (5, 5), np.inf), "'u_z' (u_z) has 1 NaN or inf values"),
    "eps_s at packing": (_with_value("eps_s", (0, 0), 0.63), "variable 'eps_s' must lie in [0, 0.63)"),
    "eps_s negative": (_with_value("eps_s", (0, 0), -0.01), "variable 'eps_s' must lie in [0, 0.63)"),
    "theta_s negative": (_with_value("theta_s", (2, 2), -1e-5), "variable 'theta_s' is negative"),
    "non-monotone coordinate": (_non_monotone, "coordinate 'z' is not strictly monotone"),
    "repeated coordinate": (_repeated_coordinate, "coordinate 'z' is not strictly monotone"),
    "mismatched coordinates": (_staggered, "'u_x' (u_x) lies on dims ('z', 'x_face')"),
    "curvilinear grid": (_curvilinear, "coordinate 'x' varies along 'j' too: the grid is not rectilinear"),
    "wrong dimensionality": (_three_d, "has dims ('time', 'z', 'x') (3, 140, 20); need a 2-D field"),
    "unknown units": (_unknown_units, "variable 'u_z' (u_z) has unknown units 'furlongs per fortnight'"),
    "no units": (_no_units, "variable 'theta_s' (theta_s) has no 'units' attribute"),
}


def _assert_one_line(captured, path, problem):
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"pipeline: error: {path}"), lines[0]
    assert problem in lines[0], lines[0]
    assert "Traceback" not in captured.err


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_check_and_run_all(case, tmp_path, reference, finished_results, capsys, monkeypatch):
    make, problem = BAD_FILES[case]
    results = tmp_path / "results"
    shutil.copytree(finished_results, results)
    before = _snapshot(results)
    path = tmp_path / "external.nc"  # the same name as the finished run: its results must survive
    make(reference).to_netcdf(path)

    assert main(["check", str(path)]) == 2
    _assert_one_line(capsys.readouterr(), path, problem)

    fakes = FakeStages().install(monkeypatch)
    assert main(["run", "all", "--scene", "pipe_tiny", "--reference", str(path), "--out", str(results)]) == 2
    _assert_one_line(capsys.readouterr(), path, problem)
    assert _snapshot(results) == before
    assert fakes.cfd_calls == fakes.train_calls == 0


@pytest.mark.parametrize("content, problem", [
    (b"this is not a NetCDF file\n", "not a readable NetCDF file"),
    (None, "not a readable NetCDF file, or a truncated one"),
])
def test_unreadable_and_truncated_files(content, problem, tmp_path, reference, finished_results, capsys):
    path = tmp_path / "external.nc"
    if content is None:
        whole = io.write_atomic(reference, tmp_path / "whole.nc").read_bytes()
        content = whole[: len(whole) // 2]
    path.write_bytes(content)
    results = tmp_path / "results"
    shutil.copytree(finished_results, results)
    before = _snapshot(results)
    assert main(["check", str(path)]) == 2
    _assert_one_line(capsys.readouterr(), path, problem)
    assert main(["run", "all", "--scene", "pipe_tiny", "--reference", str(path), "--out", str(results)]) == 2
    _assert_one_line(capsys.readouterr(), path, problem)
    assert _snapshot(results) == before


def test_missing_file(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nowhere.nc")]) == 2
    _assert_one_line(capsys.readouterr(), tmp_path / "nowhere.nc", "file not found")


def test_check_accepts_an_mfix_style_file_and_says_how(tmp_path, reference, capsys):
    mfix, _ = mfix_style(reference)
    io.write_atomic(mfix, tmp_path / "mfix.nc")
    assert main(["check", str(tmp_path / "mfix.nc")]) == 0
    out = capsys.readouterr().out
    assert "ok, can be brought to the contract form" in out
    assert "16 x 100 cell centres" in out
    assert "eps_s   <- 1 - EP_G" in out and "cm s-1 -> m s-1" in out


def test_check_with_a_name_map(tmp_path, reference, capsys):
    renamed = reference[list(io.PRIMARY)].rename({"eps_s": "solids"})
    renamed.to_netcdf(tmp_path / "renamed.nc")
    assert main(["check", str(tmp_path / "renamed.nc")]) == 2
    _assert_one_line(capsys.readouterr(), tmp_path / "renamed.nc", "variable 'eps_s' is missing")
    assert main(["check", str(tmp_path / "renamed.nc"), "--var", "eps_s=solids"]) == 0
    assert "eps_s   <- solids (from --var)" in capsys.readouterr().out
    assert main(["check", str(tmp_path / "renamed.nc"), "--var", "eps_s=nothing"]) == 2
    _assert_one_line(capsys.readouterr(), tmp_path / "renamed.nc", "variable 'nothing'")


@pytest.mark.parametrize("argv, problem", [
    (["run", "all", "--probes", "heights3"], "invalid choice: 'heights3'"),
    (["run", "sample", "--seed", "one"], "invalid int value: 'one'"),
    (["run", "all", "--scene", "no_such_scene"], "no_such_scene: unknown scene"),
    (["run", "sample", "--scene", "pipe_tiny", "--noise", "-0.1"], "--noise -0.1"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    (["run", "all", "--reference", "/no/such.nc"], "/no/such.nc: file not found"),
])
def test_bad_arguments_exit_2_with_one_line(argv, problem, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if argv[:2] == ["run", "sample"] and "--noise" in argv:
        FakeStages().run_cfd(__import__("cfd.scene", fromlist=["load_scene"]).load_scene("pipe_tiny"),
                             tmp_path / "results", False, False)
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and problem in lines[0], captured.err


def test_scenes_lists_every_builtin_with_its_effects(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "pipe_tiny" in out and "20x140" in out and "collisional_stress" in out
    pipe = next(line for line in out.splitlines() if line.split()[0] == "pipe")
    assert "convection: van_leer" in pipe and "correction" not in pipe
    dense = next(line for line in out.splitlines() if line.split()[0] == "stability_dense_inlet")
    assert "correction: simplec" in dense and "frictional_stress" in dense


def test_console_script_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.nc"
    bad.write_text("garbage")
    completed = subprocess.run([sys.executable, "-m", "pipeline.cli", "check", str(bad)],
                               capture_output=True, text=True, timeout=120)
    assert completed.returncode == 2
    assert completed.stderr.count("\n") == 1 and "Traceback" not in completed.stderr
    assert completed.stderr.startswith(f"pipeline: error: {bad}: not a readable NetCDF file")


def test_check_a_contract_file(tmp_path, reference, capsys):
    io.write_atomic(reference, tmp_path / "ours.nc")
    assert main(["check", str(tmp_path / "ours.nc")]) == 0
    out = capsys.readouterr().out
    assert "ok, already in the contract form" in out and "20 x 140 cell centres" in out
