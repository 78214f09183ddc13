"""The baseline (SPEC section 7, ``scores.json["baseline"]``): the probes interpolated
onto the reference grid with no physics. Linear in z between whole probe rows, held
beyond the outermost ones; a thin-plate spline through scattered probes. Each passes
through its probes and is exact for the fields its method spans; the score stage
writes its L2 beside the PINN's, over the same quantities."""

import json

import numpy as np
import pytest
import xarray as xr

from _synthetic_fields import SCENE, FakeStages, synthetic_reference
from cfd.errors import BadInput
from pipeline import io
from pipeline.baseline import (LINEAR_IN_Z, THIN_PLATE_SPLINE, baseline_fields, interpolate_probes,
                               probe_rows)
from pipeline.cli import main
from pipeline.sample import sample_probes
from pipeline.score import baseline_scores, score

TINY = ["--scene", "pipe_tiny"]


@pytest.fixture(scope="module")
def reference():
    return synthetic_reference()


def _reference_of(fields):
    """A contract Dataset on the pipe_tiny grid holding ``fields(grid_x, grid_z)``."""
    grid_x, grid_z = np.meshgrid(SCENE.x_centres, SCENE.z_centres)
    return io.field_dataset(SCENE.x_centres, SCENE.z_centres, io.add_derived(fields(grid_x, grid_z), SCENE.material),
                            title="t", source="tests", history="t", attrs=io.scene_attributes(SCENE))


def _rows_of(probes, reference):
    return [int(np.argmin(np.abs(reference.z.values - height))) for height in probes.attrs["row_heights"]]


@pytest.mark.parametrize("strategy", ["heights8", "heights4", "heights2"])
def test_the_rows_baseline_is_the_probes_at_every_probe_row(reference, strategy):
    probes = sample_probes(reference, strategy)
    baseline = baseline_fields(probes, reference, SCENE.material)
    assert baseline.attrs["baseline_method"] == LINEAR_IN_Z
    rows = _rows_of(probes, reference)
    for name in io.PRIMARY:
        np.testing.assert_array_equal(baseline[name].values[rows], reference[name].values[rows])
        # ... and between two rows it is not the reference, which is curved in z there
    assert not np.allclose(baseline["eps_s"].values, reference["eps_s"].values, rtol=1e-3)


def test_a_field_linear_in_z_is_reproduced_between_the_rows_and_held_beyond_them():
    reference = _reference_of(lambda x, z: {
        "u_x": 1e-3 * x / 0.06 - 2e-3 * z,
        "u_z": 1.5 * (1.0 - (x / 0.06) ** 2) + 0.4 * z * (1.0 + x / 0.06),
        "eps_s": 0.1 + 0.3 * z - 0.1 * (x / 0.06) ** 2,
        "theta_s": 1e-4 + 2e-3 * z * (x / 0.06) ** 4 + 1e-3 * z,
    })
    probes = sample_probes(reference, "heights4")
    baseline = baseline_fields(probes, reference, SCENE.material)
    rows = _rows_of(probes, reference)
    between = slice(rows[0], rows[-1] + 1)
    for name in io.PRIMARY:
        ours, truth = baseline[name].values, reference[name].values
        np.testing.assert_allclose(ours[between], truth[between], rtol=1e-12, atol=1e-15)
        # beyond the outermost rows each row is held (the documented extrapolation)
        np.testing.assert_array_equal(ours[:rows[0]], np.broadcast_to(truth[rows[0]], ours[:rows[0]].shape))
        np.testing.assert_array_equal(ours[rows[-1] + 1:],
                                      np.broadcast_to(truth[rows[-1]], ours[rows[-1] + 1:].shape))
    assert score(baseline, reference)["full_field"]["u_z"] > 0.0  # the inlet and outlet rows are held


def test_the_spline_baseline_passes_through_the_scattered_probes(reference):
    probes = sample_probes(reference, "random640", seed=3)
    baseline = baseline_fields(probes, reference, SCENE.material)
    assert baseline.attrs["baseline_method"] == THIN_PLATE_SPLINE
    at_probes = dict(x=probes.x, z=probes.z, method="nearest")
    for name in io.PRIMARY:
        np.testing.assert_allclose(baseline[name].sel(**at_probes).values, probes[name].values,
                                   rtol=1e-7, atol=1e-9 * float(np.abs(probes[name]).max()))


def test_the_spline_reproduces_a_field_affine_in_x_and_z():
    reference = _reference_of(lambda x, z: {
        "u_x": 2e-3 * x - 1e-3 * z + 1e-4,
        "u_z": 1.2 + 3.0 * x + 0.5 * z,
        "eps_s": 0.3 + 1.5 * x + 0.2 * z,
        "theta_s": 2e-3 + 1e-2 * x + 1e-3 * z,
    })
    probes = sample_probes(reference, "random640", seed=1)
    baseline = baseline_fields(probes, reference, SCENE.material)
    assert baseline.attrs["baseline_clamped_eps_s"] == baseline.attrs["baseline_clamped_theta_s"] == 0
    for name in io.PRIMARY:
        scale = float(np.abs(reference[name].values).max())
        np.testing.assert_allclose(baseline[name].values, reference[name].values, rtol=0, atol=1e-9 * scale)


def test_rows_with_a_cell_missing_are_scattered_probes(reference):
    probes = sample_probes(reference, "heights8").isel(probe=slice(1, None))
    assert probe_rows(probes.x.values, probes.z.values, reference.x.values, reference.z.values) is None
    assert baseline_fields(probes, reference, SCENE.material).attrs["baseline_method"] == THIN_PLATE_SPLINE


def test_noisy_probes_are_interpolated_as_given(reference):
    probes = sample_probes(reference, "heights8", seed=2, noise=0.05)
    baseline = baseline_fields(probes, reference, SCENE.material)
    row = _rows_of(probes, reference)[3]
    given = probes["u_z"].values[np.isclose(probes.z.values, reference.z.values[row])]
    np.testing.assert_array_equal(baseline["u_z"].values[row], given)
    assert not np.array_equal(given, reference["u_z"].values[row])


def test_derived_quantities_come_from_the_baselines_own_fields_through_the_closures(reference):
    probes = sample_probes(reference, "heights4")
    baseline = baseline_fields(probes, reference, SCENE.material)
    derived = io.add_derived({name: baseline[name].values for name in io.PRIMARY}, SCENE.material)
    for name in ("mu_s", "k_s", "gamma_s", "p_kin", "p_col"):
        np.testing.assert_array_equal(baseline[name].values, derived[name])
    scores = baseline_scores(baseline, reference)
    assert set(scores["full_field"]) == set(io.SCORED) and scores["method"] == LINEAR_IN_Z
    assert all(value is not None and value > 0.0 for value in scores["full_field"].values())


def test_an_overshooting_spline_is_clamped_where_the_closures_are_defined():
    """A hot, thin wall layer sampled at a few scattered points: the spline dips below
    zero between them, the clamp counts those cells and every derived field is finite."""
    reference = _reference_of(lambda x, z: {
        "u_x": 0.0 * x + 1e-4, "u_z": 1.0 + 0.0 * z, "eps_s": 0.3 + 0.0 * z,
        "theta_s": 1e-6 + 1e-2 * np.exp(-((0.06 - np.abs(x)) / 0.004) ** 2) * (1.0 + z),
    })
    probes = sample_probes(reference, "random640", seed=0)
    baseline = baseline_fields(probes, reference, SCENE.material)
    assert baseline.attrs["baseline_clamped_theta_s"] > 0
    assert float(baseline["theta_s"].min()) >= 0.0
    assert all(np.all(np.isfinite(baseline[name].values)) for name in io.SCORED)


def _with_nan(probes, name):
    values = probes[name].values.copy()
    values[5] = np.nan
    return probes.assign({name: (probes[name].dims, values, probes[name].attrs)})


def test_bad_probes_are_a_clear_error_naming_the_file(reference):
    probes = sample_probes(reference, "heights8")
    with pytest.raises(BadInput, match=r"^run/probes\.nc: variable 'theta_s' has NaN"):
        interpolate_probes(_with_nan(probes, "theta_s"), reference.x.values, reference.z.values, "run/probes.nc")
    one_row = probes.isel(probe=np.flatnonzero(probes.z.values == probes.z.values[0]))
    with pytest.raises(BadInput, match=r"^run/probes\.nc: the probes fill a single row .* at least two rows"):
        interpolate_probes(one_row, reference.x.values, reference.z.values, "run/probes.nc")
    line = one_row.isel(probe=slice(0, 12))  # scattered, but all on one line: no spline
    with pytest.raises(BadInput, match=r"^run/probes\.nc: the 12 probes cannot carry a thin-plate spline"):
        interpolate_probes(line, reference.x.values, reference.z.values, "run/probes.nc")


def test_the_score_stage_writes_the_baseline_beside_every_quantity(tmp_path, monkeypatch, capsys):
    fakes = FakeStages().install(monkeypatch)
    out = ["--out", str(tmp_path / "results")]
    for probes, method in (("heights8", LINEAR_IN_Z), ("random640", THIN_PLATE_SPLINE)):
        assert main(["run", "all", *TINY, *out, "--probes", probes]) == 0
        run_dir = tmp_path / "results" / "pipe_tiny" / probes
        scores = json.loads((run_dir / "scores.json").read_text())
        baseline = scores["baseline"]
        assert baseline["method"] == method
        assert set(baseline["full_field"]) == set(scores["full_field"]) == set(io.SCORED)
        assert list(baseline["heights"]) == list(scores["heights"])
        for height, figures in baseline["heights"].items():
            assert set(figures) == set(scores["heights"][height])
        # the figures are those of the module on the run's own files
        reference = io.read_field(tmp_path / "results" / "reference" / "pipe_tiny.nc")
        expected = baseline_scores(baseline_fields(io.read_probes(run_dir / "probes.nc"), reference,
                                                   SCENE.material), reference)
        assert baseline == json.loads(json.dumps(expected))
        text = capsys.readouterr().out
        assert "probes alone" in text
        report = (tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
        assert f"| `u_z` | {scores['full_field']['u_z']:.2e} | {baseline['full_field']['u_z']:.2e} |" in report
        ratio = baseline["full_field"]["eps_s"] / scores["full_field"]["eps_s"]
        assert "What the physics buys" in report and f"`eps_s` {ratio:.3g}" in report
    assert fakes.train_calls == 2


def test_a_stale_score_is_redone_with_its_baseline_and_nothing_is_retrained(tmp_path, monkeypatch, capsys):
    fakes = FakeStages().install(monkeypatch)
    out = ["--out", str(tmp_path / "results")]
    assert main(["run", "all", *TINY, *out]) == 0
    path = tmp_path / "results" / "pipe_tiny" / "heights8" / "scores.json"
    old = json.loads(path.read_text())
    old.pop("baseline")
    old["inputs_sha256"] = "a score written before the baseline"
    path.write_text(json.dumps(old))
    capsys.readouterr()
    assert main(["run", "all", *TINY, *out]) == 0
    text = capsys.readouterr().out
    assert "train     up to date" in text and "score     wrote" in text
    assert fakes.train_calls == 1 and "baseline" in json.loads(path.read_text())


def test_the_score_stage_names_a_probe_file_it_cannot_interpolate(tmp_path, monkeypatch, capsys):
    FakeStages().install(monkeypatch)
    out = [*TINY, "--out", str(tmp_path / "results")]
    assert main(["run", "all", *out]) == 0
    path = tmp_path / "results" / "pipe_tiny" / "heights8" / "probes.nc"
    broken = _with_nan(xr.load_dataset(path), "u_z")
    broken.to_netcdf(path)
    (tmp_path / "results" / "pipe_tiny" / "heights8" / "scores.json").unlink()
    capsys.readouterr()
    assert main(["run", "score", *out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path}: variable 'u_z' has NaN or inf values" in err
