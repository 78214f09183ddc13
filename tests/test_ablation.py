"""The ablation's verdict reads the held-out probe errors only, never the full-field L2."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from cfd.scene import load_scene
from experiments import ablation


def row(method, heldout, l2):
    return {"method": method, "iterations": 10, "wall_s": 1.0, "l2_u_z": l2, "l2_eps_s": l2, "l2_theta_s": l2,
            "heldout_u_x": heldout, "heldout_u_z": heldout, "heldout_eps_s": heldout, "heldout_theta_s": heldout,
            "heldout_geomean": heldout, "final_loss_physics": 1e-4, "final_loss_data": 1e-4}


def test_verdict_follows_the_held_out_errors_against_the_full_field(tmp_path):
    rows = [row("fast", 0.10, 0.05),
            row("fast+a", 0.12, 0.01),    # far better full field, worse held out: hurts
            row("fast+b", 0.08, 0.20),    # worse full field, better held out: helps
            row("fast+c", 0.105, 0.05)]   # within the 10 % margin
    ablation.verdicts(rows)
    assert [r["verdict"] for r in rows] == ["baseline", "hurts (+20 %)", "helps (-20 %)", "no clear change (+5 %)"]
    csv_path, md_path = ablation.write_tables(rows, tmp_path, "toy", "python -m experiments.ablation", 10,
                                              "heights8", 0)
    with open(csv_path) as stream:
        read = list(csv.DictReader(stream))
    assert [r["method"] for r in read] == ["fast", "fast+a", "fast+b", "fast+c"]
    assert list(read[0])[:6] == ["method", "iterations", "wall_s", "l2_u_z", "l2_eps_s", "l2_theta_s"]
    assert "decided by `heldout_geomean` only" in md_path.read_text()


def test_the_table_says_how_much_of_the_probes_its_validation_held_out(tmp_path):
    """One height of heights4 held out is a quarter of the probes, not the eighth of heights8."""
    rows = [{**row("fast", 0.1, 0.1), "_split": (240, 80)}, {**row("fast+a", 0.1, 0.1), "_split": (240, 80)}]
    ablation.verdicts(rows)
    _, md_path = ablation.write_tables(rows, tmp_path, "toy", "c", 10, "heights4", 0)
    assert "a model trained on 3/4 of the probes, scored on the other 1/4;" in md_path.read_text()
    rows = [{**row("fast", 0.1, 0.1), "_split": (560, 80)}]
    _, md_path = ablation.write_tables(rows, tmp_path, "toy", "c", 10, "heights8", 0)
    assert "a model trained on 7/8 of the probes, scored on the other 1/8;" in md_path.read_text()
    with open(md_path.with_suffix(".csv")) as stream:
        assert "_split" not in next(csv.reader(stream))


def test_a_noisy_ablation_is_judged_with_the_probe_noise_taken_out(tmp_path):
    """At 5 % noise the raw held-out errors of a model 1 % and one 2 % off the truth are
    0.051 and 0.054: inside the margin raw, twofold apart with the noise taken out."""
    noise = 0.05
    rows = []
    for method, raw in (("fast", 0.054), ("fast+a", 0.051), ("fast+b", 0.0499)):
        rows.append({**row(method, raw, 0.05), "heldout_above_noise": ablation.validation.geometric_mean(
            ablation.validation.above_noise({q: raw for q in ablation.validation.QUANTITIES}, noise))})
    ablation.verdicts(rows)
    assert rows[1]["verdict"].startswith("helps (-5")
    assert rows[2]["verdict"] == "below the probe noise (raw -8 %)"
    assert "heldout_noise_z" not in rows[1]   # no held-out predictions: nothing to pair
    _, md_path = ablation.write_tables(rows, tmp_path, "toy", "python -m experiments.ablation", 10, "heights8", 0,
                                       "noise", noise)
    assert "decided by `heldout_above_noise` only" in md_path.read_text()
    text = ablation.summarise(tmp_path, "toy", tmp_path / "ablation_pipe.md").read_text()
    assert "| fast+a |" in text and "helps (-5" in text and "below the probe noise (raw -8 %)" in text
    # noise-free rows have no such figure and keep the raw verdict
    clean = [row("fast", 0.054, 0.05), row("fast+a", 0.051, 0.05)]
    ablation.verdicts(clean)
    assert clean[1]["verdict"] == "no clear change (-6 %)"


def test_a_noisy_verdict_stands_only_where_the_probes_resolve_the_change(tmp_path):
    """Both rows read 'helps' by the figure with the noise taken out; only the one whose
    held-out change exceeds two standard errors of the probe noise keeps it."""
    rng = np.random.default_rng(1)
    n, noise = 80, 0.05
    truth = 0.2 + np.abs(np.sin(np.linspace(0.0, 7.0, n)))
    measured = truth * (1.0 + noise * rng.standard_normal(n))
    quantities = ablation.validation.QUANTITIES

    def noisy_row(method, off):
        predicted = truth * (1.0 + off * rng.standard_normal(n))
        raw = ablation.validation.relative_rms(predicted, measured)
        out = row(method, raw, 0.05)
        out["heldout_above_noise"] = ablation.validation.geometric_mean(
            ablation.validation.above_noise({q: raw for q in quantities}, noise))
        out["_held_out"] = {"indices": np.arange(n), "noise": noise, "predicted": {q: predicted for q in quantities},
                            "measured": {q: measured for q in quantities}}
        return out

    rows = [noisy_row("fast", 0.06), noisy_row("fast+a", 0.01), noisy_row("fast+b", 0.055)]
    base_estimate = rows[0]["heldout_above_noise"]
    rows[2]["heldout_above_noise"] = 0.85 * base_estimate   # 'helps' by the figure, as a scatter would make it
    ablation.verdicts(rows)
    z_a = ablation.noise_z(rows[0], rows[1])
    z_b = ablation.noise_z(rows[0], rows[2])
    assert all(value < -ablation.NOISE_Z for value in z_a.values())
    assert all(abs(value) < ablation.NOISE_Z for value in z_b.values())
    assert rows[1]["verdict"].startswith("helps (below the probe noise, raw")   # better than the noise shows
    assert rows[2]["verdict"] == "not resolved by the noisy probes (-15 %)"
    csv_path, md_path = ablation.write_tables(rows, tmp_path, "toy", "python -m experiments.ablation", 10,
                                              "heights8", 0, "noise", noise)
    table = ablation.read_table(csv_path)
    assert table["fast+a"]["heldout_noise_z"] == ablation.z_text(z_a)
    assert "| heldout_noise_z |" in md_path.read_text()
    text = ablation.summarise(tmp_path, "toy", tmp_path / "ablation_pipe.md").read_text()
    assert "not resolved by the noisy probes (-15 %; z u_x" in text.split("| fast+b |")[1].splitlines()[0]
    # two splits, each short of 2 standard errors, resolve the change together
    assert ablation.combined_z(["u_x -1.5 / u_z +0.5", "u_x -1.5 / u_z -0.5"]) == pytest.approx(
        {"u_x": -3.0 / 2 ** 0.5, "u_z": 0.0})
    assert ablation.combined_z(["u_x -1.5", None]) is None
    # a noise-free table has no noise columns
    clean_csv, _ = ablation.write_tables([row("fast", 0.1, 0.1)], tmp_path, "clean", "c", 10, "heights8", 0)
    assert "heldout_noise_z" not in clean_csv.read_text()


def test_the_summary_judges_each_row_over_the_splits_that_measured_it(tmp_path):
    """Split 1 is harder for every row; a row run on split 0 alone is compared with the
    baseline's split 0, not with the baseline's mean over both."""
    for seed, rows in ((0, [row("fast", 0.10, 0.05), row("fast+a", 0.05, 0.05), row("fast+b", 0.10, 0.01)]),
                       (1, [row("fast", 0.40, 0.05), row("fast+a", 0.20, 0.05)])):
        ablation.verdicts(rows)
        ablation.write_tables(rows, tmp_path, "toy", "python -m experiments.ablation", 10, "heights8", seed)
    values = {0: [row("fast", 0.30, 0.05), row("fast+lr1e-2", 0.15, 0.05), row("fast+lr3e-2", 0.10, 0.05)],
              1: [row("fast", 0.30, 0.05), row("fast+lr3e-2", 0.36, 0.05)]}
    for seed, rows in values.items():
        ablation.verdicts(rows)
        ablation.write_tables(rows, tmp_path, "toy", "python -m experiments.ablation", 10, "heights8", seed, "values")
    text = ablation.summarise(tmp_path, "toy", tmp_path / "ablation_pipe.md").read_text()
    values_part, methods_part = text.split("## The methods")
    assert "| fast+lr1e-2 |" in values_part and "helps (-50 %)" in values_part
    # -67 % on one split, +20 % on the other: better over both, but not read as a help
    assert "| 0.1 | 0.36 | 0.19 | mixed (-37 %) |" in values_part
    lines = {line.split(" | ")[0].lstrip("| "): line for line in methods_part.splitlines()
             if line.startswith("| fast")}
    assert lines["fast"].endswith("| 0.1 | 0.4 | 0.2 | baseline |")
    assert lines["fast+a"].endswith("| 0.05 | 0.2 | 0.1 | helps (-50 %) |")
    # better full field, same held-out error on its one split: no change, whatever the mean over both says
    assert lines["fast+b"].endswith("| 0.1 | not run | 0.1 | no clear change (+0 %) |")


def test_rows_are_the_base_then_the_base_with_each_method():
    from experiments.ablation import variant_list

    assert variant_list("", "soap,rad", ["soap+lbfgs64"]) == [(), ("soap",), ("rad",), ("soap", "lbfgs64")]
    assert variant_list("lbfgs64", "lr3e-2,soap", []) == [("lbfgs64",), ("lbfgs64", "lr3e-2"), ("lbfgs64", "soap")]


def test_the_summary_keeps_each_scene_its_own_tables(tmp_path):
    """Scene `toy` and scene `toy_big` (whose name extends it): the big one's table is not
    a label of toy's, and each scene gets its own part."""
    for scene, held in (("toy", 0.1), ("toy_big", 0.2)):
        rows = [row("fast", held, 0.05), row("fast+a", held / 2, 0.05)]
        ablation.verdicts(rows)
        ablation.write_tables(rows, tmp_path, scene, "python -m experiments.ablation", 10, "heights8", 0)
    assert set(ablation.split_tables(tmp_path, "toy")) == {"", "big"}   # read alone, ambiguous
    assert set(ablation.split_tables(tmp_path, "toy", ("toy", "toy_big"))) == {""}
    text = ablation.summarise(tmp_path, ("toy", "toy_big"), tmp_path / "ablation_pipe.md").read_text()
    assert text.index("## `toy`: The methods") < text.index("## `toy_big`: The methods")
    assert text.count("helps (-50 %)") == 2


def test_the_data_weight_variants_end_the_sigmoid_lower_by_hand():
    """wmin0.1: w_data = 0.1 + 0.6 / (1 + e^(10 (k/K - 0.5))): 0.7 - 0.6 / (1 + e^5) = 0.6960
    at the start, 0.4 halfway, 0.1 + 0.6 / (1 + e^5) = 0.1040 at the end; the rest of
    the recipe as it was."""
    from pinn.recipes import variant_preset

    base = variant_preset("fast", ("lbfgs64", "soap"))
    low = variant_preset("fast", ("lbfgs64", "soap", "wmin0.1"), ablation.SETTING_VARIANTS)
    assert [round(low.weight.data_weight(k, 100), 4) for k in (0, 50, 100)] == [0.6960, 0.4, 0.1040]
    assert round(base.weight.data_weight(100, 100), 4) == 0.3027  # 0.3 + 0.4 / (1 + e^5)
    assert dataclasses.replace(low, name=base.name, weight=base.weight) == base


def test_a_noisy_ablation_row_samples_noisy_probes_in_its_own_tree(tmp_path, monkeypatch):
    """--noise reaches the row's probes (a user's held-out probes are noisy too) and the
    row's directory, so a noise-free row of the same method is another run."""
    calls = {}

    def sample(case, seed=0, noise=0.0):
        calls["sample"] = (case.run_dir, seed, noise)
        raise StopIteration

    monkeypatch.setattr(ablation.stages, "stage_sample", sample)
    scene = load_scene("pipe_tiny")
    with pytest.raises(StopIteration):
        ablation.run_row(scene, tmp_path, ("soap",), 10, "heights8", 1, noise=0.05)
    run_dir, seed, noise = calls["sample"]
    assert (seed, noise) == (1, 0.05)
    assert run_dir.relative_to(tmp_path).parts[:2] == ("runs", "fast+soap_iterations10_noise0.05_seed1")


def test_rows_of_one_method_at_two_lengths_have_their_own_directories():
    """Two ablations of the same methods at different --iterations in one --out must not
    retrain each other's row in place; the default length keeps the plain name."""
    from pinn.recipes import BUDGETS

    default = BUDGETS["default"].iterations
    assert ablation.row_name("fast+soap", default, 0, 0.0) == "fast+soap"
    other = default + 8000
    assert ablation.row_name("fast+soap", other, 2, 0.0) == f"fast+soap_iterations{other}_seed2"
    assert ablation.row_name("fast+soap", other, 0, 0.0) != ablation.row_name("fast+soap", default, 0, 0.0)


def test_a_held_out_only_row_trains_no_full_probe_model(tmp_path, monkeypatch):
    """--held-out-only: the row's validation model alone; the table leaves the full-field
    and final-loss columns empty instead of filling them from a model that was not made."""
    import json

    ran = []
    monkeypatch.setattr(ablation.stages, "stage_sample", lambda case, seed=0, noise=0.0: ran.append("sample"))
    for stage in ("stage_train", "stage_score"):
        monkeypatch.setattr(ablation.stages, stage, lambda *a, stage=stage, **k: ran.append(stage))

    def validate(case, budget, seed, progress, split):
        ran.append("validate")
        case.validation_path.parent.mkdir(parents=True, exist_ok=True)
        case.validation_path.write_text(json.dumps({
            "iterations": 10, "wall_s": 3.5, "split": {"fit": 240, "held_out": 80},
            "held_out_l2": {"u_x": 0.2, "u_z": 0.1, "eps_s": 0.1, "theta_s": 0.4}}))

    monkeypatch.setattr(ablation.stages, "stage_validate", validate)
    result = ablation.run_row(load_scene("pipe_tiny"), tmp_path, ("soap",), 10, "heights4", 2, split="height",
                              held_out_only=True)
    assert ran == ["sample", "validate"]
    assert result["wall_s"] == 3.5 and result["l2_u_z"] is None and result["final_loss_physics"] is None
    assert result["heldout_geomean"] == pytest.approx((0.2 * 0.1 * 0.1 * 0.4) ** 0.25)
    ablation.verdicts([result])
    _, md_path = ablation.write_tables([result], tmp_path, "toy", "c", 10, "heights4", 2, held_out_only=True)
    text = md_path.read_text()
    assert "`--held-out-only`: no full-probe model was trained" in text
    assert "| fast+soap | 10 | 3.5 | n/a | n/a | n/a |" in text


def test_the_tables_state_the_trainings_torch_threads(monkeypatch):
    monkeypatch.setenv("GRANULAR_PINN_THREADS", "1")
    assert ablation._torch_threads() == "one torch thread"
    monkeypatch.setenv("GRANULAR_PINN_THREADS", "2")
    assert ablation._torch_threads() == "2 torch threads ($GRANULAR_PINN_THREADS)"
