"""`pipeline run all` and the stages: a stage runs when its output is missing or was
made from other inputs or settings, and is skipped otherwise; a second call does
nothing and says so at once; an interrupted call picks up where it stopped; an
external reference on another grid runs end to end. The CFD and training stages are
fakes here (tests/_synthetic_fields.py), the rest is the real pipeline."""

import json
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from _synthetic_fields import FakeStages, keep_only_what_git_keeps_of_noisy_runs, mfix_style, synthetic_reference
from cfd.scene import load_scene
from pinn import recipes
from pinn.recipes import BUDGETS
from pipeline import figures, io, stages
from pipeline.cli import main
from pipeline.report import code_commit, code_state

TINY = ["--scene", "pipe_tiny"]
#: The budget `run all` trains: its steps and guard, as the study's messages name them.
DEFAULT = BUDGETS["default"]


@pytest.fixture
def fakes(monkeypatch):
    return FakeStages().install(monkeypatch)


@pytest.fixture
def fast_figures(monkeypatch):
    """Figures as empty PNG files: the figure code has its own tests."""
    def make(*, out_dir, **_):
        out_dir.mkdir(parents=True, exist_ok=True)
        names = ["contours_u_z.png", "profiles.png"]
        for name in names:
            (out_dir / name).write_bytes(b"\x89PNG\r\n\x1a\n")
        return names
    monkeypatch.setattr(figures, "make_figures", make)


def _run(argv, capsys):
    code = main(argv)
    return code, capsys.readouterr().out


def _mtimes(root):
    return {str(p): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_run_all_then_a_second_call_does_nothing(tmp_path, fakes, capsys):
    out = ["--out", str(tmp_path / "results")]
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert code == 0, text
    run_dir = tmp_path / "results" / "pipe_tiny" / "heights8"
    for name in ("probes.nc", "reconstruction.nc", "model.h5", "scores.json", "run.json"):
        assert (run_dir / name).is_file(), name
    for name in figures.CONTOURED:
        assert (run_dir / "figures" / f"contours_{name}.png").is_file()
    assert (tmp_path / "results" / "reference" / "pipe_tiny.nc").is_file()
    assert (tmp_path / "results" / "pipe_tiny" / "report.md").is_file()
    scores = json.loads((run_dir / "scores.json").read_text())
    assert set(scores) >= {"full_field", "heights", "wall_s", "iterations", "time_to_paper_s"}
    assert (fakes.cfd_calls, fakes.train_calls) == (1, 1)

    before = _mtimes(tmp_path)
    checks = fakes.checks
    started = time.perf_counter()
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert code == 0
    assert time.perf_counter() - started < 2.0
    assert "everything is up to date" in text and "nothing to do" in text
    # ... and still shows the headline scores beside the paper's, and where the report is
    u_z = f"{scores['full_field']['u_z']:.2e}"
    assert any(line.split()[:3] == ["u_z", u_z, "1.1e-02"] for line in text.splitlines()), text
    assert f"report: {tmp_path / 'results' / 'pipe_tiny' / 'report.md'}" in text
    assert (fakes.cfd_calls, fakes.train_calls) == (1, 1)
    assert _mtimes(tmp_path) == before
    # their answers were remembered: no FiPy or torch import is needed to say so again
    assert fakes.checks == checks


def test_changed_settings_rerun_what_depends_on_them(tmp_path, fakes, fast_figures, capsys):
    out = ["--out", str(tmp_path / "results")]
    assert main(["run", "all", *TINY, *out, "--probes", "random640", "--seed", "1"]) == 0
    first = io.read_probes(tmp_path / "results" / "pipe_tiny" / "random640_seed1" / "probes.nc")
    capsys.readouterr()
    # another seed is another run, beside the first (results/<case>/<probes>_seed2/)
    code, text = _run(["run", "all", *TINY, *out, "--probes", "random640", "--seed", "2"], capsys)
    assert code == 0
    assert "cfd       up to date" in text and "sample    wrote" in text and "score     wrote" in text
    assert (fakes.cfd_calls, fakes.train_calls) == (1, 2)
    second = io.read_probes(tmp_path / "results" / "pipe_tiny" / "random640_seed2" / "probes.nc")
    assert second.attrs["seed"] == 2 and not np.array_equal(first.z.values, second.z.values)
    assert io.read_probes(tmp_path / "results" / "pipe_tiny" / "random640_seed1" / "probes.nc").attrs["seed"] == 1
    code, text = _run(["run", "all", *TINY, *out, "--probes", "random640", "--seed", "2",
                       "--budget", "quick"], capsys)
    assert "sample    up to date" in text and "train     running" in text
    assert fakes.train_calls == 3


def test_the_seed_reaches_the_training_of_fixed_probes(tmp_path, fakes, fast_figures, capsys):
    """heights8 probes are the same for every seed; the network's seed is not: another
    seed is another training (issue 7's seeds were all the seed-0 network before)."""
    out = ["--out", str(tmp_path / "results")]
    assert main(["run", "all", *TINY, *out]) == 0
    assert main(["run", "all", *TINY, *out, "--seed", "1"]) == 0
    assert fakes.train_seeds == [0, 1]
    capsys.readouterr()
    code, text = _run(["run", "all", *TINY, *out, "--seed", "1"], capsys)
    assert code == 0 and "train     up to date" in text and fakes.train_seeds == [0, 1]


def test_seed_zero_scores_carry_the_other_seeds_spread_and_the_report_shows_it(tmp_path, fakes, fast_figures,
                                                                              capsys):
    """scores.json of seed 0 gains the median, min and max over the seeds beside it
    once they are scored again; a noisy run is a section of its own beside the paper's
    noise-free figures; another seed's run never carries a spread."""
    out = ["--out", str(tmp_path / "results")]
    for seed in (1, 2, 0):
        assert main(["run", "all", *TINY, *out, "--seed", str(seed)]) == 0
    assert main(["run", "all", *TINY, *out, "--noise", "0.05"]) == 0
    run = tmp_path / "results" / "pipe_tiny"
    members = {seed: json.loads((run / name / "scores.json").read_text())
               for seed, name in ((0, "heights8"), (1, "heights8_seed1"), (2, "heights8_seed2"))}
    assert "seeds" not in members[1] and "seeds" not in members[2]
    spread = members[0]["seeds"]
    assert spread["seeds"] == [0, 1, 2]
    values = sorted(members[seed]["full_field"]["u_z"] for seed in (0, 1, 2))
    assert spread["full_field"]["u_z"] == {"median": values[1], "min": values[0], "max": values[2]}
    assert "seeds" not in json.loads((run / "heights8_noise0.05" / "scores.json").read_text())
    report = (run / "report.md").read_text()
    assert "median of 3 seeds [min, max]" in report
    assert "## `heights8`, probe noise 0.05" in report and "paper: its noise-free heights8 case" in report
    capsys.readouterr()
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert code == 0 and "nothing to do" in text


def test_seed_zero_scores_how_far_apart_the_seeds_reconstructions_lie(tmp_path, fakes, monkeypatch, capsys):
    """Seeds whose u_z is 1.1 and 0.9 times seed 0's (the fake trainings are otherwise
    the same field): seed 0's scores record a u_z disagreement of 0.1 (the standard
    deviation over the three is 0.1 of their mean in every cell) and none elsewhere, its
    figures get the per-cell maps, and the report says it; a changed reconstruction of
    another seed scores seed 0 again."""
    drawn = {}

    def make(*, out_dir, seed_maps=None, **_):
        drawn["maps"] = seed_maps
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "profiles.png").write_bytes(b"\x89PNG\r\n\x1a\n")
        return ["profiles.png"]

    monkeypatch.setattr(figures, "make_figures", make)
    out = ["--out", str(tmp_path / "results")]
    for seed in (0, 1, 2):
        assert main(["run", "all", *TINY, *out, "--seed", str(seed)]) == 0
    run = tmp_path / "results" / "pipe_tiny"
    apart = json.loads((run / "heights8" / "scores.json").read_text())["seeds"]["disagreement"]
    assert max(apart.values()) < 1e-12 and drawn["maps"] is not None    # three equal fields
    for name, factor in (("heights8_seed1", 1.1), ("heights8_seed2", 0.9)):
        path = run / name / "reconstruction.nc"
        field = io.read_field(path).load()
        field["u_z"] = field["u_z"] * factor
        io.write_atomic(field, path)
    assert main(["run", "all", *TINY, *out]) == 0
    apart = json.loads((run / "heights8" / "scores.json").read_text())["seeds"]["disagreement"]
    assert apart["u_z"] == pytest.approx(0.1, rel=1e-9)
    assert all(value < 1e-12 for name, value in apart.items() if name != "u_z")
    assert float(np.sqrt(np.mean(drawn["maps"]["u_z"] ** 2))) == pytest.approx(0.1, rel=1e-9)
    assert "How far apart the seeds' reconstructions lie" in (run / "report.md").read_text()
    assert "disagreement" not in json.loads((run / "heights8_seed1" / "scores.json").read_text()).get("seeds", {})


def test_a_seed_run_after_seed_zero_brings_the_recorded_spread_up_to_date(tmp_path, fakes, fast_figures,
                                                                          capsys):
    """Seeds run after (or beside) seed 0: each new score of seed N rescores seed 0, so
    its spread and the report never show an earlier training of another seed."""
    out = ["--out", str(tmp_path / "results")]
    run = tmp_path / "results" / "pipe_tiny"
    for seed in (0, 1):
        assert main(["run", "all", *TINY, *out, "--seed", str(seed)]) == 0
    assert json.loads((run / "heights8" / "scores.json").read_text())["seeds"]["seeds"] == [0, 1]
    assert main(["run", "all", *TINY, *out, "--seed", "2"]) == 0
    members = [json.loads((run / name / "scores.json").read_text())
               for name in ("heights8", "heights8_seed1", "heights8_seed2")]
    values = sorted(member["full_field"]["u_z"] for member in members)
    assert members[0]["seeds"]["seeds"] == [0, 1, 2]
    assert members[0]["seeds"]["full_field"]["u_z"] == {"median": values[1], "min": values[0], "max": values[2]}
    capsys.readouterr()
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert code == 0 and "nothing to do" in text
    assert stages.seed_parent(stages.Case(load_scene("pipe_tiny"), Path("r"), "heights8", variant="_noise0.05_seed2")
                              ).variant == "_noise0.05"
    assert stages.seed_parent(stages.Case(load_scene("pipe_tiny"), Path("r"), "heights8", variant="_noise0.05")) is None


def test_a_seed_spread_counts_a_seed_that_never_reached_the_paper_as_later_than_any():
    from pipeline.score import seed_spread

    members = {seed: {"full_field": {"u_z": value}, "time_to_paper_s": {"u_z": reached, "eps_s": None}}
               for seed, value, reached in ((0, 0.03, None), (1, 0.01, 120.0), (2, 0.02, 300.0))}
    spread = seed_spread(members)
    assert spread["full_field"]["u_z"] == {"median": 0.02, "min": 0.01, "max": 0.03}
    assert spread["time_to_paper_s"]["u_z"] == {"seeds_reached": 2, "median_s": 300.0}
    assert spread["time_to_paper_s"]["eps_s"] == {"seeds_reached": 0, "median_s": None}
    members[1]["time_to_paper_s"]["u_z"] = None
    assert spread and seed_spread(members)["time_to_paper_s"]["u_z"] == {"seeds_reached": 1, "median_s": None}


def test_an_interrupted_run_picks_up_where_it_stopped(tmp_path, fakes, fast_figures, capsys):
    out = ["--out", str(tmp_path / "results")]
    fakes.interrupt_training = True
    assert main(["run", "all", *TINY, *out]) == 130
    run_dir = tmp_path / "results" / "pipe_tiny" / "heights8"
    assert (run_dir / "probes.nc").is_file() and not (run_dir / "reconstruction.nc").exists()
    capsys.readouterr()
    fakes.interrupt_training = False
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert code == 0
    assert "cfd       up to date" in text and "sample    up to date" in text
    assert "train     running" in text and "report    wrote" in text
    assert fakes.cfd_calls == 1


def test_a_removed_output_is_remade_and_nothing_upstream(tmp_path, fakes, fast_figures, capsys):
    out = ["--out", str(tmp_path / "results")]
    assert main(["run", "all", *TINY, *out]) == 0
    (tmp_path / "results" / "pipe_tiny" / "heights8" / "scores.json").unlink()
    capsys.readouterr()
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert "train     up to date" in text and "score     wrote" in text
    # the score is a pure function of its inputs: the same bytes, so the figures stand
    assert "figures   up to date" in text
    assert fakes.train_calls == 1


def test_a_changed_reference_invalidates_everything_after_it(tmp_path, fakes, fast_figures, capsys):
    out = ["--out", str(tmp_path / "results")]
    assert main(["run", "all", *TINY, *out]) == 0
    reference_path = tmp_path / "results" / "reference" / "pipe_tiny.nc"
    changed = io.read_field(reference_path)
    changed["u_z"] = changed["u_z"] * 1.01
    io.write_atomic(changed, reference_path)
    capsys.readouterr()
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert "cfd       up to date" in text and "sample    wrote" in text and "train     running" in text


def test_run_all_with_an_mfix_style_reference_on_another_grid(tmp_path, fakes, capsys):
    mfix, truth = mfix_style(synthetic_reference())
    io.write_atomic(mfix, tmp_path / "mfix_export.nc")
    out = ["--out", str(tmp_path / "results")]
    code, text = _run(["run", "all", *TINY, "--reference", str(tmp_path / "mfix_export.nc"), *out], capsys)
    assert code == 0, text
    case_dir = tmp_path / "results" / "mfix_export"
    reference = io.read_field(case_dir / "reference.nc")
    assert (reference.sizes["x"], reference.sizes["z"]) == (16, 100)
    np.testing.assert_allclose(reference.eps_s.values, truth.eps_s.values, rtol=1e-12)
    reconstruction = io.read_field(case_dir / "heights8" / "reconstruction.nc")
    assert reconstruction.sizes == reference.sizes
    probes = io.read_probes(case_dir / "heights8" / "probes.nc")
    assert probes.sizes["probe"] == 8 * 16
    assert set(np.round(probes.z.values, 12)) <= set(np.round(reference.z.values, 12))
    assert json.loads((case_dir / "heights8" / "scores.json").read_text())["full_field"]["u_z"] > 0
    assert "u_z" in (case_dir / "report.md").read_text()
    assert fakes.cfd_calls == 0
    assert not (tmp_path / "results" / "pipe_tiny").exists()
    assert not (tmp_path / "results" / "reference").exists()
    code, text = _run(["run", "all", *TINY, "--reference", str(tmp_path / "mfix_export.nc"), *out], capsys)
    assert "nothing to do" in text


def test_an_external_reference_too_short_for_the_probes_writes_nothing(tmp_path, fakes, capsys):
    short = synthetic_reference(z=(np.arange(50) + 0.5) * 0.01)
    io.write_atomic(short[list(io.PRIMARY)], tmp_path / "short.nc")
    assert main(["run", "all", *TINY, "--reference", str(tmp_path / "short.nc"),
                 "--out", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "short.nc: height z = 0.63375 m lies outside the domain" in err
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("stage, missing", [
    ("sample", "reference/pipe_tiny.nc: not found; run `pipeline run cfd`"),
    ("score", "reconstruction.nc: not found; run `pipeline run train`"),
    ("report", "scores.json: not found; run `pipeline run score`"),
    ("train", "reference/pipe_tiny.nc: not found; run `pipeline run cfd`"),
])
def test_single_stages_name_what_is_missing(stage, missing, tmp_path, fakes, capsys):
    if stage == "score":
        fakes.run_cfd(load_scene("pipe_tiny"), tmp_path / "results", False, False)
    assert main(["run", stage, *TINY, "--out", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and missing in err


def test_single_stages_in_order(tmp_path, fakes, fast_figures, capsys):
    out = [*TINY, "--out", str(tmp_path / "results")]
    assert main(["run", "cfd", *out]) == 0
    assert main(["run", "sample", *out, "--probes", "heights4"]) == 0
    assert main(["run", "train", *out, "--probes", "heights4"]) == 0
    assert main(["run", "score", *out, "--probes", "heights4"]) == 0
    assert main(["run", "report", *out, "--probes", "heights4"]) == 0
    report = (tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    assert "## `heights4`" in report and "heights4/figures/contours_u_z.png" in report
    capsys.readouterr()
    assert main(["run", "sample", *out, "--probes", "heights4"]) == 0
    assert "sample    up to date" in capsys.readouterr().out


def test_case_paths_follow_spec_7():
    case = stages.Case(load_scene("pipe"), stages.Path("results"))
    assert str(case.reference_path) == "results/reference/pipe.nc"
    assert str(case.probes_path) == "results/pipe/heights8/probes.nc"
    assert str(case.model_path) == "results/pipe/heights8/model.h5"
    assert str(case.report_path) == "results/pipe/report.md"
    external = stages.Case(load_scene("pipe"), stages.Path("results"), "random640", stages.Path("/data/run7.nc"))
    assert str(external.reference_path) == "results/run7/reference.nc"
    assert str(external.scores_path) == "results/run7/random640/scores.json"


def test_study_sparsity_runs_every_strategy_and_tabulates(tmp_path, fakes, fast_figures, capsys):
    out = ["--out", str(tmp_path / "results")]
    assert main(["study", "sparsity", *TINY, *out]) == 0
    studies = tmp_path / "results" / "studies"
    csv = (studies / "sparsity_pipe_tiny.csv").read_text().splitlines()
    assert len(csv) == 1 + 2 * 5 and csv[0].startswith("strategy,points,noise,seed,region,u_x,u_z")
    assert (studies / "sparsity_pipe_tiny.png").read_bytes().startswith(b"\x89PNG")
    table = (studies / "sparsity_pipe_tiny.md").read_text()
    assert "`random640` (640 points)" in table
    # the table names the code that made it, never a path of this machine
    assert f"(code {code_commit()})" in table and str(tmp_path) not in table
    assert fakes.train_calls == 5 and fakes.cfd_calls == 1
    text = (tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    assert "## `heights2`" in text and "## `random640`" in text


def test_a_study_log_shows_each_case_its_training_progress_and_the_time_left(tmp_path, fakes, fast_figures,
                                                                           capsys):
    """Under nohup a study of many hours shows in its log which case runs, each
    training's own progress (unless --quiet) and the wall time left; a case already up
    to date counts for nothing in that pace."""
    out = ["--out", str(tmp_path / "results")]
    assert main(["study", "sparsity", *TINY, *out]) == 0
    printed = capsys.readouterr().out
    assert "study     ---          heights8 (case 1 of 5)" in printed
    assert "study     ---          random640 (case 5 of 5)" in printed
    paces = [line for line in printed.splitlines() if line.startswith("study     pace")]
    assert len(paces) == 5 and paces[0].startswith("study     pace         1 of 5 cases to run done in 0:")
    assert "ETA " in paces[0] and paces[-1].endswith(", none left")
    assert fakes.train_progress == [True] * 5
    assert main(["study", "sparsity", *TINY, *out, "--seeds", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert fakes.train_progress == [True] * 5 + [False] * 5
    # the five seed-0 cases were up to date: the pace counts the five that trained
    paces = [line for line in printed.splitlines() if line.startswith("study     pace")]
    assert len(paces) == 5 and paces[-1].startswith("study     pace         5 of 5 cases to run done in")


def test_a_study_brings_its_cases_up_to_date_first_and_tabulates_only_what_trained(tmp_path, fakes, fast_figures,
                                                                                    monkeypatch, capsys):
    """The cases already scored are checked before any training starts (beside a
    training their checks would take its CPU, which the budget's wall-time guard
    counts), and they are in the table from the start: the table is rewritten once per
    trained case and once at the end, not once per case."""
    from pipeline import studies

    out = ["--out", str(tmp_path / "results")]
    assert main(["study", "sparsity", *TINY, *out]) == 0
    writes = []
    write = studies.write_sparsity_outputs
    monkeypatch.setattr(studies, "write_sparsity_outputs", lambda *a, **k: writes.append(1) or write(*a, **k))
    capsys.readouterr()
    assert main(["study", "sparsity", *TINY, *out, "--seeds", "2", "--quiet"]) == 0
    started = [line.split()[2] for line in capsys.readouterr().out.splitlines() if line.startswith("study     ---")]
    assert started == ["heights8", "heights6", "heights4", "heights2", "random640",
                       "heights8_seed1", "heights6_seed1", "heights4_seed1", "heights2_seed1", "random640_seed1"]
    assert fakes.train_calls == 5 + 5 and len(writes) == 5 + 1


def test_the_study_pace_projects_the_cases_left_from_those_done():
    from pipeline.studies import StudyPace

    times = iter([0.0, 100.0, 300.0, 330.0])
    pace = StudyPace(["a", "b", "c", "d"], ready={"a"}, clock=lambda: next(times))
    assert pace.line("a") is None
    assert pace.line("b") == "study     pace         1 of 3 cases to run done in 0:01:40, ETA 0:03:20"
    assert pace.line("c") == "study     pace         2 of 3 cases to run done in 0:05:00, ETA 0:02:30"
    assert pace.line("d") == "study     pace         3 of 3 cases to run done in 0:05:30, none left"


def test_sparsity_noise_summary_gives_the_median_over_seeds_per_strategy_and_noise(tmp_path):
    """The study's first table: a row per strategy, a column per noise level, the median
    of u_z / eps_s / theta_s over the seeds that ran, a partial cell saying how many."""
    from pipeline.studies import SHOWN, STRATEGIES, write_sparsity_outputs

    def run(level):
        values = {name: level for name in SHOWN}
        steps = (DEFAULT.iterations, 600.0)
        return 640, {"full field": values, "analysis heights (mean)": values}, steps, None

    runs = {("heights8", seed, 0.0): run(level) for seed, level in enumerate((1e-2, 3e-2, 2e-2))}
    runs[("heights8", 0, 0.05)] = run(4e-2)
    case = stages.Case(load_scene("pipe_tiny"), tmp_path, "heights8")
    missing = write_sparsity_outputs(case, "default", [0, 1, 2], [0.0, 0.05], runs, tmp_path, "sparsity")
    table = (tmp_path / "sparsity.md").read_text()
    assert "| strategy | noise 0 | noise 0.05 |" in table
    assert "| `heights8` | 2.00e-02 / 2.00e-02 / 2.00e-02 | 4.00e-02 / 4.00e-02 / 4.00e-02 (1 of 3 seeds) |" in table
    assert "| `random640` | not run | not run |" in table
    assert len(missing) == 3 * len(STRATEGIES) * 2 - 4 and "`heights8_noise0.05_seed1`" in missing
    assert (tmp_path / "sparsity.png").read_bytes().startswith(b"\x89PNG")


def test_a_capped_run_records_its_cap_and_is_never_up_to_date_for_the_uncapped_command(tmp_path, fakes,
                                                                                        fast_figures, capsys):
    """--max-minutes caps a training on purpose: its scores and report say so; the same
    capped command is up to date after it, the uncapped one trains again."""
    out = ["--out", str(tmp_path / "results")]
    assert main(["run", "all", *TINY, *out, "--max-minutes", "5"]) == 0
    run_dir = tmp_path / "results" / "pipe_tiny" / "heights8"
    capped = json.loads((run_dir / "scores.json").read_text())["capped"]
    assert capped["max_minutes"] == 5.0 and capped["iterations"] == fakes.steps // 2
    assert "by --max-minutes 5" in (tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    assert json.loads((run_dir / "run.json").read_text())["stages"]["train"]["max_minutes"] == 5.0
    capsys.readouterr()
    code, text = _run(["run", "all", *TINY, *out, "--max-minutes", "5"], capsys)
    assert code == 0 and "train     up to date" in text and fakes.train_calls == 1
    code, text = _run(["run", "all", *TINY, *out], capsys)
    assert code == 0 and "train     running" in text and fakes.train_calls == 2
    assert "capped" not in json.loads((run_dir / "scores.json").read_text())
    assert _run(["run", "all", *TINY, *out, "--max-minutes", "0"], capsys)[0] == 2


def test_a_study_warns_when_a_time_cap_cut_a_training_short(tmp_path, monkeypatch):
    from pipeline.studies import trained_steps

    case = stages.Case(load_scene("pipe_tiny"), tmp_path, "heights2").with_variant(1, 0.01)
    case.run_dir.mkdir(parents=True)
    steps = DEFAULT.iterations
    reference = synthetic_reference(load_scene("pipe_tiny"))
    reference.attrs["max_minutes"] = 17.0
    io.write_atomic(reference, case.reconstruction_path)
    case.scores_path.write_text(json.dumps({"iterations": 11779, "wall_s": 1020.4}))
    text = trained_steps(case, "default")
    assert text.startswith(f" (11779 steps, 1020 s of training) SHORT: a time cap of 17 min stopped it at 11779 "
                           f"of {steps} steps") and "rerun without --max-minutes" in text
    case.scores_path.write_text(json.dumps({"iterations": steps, "wall_s": 612.0}))
    assert trained_steps(case, "default") == f" ({steps} steps, 612 s of training)"


def test_study_sparsity_tabulate_only_reads_what_is_scored_and_names_the_rest(tmp_path, fakes, fast_figures,
                                                                             capsys):
    """A long study can be read while it runs: --tabulate-only trains nothing, tabulates
    the cases that are scored and up to date (a stale one counts as not run) and names
    the rest; with nothing scored it refuses in one line."""
    out = ["--out", str(tmp_path / "results")]
    assert main(["study", "sparsity", *TINY, *out, "--tabulate-only"]) == 2
    assert "none of the 5 cases is scored" in capsys.readouterr().err
    assert main(["study", "sparsity", *TINY, *out]) == 0
    report = tmp_path / "results" / "pipe_tiny" / "report.md"
    before = report.read_text()
    stale = tmp_path / "results" / "pipe_tiny" / "heights4" / "probes.nc"
    stale.write_bytes(stale.read_bytes() + b" ")  # its training no longer matches its probes
    calls = fakes.train_calls
    assert main(["study", "sparsity", *TINY, *out, "--seeds", "2", "--tabulate-only"]) == 0
    assert fakes.train_calls == calls and report.read_text() == before
    studies = tmp_path / "results" / "studies"
    csv = (studies / "sparsity_pipe_tiny.csv").read_text().splitlines()
    assert len(csv) == 1 + 2 * 4 and not any(row.startswith("heights4,") for row in csv)
    table = (studies / "sparsity_pipe_tiny.md").read_text()
    assert "| `heights8` (160 points) | 0 | 1 of 2 | full field |" in table
    assert "| `heights4` | 0 | 0 of 2 | full field | not run |" in table
    assert "Not run yet (6 of 10" in table and "`heights4`, `heights4_seed1`" in table
    printed = capsys.readouterr().out
    assert "6 of 10 cases not run yet" in printed
    # each case's line says what its training did, and warns when it fell short of the budget
    full = DEFAULT.iterations
    assert f"study     done         heights8 (10 steps, 2 s of training) SHORT: it stopped at 10 of {full}" in printed
    # the fake trainings record 10 steps of the default budget's: named, with their steps
    assert csv[0].endswith(",iterations,train_wall_s,training_sha256") and csv[1].split(",")[-3:-1] == ["10", "1.5"]
    assert re.fullmatch("[0-9a-f]{64}", csv[1].split(",")[-1])
    assert f"Trained fewer than the budget's {full} steps (4 of 4;" in table and "`heights8` (10 steps)" in table
    assert main(["study", "cost", *TINY, *out, "--tabulate-only"]) == 2
    assert "--tabulate-only goes with --cfd" in capsys.readouterr().err


def test_study_sparsity_resumes_from_its_csv_where_a_clone_keeps_only_the_probes(tmp_path, fakes, fast_figures,
                                                                                capsys):
    """The repository keeps of a noisy run only probes.nc and run.json, and the study's
    CSV: a row whose training key is the key the case would train with today stands, so
    a study on a fresh clone trains nothing again; a run whose probes changed trains
    again; a CSV row without a key (an older study) counts for nothing."""
    out = ["--out", str(tmp_path / "results")]
    study = ["study", "sparsity", *TINY, *out, "--noise", "0,0.05"]
    fakes.steps = DEFAULT.iterations  # in full
    assert main(study) == 0
    calls = fakes.train_calls
    csv_path = tmp_path / "results" / "studies" / "sparsity_pipe_tiny.csv"
    before = csv_path.read_text()
    case_dir = tmp_path / "results" / "pipe_tiny"

    keep_only_what_git_keeps_of_noisy_runs(case_dir)
    assert main([*study, "--tabulate-only"]) == 0
    assert csv_path.read_text() == before
    table = csv_path.with_suffix(".md").read_text()
    assert "5 of the 10 runs are read from this study's CSV" in table and "Not run yet" not in table
    assert main(study) == 0 and fakes.train_calls == calls and csv_path.read_text() == before
    assert "(5 of 10 cases read from its CSV)" in capsys.readouterr().out

    stale = case_dir / "heights4_noise0.05" / "probes.nc"
    stale.write_bytes(stale.read_bytes() + b" ")
    assert main(study) == 0 and fakes.train_calls == calls + 1
    assert "4 of the 10 runs are read" in csv_path.with_suffix(".md").read_text()

    keep_only_what_git_keeps_of_noisy_runs(case_dir)
    csv_path.write_text("\n".join(row.rsplit(",", 1)[0] for row in before.splitlines()) + "\n")
    assert main([*study, "--tabulate-only"]) == 0
    assert "Not run yet (5 of 10" in csv_path.with_suffix(".md").read_text()


def test_a_study_row_short_of_its_budget_does_not_stand(tmp_path, fakes, fast_figures, capsys):
    """A run the wall-time guard stopped short of its budget's steps is named SHORT, and
    its CSV row does not stand for it: on a clone that keeps only the CSV and the noisy
    runs' probes.nc and run.json, the study trains the short runs again, and only them."""
    out = ["--out", str(tmp_path / "results")]
    study = ["study", "sparsity", *TINY, *out, "--noise", "0.05"]
    fakes.steps = DEFAULT.iterations
    assert main(study) == 0
    csv_path = tmp_path / "results" / "studies" / "sparsity_pipe_tiny.csv"
    rows = csv_path.read_text().splitlines()
    short = [row.replace(f",{fakes.steps},", ",21982,") if row.startswith("heights4,") else row for row in rows]
    assert short != rows
    csv_path.write_text("\n".join(short) + "\n")
    keep_only_what_git_keeps_of_noisy_runs(tmp_path / "results" / "pipe_tiny")
    calls = fakes.train_calls
    capsys.readouterr()
    assert main(study) == 0 and fakes.train_calls == calls + 1
    assert "(4 of 5 cases read from its CSV)" in capsys.readouterr().out
    assert csv_path.read_text().splitlines() == rows


def test_study_cost_trains_each_budget_with_each_engine(tmp_path, monkeypatch, capsys):
    """The real training stage, a few full-batch physics steps (the paper preset: no data
    warm-up, so the residual engine is used from the first step): nested autograd and the
    jets are one loss differentiated two ways, so the two runs reach the same accuracy;
    the runs live outside the main results, and a second call trains nothing."""

    fakes = FakeStages()
    monkeypatch.setattr(stages, "run_cfd", fakes.run_cfd)
    monkeypatch.setattr(stages, "cfd_is_up_to_date", fakes.cfd_is_up_to_date)
    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "paper", iterations=6, checkpoint_every=10, monitor_seconds=0.0, log_every=2))
    results = tmp_path / "results"
    args = ["study", "cost", *TINY, "--out", str(results), "--budgets", "test", "--engines", "autograd,jets"]
    assert main(args) == 0
    studies = results / "studies"
    lines = (studies / "cost_pipe_tiny.csv").read_text().splitlines()
    assert lines[0] == "budget,engine,step,wall_s,l2_u_z,l2_eps_s,l2_theta_s,final"
    rows = [dict(zip(lines[0].split(","), line.split(","))) for line in lines[1:]]
    final = {row["engine"]: row for row in rows if row["final"] == "1"}
    assert set(final) == {"autograd", "jets"} and all(row["step"] == "6" for row in final.values())
    assert sum(row["engine"] == "jets" for row in rows) >= 3   # every monitor point, not only the end
    for quantity in ("u_z", "eps_s", "theta_s"):
        assert float(final["autograd"][f"l2_{quantity}"]) == pytest.approx(float(final["jets"][f"l2_{quantity}"]),
                                                                          rel=1e-3)
    markdown = (studies / "cost_pipe_tiny.md").read_text()
    assert "| `test` | `autograd` | 6 of 6 |" in markdown and "| `test` | `jets` | 6 of 6 |" in markdown
    machine = json.loads((studies / "cost_runs" / "test@autograd" / "pipe_tiny" / "heights8" / "run.json")
                         .read_text())["machine"]
    assert "logical core" in machine
    assert next(line for line in markdown.splitlines() if "| `autograd` |" in line).endswith(f"| {machine} |")
    assert (studies / "cost_pipe_tiny.png").read_bytes().startswith(b"\x89PNG")
    assert (studies / "cost_runs" / "test@autograd" / "pipe_tiny" / "heights8" / "model.h5").is_file()
    assert not (results / "pipe_tiny" / "heights8" / "model.h5").exists()   # the main run is not trained
    capsys.readouterr()
    assert main(args) == 0
    assert "train     running" not in capsys.readouterr().out
    assert main([*args[:-1], "autograd,fortran"]) == 2
    assert "--engines: unknown engine 'fortran'" in capsys.readouterr().err
    assert main(["run", "all", *TINY, "--out", str(results), "--budget", "default@fortran"]) == 2
    assert "expected <budget>@<engine>" in capsys.readouterr().err


def test_study_scheduler_without_dask_is_a_clear_error(tmp_path, fakes, capsys):
    pytest.importorskip("pipeline.studies")
    try:
        import dask.distributed  # noqa: F401
        pytest.skip("dask is installed here")
    except ImportError:
        pass
    assert main(["study", "sparsity", *TINY, "--out", str(tmp_path / "results"),
                 "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "need dask.distributed, which is not installed" in err


def test_run_all_with_the_real_training_stage(tmp_path, monkeypatch, capsys):
    """The real PINN stage for a few iterations on the synthetic reference (the CFD
    stage stays a fake: its real run takes far longer than a test may)."""
    pytest.importorskip("pipeline.train_stage")

    fakes = FakeStages()
    monkeypatch.setattr(stages, "run_cfd", fakes.run_cfd)
    monkeypatch.setattr(stages, "cfd_is_up_to_date", fakes.cfd_is_up_to_date)
    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=20, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    out = [*TINY, "--out", str(tmp_path / "results"), "--budget", "test"]
    assert main(["run", "all", *out]) == 0
    run_dir = tmp_path / "results" / "pipe_tiny" / "heights8"
    scores = json.loads((run_dir / "scores.json").read_text())
    assert scores["iterations"] == 20 and scores["wall_s"] > 0
    assert all(scores["full_field"][name] is not None for name in io.SCORED)
    history = figures.read_history(run_dir / "model.h5")
    assert history["iteration"][-1] == 20 and "w_data" in history
    assert "budget | `test` on cpu" in (tmp_path / "results" / "pipe_tiny" / "report.md").read_text()
    capsys.readouterr()
    assert main(["run", "all", *out]) == 0
    assert "nothing to do" in capsys.readouterr().out


def test_the_scenes_own_reference_given_as_reference_is_the_ordinary_case(tmp_path, fakes, fast_figures, capsys):
    out = [*TINY, "--out", str(tmp_path / "results")]
    assert main(["run", "all", *out]) == 0
    capsys.readouterr()
    own = tmp_path / "results" / "reference" / "pipe_tiny.nc"
    assert main(["run", "all", *out, "--reference", str(own)]) == 0
    assert "nothing to do" in capsys.readouterr().out


REPO_REFERENCE = stages.Path(__file__).resolve().parent.parent / "results" / "reference" / "pipe_tiny.nc"
PIPE_REFERENCE = REPO_REFERENCE.with_name("pipe.nc")


@pytest.mark.skipif(not PIPE_REFERENCE.is_file(), reason="no committed CFD reference for pipe")
def test_run_all_on_the_real_pipe_reference_renamed_and_regridded_mfix_style(tmp_path, monkeypatch, capsys):
    """Issue 4's done-when: the committed CFD reference, regridded onto a 20 x 140 grid
    and written with MFIX names and CGS units, through `run all --reference` with the
    real training stage (a few iterations) and the real score, figures and report."""

    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=10, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    pipe = io.read_field(PIPE_REFERENCE)
    coarse = load_scene("pipe_tiny")
    mfix, truth = mfix_style(pipe, x=coarse.x_centres, z=coarse.z_centres)
    io.write_atomic(mfix, tmp_path / "mfix_pipe.nc")
    out = ["--out", str(tmp_path / "results"), "--budget", "test"]
    assert main(["run", "all", "--reference", str(tmp_path / "mfix_pipe.nc"), *out]) == 0
    case_dir = tmp_path / "results" / "mfix_pipe"
    reference = io.read_field(case_dir / "reference.nc")
    np.testing.assert_allclose(reference.u_z.values, truth.u_z.values, rtol=1e-12)
    scores = json.loads((case_dir / "heights8" / "scores.json").read_text())
    assert scores["iterations"] == 10 and set(scores["heights"]) == {"0.37425", "0.48825", "0.68475", "0.74925"}
    assert (case_dir / "report.md").is_file()
    capsys.readouterr()
    assert main(["run", "all", "--reference", str(tmp_path / "mfix_pipe.nc"), *out]) == 0
    assert "nothing to do" in capsys.readouterr().out


@pytest.mark.skipif(not REPO_REFERENCE.is_file(), reason="no CFD reference for pipe_tiny in results/reference")
def test_the_real_pipe_tiny_reference_through_real_training(tmp_path, monkeypatch, capsys):
    """The CFD engineer's pipe_tiny field, given as --reference, through the real
    training stage for a few iterations, score, figures and report."""

    monkeypatch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=10, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    out = ["--scene", "pipe_tiny", "--out", str(tmp_path / "results"), "--budget", "test"]
    assert main(["run", "all", *out, "--reference", str(REPO_REFERENCE)]) == 0
    scores = json.loads((tmp_path / "results" / "pipe_tiny" / "heights8" / "scores.json").read_text())
    assert scores["iterations"] == 10
    assert all(np.isfinite(v) for v in scores["full_field"].values() if v is not None)


@pytest.mark.slow
def test_run_all_real_cfd_and_training_on_pipe_tiny(tmp_path, capsys):
    """Every real stage from scratch on the 20 x 140 scene, quick budget (slow: the
    CFD run alone takes minutes)."""
    pytest.importorskip("pipeline.cfd_stage")
    out = ["--scene", "pipe_tiny", "--out", str(tmp_path / "results"), "--budget", "quick"]
    assert main(["run", "all", *out]) == 0
    assert (tmp_path / "results" / "pipe_tiny" / "report.md").is_file()
    capsys.readouterr()
    started = time.perf_counter()
    assert main(["run", "all", *out]) == 0
    assert "nothing to do" in capsys.readouterr().out and time.perf_counter() - started < 5.0


def test_code_commit_names_the_running_codes_commit(monkeypatch):
    """Reports and study tables carry the commit of the code that made them (and the
    code files changed since); outside a git checkout they say so instead of failing."""
    import subprocess
    root = Path(stages.__file__).resolve().parent.parent
    if not (root / ".git").exists():
        pytest.skip("not a git checkout")
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                          text=True).stdout.strip()
    state, changed = code_state()
    assert state == head and all(path.split("/")[0] in ("cfd", "pinn", "pipeline", "pyproject.toml")
                                 for path in changed)
    assert code_commit().startswith(head)

    def no_git(*_, **__):
        raise FileNotFoundError("git")
    monkeypatch.setattr(subprocess, "run", no_git)
    assert code_state() == (None, []) and code_commit() == "unknown (not a git checkout)"


def test_a_study_stopped_part_way_keeps_the_rows_of_its_finished_cases(tmp_path, fakes, fast_figures, capsys):
    """The study rewrites its CSV and table as each case is done: stopped in its third
    training (a killed session), its CSV holds the two finished cases, and a rerun on a
    clone that keeps only the CSV and each noisy run's probes.nc and run.json trains
    only the three that had not finished."""
    out = ["--out", str(tmp_path / "results")]
    study = ["study", "sparsity", *TINY, *out, "--noise", "0.05"]
    fakes.steps, fakes.interrupt_after = DEFAULT.iterations, 2
    assert main(study) == 130
    csv_path = tmp_path / "results" / "studies" / "sparsity_pipe_tiny.csv"
    rows = csv_path.read_text().splitlines()[1:]
    assert [row.split(",")[0] for row in rows] == ["heights8", "heights8", "heights6", "heights6"]
    table = csv_path.with_suffix(".md").read_text()
    assert "Not run yet (3 of 5" in table and "`heights4_noise0.05`" in table
    assert "| `heights6` (120 points) | 0.05 | 1 of 1 | full field |" in table

    keep_only_what_git_keeps_of_noisy_runs(tmp_path / "results" / "pipe_tiny")
    fakes.interrupt_after = None
    capsys.readouterr()
    assert main(study) == 0 and fakes.train_calls == 3 + 3
    assert "(2 of 5 cases read from its CSV)" in capsys.readouterr().out
    rows = csv_path.read_text().splitlines()[1:]
    assert {row.split(",")[0] for row in rows} == {"heights8", "heights6", "heights4", "heights2", "random640"}
    assert "Not run yet" not in csv_path.with_suffix(".md").read_text()


def test_a_study_table_names_the_code_the_study_started_with(tmp_path, fakes, fast_figures, monkeypatch):
    """A study of hours rewrites its table as each case ends; the code it names is the
    code its process started with, though the checkout changes under it meanwhile."""
    from pipeline import report

    states = iter(["abc1234"] + ["def5678, with uncommitted changes in pipeline/studies.py"] * 100)
    monkeypatch.setattr(report, "code_commit", lambda: next(states))
    assert main(["study", "sparsity", *TINY, "--out", str(tmp_path / "results")]) == 0
    table = (tmp_path / "results" / "studies" / "sparsity_pipe_tiny.md").read_text()
    assert "(code abc1234)" in table and "def5678" not in table
