"""Every NetCDF file the project writes passes the IOOS compliance checker's CF 1.10
suite with no errors (SPEC section 6): the CFD reference, the probes and the
reconstruction of a real pipe_tiny run, and an external field normalised by
``run all --reference``."""

import json

import pytest

from _synthetic_fields import mfix_style
from pinn import recipes
from pipeline import io
from pipeline.cli import main

checker = pytest.importorskip("compliance_checker.runner")


def cf_errors(path, tmp_path):
    """The checker's high-priority (error) messages for ``path``."""
    suite = checker.CheckSuite()
    suite.load_all_available_checkers()
    report = tmp_path / f"{path.name}.json"
    checker.ComplianceChecker.run_checker(str(path), ["cf:1.10"], 0, "normal",
                                          output_filename=str(report), output_format="json")
    result = json.loads(report.read_text())["cf:1.10"]
    return [message for entry in result.get("high_priorities", []) for message in entry.get("msgs", [])]


@pytest.fixture(scope="module")
def pipe_tiny_run(tmp_path_factory):
    """The real CFD (pipe_tiny, about 10 s) and a 10-step training; then the same
    reference renamed MFIX-style and given back with --reference."""
    root = tmp_path_factory.mktemp("cf")
    patch = pytest.MonkeyPatch()
    patch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=10, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    try:
        assert main(["run", "all", "--scene", "pipe_tiny", "--out", str(root / "own"), "--budget", "test"]) == 0
        reference = io.read_field(root / "own" / "reference" / "pipe_tiny.nc")
        external = root / "mfix.nc"
        mfix_style(reference)[0].to_netcdf(external)
        assert main(["run", "all", "--scene", "pipe_tiny", "--reference", str(external),
                     "--out", str(root / "external"), "--budget", "test"]) == 0
    finally:
        patch.undo()
    return root


def test_every_written_netcdf_passes_the_cf_checker(pipe_tiny_run, tmp_path):
    written = sorted([*(pipe_tiny_run / "own").rglob("*.nc"), *(pipe_tiny_run / "external").rglob("*.nc")])
    names = {str(path.relative_to(pipe_tiny_run)) for path in written}
    assert {"own/reference/pipe_tiny.nc", "own/pipe_tiny/heights8/probes.nc",
            "own/pipe_tiny/heights8/reconstruction.nc", "external/mfix/reference.nc"} <= names, names
    for path in written:
        assert cf_errors(path, tmp_path) == [], path


def test_the_checker_sees_a_fill_value_on_a_coordinate(pipe_tiny_run, tmp_path):
    """The check can fail: a coordinate with a _FillValue (xarray's default for
    floats) is an error of CF section 2.5.1."""
    dataset = io.read_field(pipe_tiny_run / "own" / "reference" / "pipe_tiny.nc")
    bad = tmp_path / "bad.nc"
    dataset.to_netcdf(bad)
    assert any("_FillValue" in message for message in cf_errors(bad, tmp_path))


def test_the_fine_field_passes_the_cf_checker(pipe_tiny_run, tmp_path):
    """The averaged fine field (pipeline/fine.py), made here from the real pipe_tiny
    reference refined twice, and the committed one of ``pipe`` where it is present."""
    import numpy as np
    from pathlib import Path

    from cfd.scene import load_scene
    from pipeline import fine

    scene = load_scene("pipe_tiny")
    reference = io.read_field(pipe_tiny_run / "own" / "reference" / "pipe_tiny.nc")
    rung = fine.fine_scene(scene)
    primary = {name: np.repeat(np.repeat(reference[name].values, 2, axis=0), 2, axis=1) for name in io.PRIMARY}
    dataset = io.field_dataset(rung.x_centres, rung.z_centres, io.add_derived(primary, scene.material),
                               title="fine", source="tests", history="refined", attrs=io.scene_attributes(rung))
    source = io.write_atomic(dataset, tmp_path / "rung.nc")
    made = io.write_atomic(fine.averaged(io.read_field(source), scene, source), tmp_path / "pipe_tiny_fine.nc")
    committed = Path(__file__).resolve().parents[1] / "results" / "reference" / "pipe_fine.nc"
    for path in [made] + ([committed] if committed.is_file() else []):
        assert cf_errors(path, tmp_path) == [], path
