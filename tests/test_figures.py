"""The figure set and the report: every PNG of the paper's set is written from the
run's files, a missing training history gives a figure that says so, and the report
puts the run's scores beside the paper's SPEC section 5 figures, names the recipe and
reads each reconstruction's physics consistency."""

import json
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from _synthetic_fields import SCENE, FakeStages, perturbed, synthetic_reference
from pipeline import figures, report, stages
from pipeline.cli import main
from pipeline.sample import sample_probes
from pipeline.score import score

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    reference = synthetic_reference()
    reconstruction = perturbed(reference)
    probes = sample_probes(reference, "random640", seed=2)
    scores = score(reconstruction, reference)
    model = tmp_path_factory.mktemp("model") / "model.h5"
    with h5py.File(model, "w") as handle:
        group = handle.create_group("history")
        group["iteration"] = np.arange(50)
        group["wall_s"] = np.linspace(0, 5, 50)
        group["loss_total"] = np.geomspace(1, 1e-3, 50)
        group["w_data"] = np.linspace(0.7, 0.3, 50)
        group["l2_u_z"] = np.geomspace(0.5, 0.01, 50)
    return reference, reconstruction, probes, scores, model


def test_every_figure_is_a_png(tmp_path, run):
    reference, reconstruction, probes, scores, model = run
    names = figures.make_figures(reference=reference, reconstruction=reconstruction, probes=probes,
                                 scores=scores, model_path=model, out_dir=tmp_path, material=SCENE.material,
                                 title="test")
    assert names == [f"contours_{n}.png" for n in ("u_x", "u_z", "eps_s", "theta_s")] + [
        "profiles.png", "l2_full_field.png", "l2_heights.png", "training_history.png"]
    for name in names:
        data = (tmp_path / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name
    assert not list(tmp_path.glob(".*"))


def test_a_seed_zero_run_with_seeds_beside_it_draws_where_they_part(tmp_path, run):
    """With the seeds' per-cell disagreement (pipeline.score.seed_disagreement of three
    perturbed copies), make_figures adds seed_spread.png to the paper's set."""
    from pipeline.score import DISAGREEING, seed_disagreement

    reference, reconstruction, probes, scores, model = run
    fields = [{name: perturbed(reference, seed=seed)[name].values for name in DISAGREEING} for seed in (1, 2, 3)]
    apart, maps = seed_disagreement(fields)
    assert all(0.01 < value < 0.05 for value in apart.values())   # 2 % noise: about 0.02
    scores = {**scores, "seeds": {"seeds": [0, 1, 2], "disagreement": apart}}
    names = figures.make_figures(reference=reference, reconstruction=reconstruction, probes=probes,
                                 scores=scores, model_path=model, out_dir=tmp_path, material=SCENE.material,
                                 title="test", seed_maps=maps)
    assert names[-1] == "seed_spread.png"
    data = (tmp_path / "seed_spread.png").read_bytes()
    assert data.startswith(PNG) and len(data) > 10_000


def test_history_is_read_from_model_h5(run):
    history = figures.read_history(run[4])
    assert set(history) == {"iteration", "wall_s", "loss_total", "w_data", "l2_u_z"}
    np.testing.assert_allclose(history["w_data"][[0, -1]], [0.7, 0.3])


def test_a_missing_history_gives_a_figure_that_says_so(tmp_path):
    note = figures.history_figure(tmp_path / "model.h5", "test", tmp_path / "history.png")
    assert "no training history" in note
    assert (tmp_path / "history.png").read_bytes().startswith(PNG)
    with h5py.File(tmp_path / "empty.h5", "w") as handle:
        handle["weights"] = np.zeros(3)
    assert "no training history" in figures.history_figure(tmp_path / "empty.h5", "t", tmp_path / "h.png")


def test_the_report_sets_the_scores_beside_the_papers(tmp_path, monkeypatch, capsys):
    FakeStages().install(monkeypatch)
    out = tmp_path / "results"
    for probes in ("heights8", "random640"):
        assert stages.main(stages.argparse.Namespace(
            command="run", stage="all", scene="pipe_tiny", out=out, probes=probes, reference=None, var=[],
            budget="default", device="cpu", seed=0, noise=0.0)) == 0
    text = (out / "pipe_tiny" / "report.md").read_text()
    assert "## `heights8`" in text and "## `random640`" in text
    scores = json.loads((out / "pipe_tiny" / "heights8" / "scores.json").read_text())
    assert (f"| `u_z` | {scores['full_field']['u_z']:.2e} | {scores['baseline']['full_field']['u_z']:.2e} "
            f"| 1.10e-02 |") in text
    assert "| `theta_s` |" in text and "3.70e-02" in text and "2.40e-02" in text
    assert "6.9e-03 .. 4.5e-03" in text and "1.2e-01 .. 6.0e-02" in text
    for name, _ in report.FIGURE_CAPTIONS:
        if name == "seed_spread.png":   # one seed: nothing to part
            assert "seed_spread" not in text and not (out / "pipe_tiny" / "heights8" / "figures" / name).exists()
            continue
        assert f"(heights8/figures/{name})" in text
        assert (out / "pipe_tiny" / "heights8" / "figures" / name).is_file()
    assert "budget | `default` on cpu" in text and "logical cores" in text


def test_the_report_reads_each_reconstructions_physics_consistency_as_the_check_command_does(
        tmp_path, monkeypatch, capsys):
    """The report's table is ``pipeline check --residual`` of the reconstruction and of
    the reference. The fake reconstruction is the reference with 2 % noise in every cell,
    whose differences break the z-momentum balance that the smooth field nearly keeps."""
    FakeStages().install(monkeypatch)
    out = tmp_path / "results"
    assert stages.main(stages.argparse.Namespace(
        command="run", stage="all", scene="pipe_tiny", out=out, probes="heights8", reference=None, var=[],
        budget="default", device="cpu", seed=0, noise=0.0)) == 0
    text = (out / "pipe_tiny" / "report.md").read_text()
    capsys.readouterr()
    figures_of = {}
    for name, path in (("reconstruction", out / "pipe_tiny" / "heights8" / "reconstruction.nc"),
                       ("reference", out / "reference" / "pipe_tiny.nc")):
        assert main(["check", str(path), "--residual", "--scene", "pipe_tiny", "--json"]) == 0
        figures_of[name] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "Physics consistency on the reference grid" in text
    for equation in ("mass", "momentum_x", "momentum_z", "energy"):
        row = " | ".join(f"{figures_of[name][part][equation]:.3g}" for name in ("reconstruction", "reference")
                         for part in ("developed", "whole"))
        assert f"| {equation} | {row} |" in text
    developed = {name: figures_of[name]["developed"]["momentum_z"] for name in figures_of}
    assert developed["reconstruction"] > 2 * developed["reference"], developed


def test_the_report_says_why_a_field_has_no_consistency_figures(tmp_path):
    (tmp_path / "bad.nc").write_text("not a NetCDF file")
    note = report.consistency_figures(tmp_path / "bad.nc", SCENE)
    assert note.startswith("n/a (") and "bad.nc" in note
    lines = report.consistency_lines(note, report.consistency_figures(tmp_path / "missing.nc", SCENE))
    assert any(line.startswith("Reconstruction: n/a (") for line in lines)


def test_the_report_names_the_recipe_and_whether_it_took_the_walls(tmp_path):
    """The report's header says the PINN saw the wall conditions only where a run's recipe
    row says so: the row reads the preset that ``model.h5`` records."""
    def member(preset):
        path = tmp_path / f"{len(list(tmp_path.iterdir()))}.h5"
        with h5py.File(path, "w") as handle:
            if preset is not None:
                handle.attrs["settings_json"] = json.dumps({"preset": preset})
        return SimpleNamespace(model_path=path)

    walls = report.recipe_row(member({"name": "fast+lbfgs64+soap+walls", "walls": True}))
    assert walls.startswith("`fast+lbfgs64+soap+walls`") and "the scene's wall conditions" in walls
    assert "no boundary conditions" in report.recipe_row(member({"name": "fast+lbfgs64+soap"}))
    assert report.recipe_row(member(None)).startswith("n/a")
    assert report.recipe_row(SimpleNamespace(model_path=tmp_path / "absent.h5")).startswith("n/a")


def test_history_in_the_training_stages_checkpoint_layout(tmp_path):
    train_stage = pytest.importorskip("pipeline.train_stage")
    state = {"step": 20, "history": {
        "log": {"step": [10, 20], "wall_s": [0.5, 1.0], "w_data": [0.7, 0.6], "loss": [2.0, 1.0],
                "loss_mass": [0.1, 0.05]},
        "monitor": {"step": [0, 20], "wall_s": [0.0, 1.1], "l2_u_z": [0.9, 0.4]},
        "events": {"step": [], "reason": []}}}
    path = train_stage.write_checkpoint(state, tmp_path / "model.h5", {"test": 1})
    history = figures.read_history(path)
    np.testing.assert_array_equal(history["iteration"], [10, 20])
    np.testing.assert_array_equal(history["l2_u_z"], [0.9, 0.4])
    np.testing.assert_array_equal(history["monitor_wall_s"], [0.0, 1.1])
    assert figures.history_figure(path, "t", tmp_path / "h.png") == "ok"
