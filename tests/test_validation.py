"""Held-out probe validation: the split, the error at held-out probes by hand, and
`run all --validate` through the real training stage, with no reference field in it."""

import json

import numpy as np
import pytest
import xarray as xr

from _synthetic_fields import FakeStages
from pinn import recipes
from cfd.errors import BadInput
from pipeline import io, stages, validation
from pipeline.cli import main


def test_the_split_holds_out_a_seeded_eighth_and_partitions_the_probes():
    fit, held = validation.holdout_indices(640, seed=0)
    assert held.size == 80 and fit.size == 560
    assert np.array_equal(np.sort(np.concatenate([fit, held])), np.arange(640))
    again_fit, again_held = validation.holdout_indices(640, seed=0)
    assert np.array_equal(held, again_held)
    assert not np.array_equal(held, validation.holdout_indices(640, seed=1)[1])
    with pytest.raises(ValueError):
        validation.holdout_indices(1, seed=0)


def _probes_and_field():
    x = np.array([-0.5, 0.5]) * 0.01
    z = np.array([0.1, 0.2, 0.3])
    field = {name: (("z", "x"), np.arange(6, dtype=float).reshape(3, 2) + offset)
             for name, offset in zip(validation.QUANTITIES, (1.0, 2.0, 3.0, 4.0))}
    reconstruction = xr.Dataset(field, coords={"x": x, "z": z})
    px, pz = np.array([x[0], x[1], x[1]]), np.array([z[0], z[1], z[2]])
    probes = xr.Dataset({name: ("probe", reconstruction[name].values[[0, 1, 2], [0, 1, 1]])
                         for name in validation.QUANTITIES} | {"x": ("probe", px), "z": ("probe", pz)})
    return reconstruction, probes


def test_the_height_split_holds_out_one_interior_height():
    z = np.repeat([0.1, 0.2, 0.3, 0.4], 5)
    for seed in range(6):
        fit, held, height = validation.holdout_height(z, seed)
        assert height in (0.2, 0.3)   # never the lowest or the highest
        assert np.all(z[held] == height) and np.all(z[fit] != height) and held.size == 5
        assert np.array_equal(np.sort(np.concatenate([fit, held])), np.arange(z.size))
    assert {validation.holdout_height(z, seed)[2] for seed in range(20)} == {0.2, 0.3}
    with pytest.raises(ValueError, match="three or more"):
        validation.holdout_height(np.repeat([0.1, 0.4], 5), 0)


def _twin(x, z, index):
    """The index of probe ``index``'s mirror image about x = 0 (itself on the axis), or None."""
    match = np.flatnonzero(np.isclose(z, z[index]) & np.isclose(x, -x[index], atol=1e-12))
    return int(match[0]) if match.size else None


def test_the_pairs_split_holds_out_both_mirror_twins():
    x = np.tile((np.arange(10) - 4.5) * 0.012, 8)   # 10 cell centres across a symmetric width
    z = np.repeat(np.linspace(0.05, 0.8, 8), 10)    # at 8 heights: 40 mirror pairs
    fit, held, pairs = validation.holdout_mirror_pairs(x, z, seed=0)
    assert pairs == 5 and held.size == 10 and fit.size == 70
    assert np.array_equal(np.sort(np.concatenate([fit, held])), np.arange(80))
    assert all(_twin(x, z, i) in held for i in held)   # no held-out probe has its twin fitted
    assert np.array_equal(held, validation.holdout_mirror_pairs(x, z, seed=0)[1])
    assert not np.array_equal(held, validation.holdout_mirror_pairs(x, z, seed=1)[1])
    # the points split, by contrast, leaves most held-out probes' twins in the fit set
    _, points_held = validation.holdout_indices(80, seed=0)
    assert sum(_twin(x, z, i) not in points_held for i in points_held) > points_held.size // 2
    # a probe without a twin and one on the axis are pairs of one
    lone_x, lone_z = np.array([-0.01, 0.01, 0.0, 0.02]), np.full(4, 0.1)
    for seed in range(8):
        _, held, pairs = validation.holdout_mirror_pairs(lone_x, lone_z, seed)
        assert pairs == 1 and held.tolist() in ([0, 1], [2], [3])
    with pytest.raises(ValueError, match="1 mirror pair"):
        validation.holdout_mirror_pairs(np.array([-0.01, 0.01]), np.array([0.1, 0.1]), 0)


def test_held_out_errors_by_hand():
    reconstruction, probes = _probes_and_field()
    held = np.array([0, 2])
    assert validation.held_out_errors(reconstruction, probes, held) == {name: 0.0 for name in validation.QUANTITIES}
    off = reconstruction.copy(deep=True)
    for name in validation.QUANTITIES:
        off[name] = off[name] * 1.1
    errors = validation.held_out_errors(off, probes, held)
    assert all(value == pytest.approx(0.1) for value in errors.values())


def test_the_noise_is_taken_out_of_the_held_out_error():
    """Probes drawn as the sampler draws them (m = t (1 + R xi)) from a known truth: the
    estimate from the noisy probes alone recovers the prediction's error against the
    truth, which the raw figure hides under the noise."""
    rng = np.random.default_rng(3)
    truth = 0.2 + np.abs(np.sin(np.linspace(0.0, 7.0, 200_000)))
    noise = 0.05
    measured = truth * (1.0 + noise * rng.standard_normal(truth.size))
    for off in (0.01, 0.02, 0.04):
        predicted = truth * (1.0 + off * rng.standard_normal(truth.size))
        true_error = validation.relative_rms(predicted, truth)
        raw = validation.relative_rms(predicted, measured)
        estimate = validation.above_noise({"u_z": raw}, noise)["u_z"]
        assert raw > noise
        assert estimate == pytest.approx(true_error, rel=0.05)
    # a prediction as good as the truth itself reads, within the scatter, as lost in the noise
    estimate = validation.above_noise({"u_z": validation.relative_rms(truth, measured)}, noise)["u_z"]
    assert estimate is None or estimate < 2e-3
    assert validation.above_noise({"u_z": 0.03, "eps_s": None}, 0.0) == {"u_z": 0.03, "eps_s": None}
    assert validation.above_noise({"u_z": 0.04}, 0.05) == {"u_z": None}
    with pytest.raises(BadInput, match="probe noise -0.1"):
        validation.above_noise({"u_z": 0.04}, -0.1)


def test_the_paired_change_is_in_standard_errors_of_the_probe_noise():
    """Two fixed predictions, 2 % and 1 % off a known truth, scored on many noise draws
    of the same 400 probes: the z-score scatters by 1 about the change against the truth
    over its standard error; without noise there is none."""
    rng = np.random.default_rng(0)
    n, noise = 400, 0.05
    truth = 0.2 + np.abs(np.sin(np.linspace(0.0, 7.0, n)))
    first = truth * (1.0 + 0.02 * rng.standard_normal(n))
    second = truth * (1.0 + 0.01 * rng.standard_normal(n))
    z = np.array([validation.paired_change(first, second, truth * (1.0 + noise * rng.standard_normal(n)), noise)
                  for _ in range(1000)])
    spread = 2.0 * noise * np.sqrt(np.sum((second - first) ** 2 * truth ** 2)) / np.sum(truth ** 2)
    expected = (np.sum((second - truth) ** 2) - np.sum((first - truth) ** 2)) / np.sum(truth ** 2) / spread
    assert expected < -2.0
    assert z.mean() == pytest.approx(expected, abs=0.15)
    assert z.std() == pytest.approx(1.0, abs=0.1)
    assert validation.paired_change(first, second, truth, 0.0) is None
    assert validation.paired_change(first, first, truth, noise) is None


def test_run_all_validate_with_the_real_training_stage(tmp_path, monkeypatch, capsys):

    fakes = FakeStages()
    monkeypatch.setattr(stages, "run_cfd", fakes.run_cfd)
    monkeypatch.setattr(stages, "cfd_is_up_to_date", fakes.cfd_is_up_to_date)
    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=10, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    out = ["--scene", "pipe_tiny", "--out", str(tmp_path / "results"), "--budget", "test", "--quiet"]
    assert main(["run", "all", *out, "--validate"]) == 0
    run_dir = tmp_path / "results" / "pipe_tiny" / "heights8"
    result = json.loads((run_dir / "validation.json").read_text())
    probes = io.open_dataset(run_dir / "probes.nc")
    count = probes.sizes[io.PROBE]
    assert result["split"]["held_out"] == round(count / 8) and result["split"]["fit"] == count - round(count / 8)
    fit = io.open_dataset(run_dir / "validation" / "probes_fit.nc")
    held = np.array(result["split"]["held_out_indices"])
    fit_points = set(zip(fit["x"].values.tolist(), fit["z"].values.tolist()))
    held_points = set(zip(probes["x"].values[held].tolist(), probes["z"].values[held].tolist()))
    assert not fit_points & held_points
    assert set(result["held_out_l2"]) == set(validation.QUANTITIES)
    assert all(np.isfinite(v) and v > 0 for v in result["held_out_l2"].values())
    assert result["iterations"] == 10
    curve = result["held_out_history"]   # monitored at the start and the end only
    assert curve["step"] == [0, 10] and len(curve["wall_s"]) == 2
    for name in validation.QUANTITIES:
        assert curve[name][-1] == pytest.approx(result["held_out_l2"][name], rel=1e-5)
    report = (tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    assert f"Held-out probe validation (`validation.json`): a second PINN trained on {count - round(count / 8)}" in report
    assert "| `u_z` | `eps_s` | `theta_s` |" in report  # the time-to-paper row (never, in 10 steps)
    capsys.readouterr()
    assert main(["run", "all", *out, "--validate"]) == 0
    assert "validate  up to date" in capsys.readouterr().out
    # the height split: another validation, every held-out probe on one interior row
    assert main(["run", "all", *out, "--validate", "height"]) == 0
    assert "one probe height held out" in capsys.readouterr().out
    result = json.loads((run_dir / "validation.json").read_text())
    held = np.array(result["split"]["held_out_indices"])
    z = probes["z"].values
    assert result["split"]["kind"] == "height" and np.all(z[held] == result["split"]["height_m"])
    assert z.min() < result["split"]["height_m"] < z.max() and held.size == 20   # one row of pipe_tiny
    assert f"(every probe at z = {result['split']['height_m']:.5g} m)" in (
        tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    # the pairs split: both mirror twins of every held-out probe held out
    assert main(["run", "all", *out, "--validate", "pairs"]) == 0
    assert "1/8 of the probes' mirror pairs held out" in capsys.readouterr().out
    result = json.loads((run_dir / "validation.json").read_text())
    held = np.array(result["split"]["held_out_indices"])
    x = probes["x"].values
    assert result["split"]["kind"] == "pairs" and result["split"]["pairs_held_out"] == round(count / 2 / 8)
    assert held.size == 2 * result["split"]["pairs_held_out"] and all(_twin(x, z, i) in held for i in held)
    assert "(a seeded eighth of the mirror pairs about x = 0, both probes of each)" in (
        tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    assert main(["run", "all", *out, "--probes", "random640", "--validate", "height"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the random640 probes have none" in err


def test_validation_never_reads_the_reference_fields(tmp_path, monkeypatch):
    """The held-out errors are bit-identical whatever the reference's fields hold (here
    scrambled): only its grid (the collocation points) reaches the optimiser; the
    fields feed only the monitor's record of full-field L2."""
    from pipeline import train_stage

    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=6, checkpoint_every=10, monitor_seconds=1e9, log_every=3))
    from _synthetic_fields import synthetic_reference

    results = []
    for scramble in (False, True):
        root = tmp_path / ("scrambled" if scramble else "plain")
        root.mkdir()
        reference = synthetic_reference()
        io.write_atomic(reference, root / "reference.nc")
        from pipeline.sample import sample_probes

        probes = sample_probes(reference, "heights8", seed=0)
        io.write_atomic(probes, root / "probes.nc")
        if scramble:
            rng = np.random.default_rng(5)
            for name in ("u_x", "u_z", "eps_s", "theta_s"):
                values = reference[name].values.copy()
                rng.shuffle(values.reshape(-1))
                reference[name] = (reference[name].dims, values, reference[name].attrs)
            io.write_atomic(reference, root / "reference.nc")
        result = validation.validate(train_stage.load_scene("pipe_tiny"), root / "reference.nc", root / "probes.nc",
                                     root, budget="test", device="cpu", seed=0, probes="heights8", progress=False)
        results.append(result["held_out_l2"])
    assert results[0] == results[1]


def test_recording_the_held_out_curve_leaves_the_training_bit_identical(tmp_path, monkeypatch):
    """The held-out points only feed the monitor: the trained weights with and without
    them are the same to the bit."""
    from _synthetic_fields import synthetic_reference
    from pipeline import train_stage
    from pipeline.sample import sample_probes

    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=6, checkpoint_every=10, monitor_seconds=0.0, log_every=3))
    reference = synthetic_reference()
    io.write_atomic(reference, tmp_path / "reference.nc")
    probes = sample_probes(reference, "heights8", seed=0)
    io.write_atomic(probes, tmp_path / "probes.nc")
    held = np.arange(0, probes.sizes[io.PROBE], 7)
    weights = []
    for name, held_out in (("without", None), ("with", validation.held_out_points(probes, held))):
        out = tmp_path / name
        train_stage.run_train("pipe_tiny", tmp_path / "reference.nc", tmp_path / "probes.nc", out, budget="test",
                              progress=False, held_out=held_out)
        state, _ = train_stage.read_checkpoint(out / train_stage.MODEL_FILE)
        weights.append(state["model"])
        monitored = state["history"]["monitor"]
        assert ("held_out_u_z" in monitored) == (held_out is not None)
    assert weights[0].keys() == weights[1].keys()
    assert all(torch_equal(weights[0][key], weights[1][key]) for key in weights[0])


def torch_equal(a, b) -> bool:
    import torch

    return bool(torch.equal(a, b))


def test_the_report_names_where_the_held_out_error_was_lowest():
    from pipeline.report import held_out_curve_lines

    # geometric means 0.4, 0.1, 0.2: lowest at the second monitor point, not the end
    curve = {"step": [0, 1000, 2000], "wall_s": [0.0, 30.0, 60.0],
             "u_x": [0.8, 0.1, 0.4], "u_z": [0.2, 0.1, 0.1], "eps_s": [0.4, 0.1, 0.2], "theta_s": [0.4, 0.1, 0.2]}
    (line, blank) = held_out_curve_lines(curve)
    assert "0.2 at the end (step 2000" in line and "lowest 0.1 at step 1000" in line and blank == ""
    assert held_out_curve_lines(None) == [] and held_out_curve_lines({"step": []}) == []


def test_a_sparsity_study_validates_every_case_and_then_has_nothing_to_do(tmp_path, monkeypatch, capsys):
    """``study sparsity --validate``: each strategy's run gets its held-out validation
    (the real validation training) beside its scores, without training its full model
    again; a second call trains nothing; a study with the height split stops before any
    training, naming the strategies that have no interior height to hold out."""

    fakes = FakeStages().install(monkeypatch)     # the full models; the validations are real
    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=10, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    results = tmp_path / "results"
    study = ["study", "sparsity", "--scene", "pipe_tiny", "--out", str(results), "--budget", "test", "--quiet"]
    assert main([*study, "--validate", "height"]) == 2
    err = capsys.readouterr().err
    assert "heights2, random640 have no interior probe height" in err and not (results / "pipe_tiny").exists()
    assert main(study) == 0                       # scored, not validated
    assert fakes.train_calls == 5 and not list((results / "pipe_tiny").glob("*/validation.json"))
    capsys.readouterr()
    assert main([*study, "--validate"]) == 0      # the validations only: no full training again
    assert fakes.train_calls == 5 and capsys.readouterr().out.count("validate  wrote") == 5
    for probes in ("heights8", "heights6", "heights4", "heights2", "random640"):
        result = json.loads((results / "pipe_tiny" / probes / "validation.json").read_text())
        assert result["probes"] == probes and result["split"]["kind"] == "points"
        assert all(np.isfinite(v) and v > 0 for v in result["held_out_l2"].values())
    assert main([*study, "--validate"]) == 0
    assert fakes.train_calls == 5 and "validate  running" not in capsys.readouterr().out


def test_the_fit_probes_of_a_split_train_with_the_budget_of_the_whole_layout(tmp_path, monkeypatch):
    """heights6 with one height held out fits five heights, but validates a heights6 run:
    its fit probes state the layout's six heights, and the budget they get is the one the
    full probe set gets (the recipe, not the sparse layouts' preset)."""
    from _synthetic_fields import synthetic_reference
    from pipeline import train_stage
    from pipeline.sample import sample_probes

    reference = synthetic_reference()
    io.write_atomic(reference, tmp_path / "reference.nc")
    io.write_atomic(sample_probes(reference, "heights6", seed=0), tmp_path / "probes.nc")
    seen = {}

    def run_train(scene, reference_path, fit_path, directory, **kwargs):
        seen["fit"] = fit_path
        raise StopIteration

    monkeypatch.setattr(train_stage, "run_train", run_train)
    with pytest.raises(StopIteration):
        validation.validate(train_stage.load_scene("pipe_tiny"), tmp_path / "reference.nc", tmp_path / "probes.nc",
                            tmp_path, budget="default", device="cpu", seed=0, probes="heights6", split="height")
    fit = io.open_dataset(seen["fit"])
    assert np.unique(fit["z"].values).size == 5 and train_stage.layout_heights(fit) == 6
    default = recipes.BUDGETS["default"]
    assert train_stage.budget_for(default, seen["fit"]).preset == recipes.RECIPE
    assert train_stage.budget_for(default, tmp_path / "probes.nc").preset == recipes.RECIPE
    io.write_atomic(sample_probes(reference, "heights4", seed=0), tmp_path / "probes4.nc")
    assert train_stage.budget_for(default, tmp_path / "probes4.nc").preset == recipes.SPARSE_RECIPE
