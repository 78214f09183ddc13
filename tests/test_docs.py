"""README.md and docs/ against the committed results they quote (issue 52).

The generated tables must be what :mod:`pipeline.headline` makes from the committed
``scores.json`` files and study CSVs; the figures quoted in the prose beside them must
be the files' figures; every relative link must lead to a file (and a heading) that
exists; and the README stays a manual of at most 2,000 words.
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline import headline
from pipeline.score import PAPER_FULL_FIELD

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
STUDIES = RESULTS / "studies"
ABLATION = STUDIES / "ablation"


def text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def docs(name: str) -> str:
    return text(ROOT / "docs" / name)


def prose(name: str) -> str:
    """A docs page with every run of whitespace one space, so that line breaks do not matter."""
    return re.sub(r"\s+", " ", docs(name))


# --- the generated tables ------------------------------------------------------------

def test_readme_headline_block_is_the_generated_table():
    assert headline.blocks(text(README)).get("headline") == [headline.headline_table(RESULTS)]


@pytest.mark.parametrize("page", PAGES, ids=lambda path: path.name)
def test_every_generated_block_is_up_to_date(page):
    """Rewriting the page from the results changes nothing (stale digits fail here;
    ``python -m pipeline.headline --write`` fixes them)."""
    assert headline.render(text(page), RESULTS) == text(page)


def test_the_pages_that_quote_results_carry_their_tables():
    assert set(headline.blocks(docs("accuracy.md"))) == {"headline", "seeds", "sparsity", "spread", "reference-error"}
    assert set(headline.blocks(docs("cost.md"))) == {"cost-pinn", "cost-cfd"}


def test_readme_is_a_manual_of_at_most_2000_words():
    assert len(text(README).split()) <= 2000


def test_readme_keeps_the_ci_test_command():
    """.ci/run runs exactly the README's set-up and test command."""
    command = text(ROOT / ".ci" / "run").strip().splitlines()[-1]
    assert command in text(README)


# --- pipeline.headline on results it was not written against ----------------------

def _scores(u_z, eps_s, theta_s, baseline=None, wall_s=100.0):
    scores = {"full_field": {"u_z": u_z, "eps_s": eps_s, "theta_s": theta_s}, "wall_s": wall_s}
    if baseline is not None:
        scores["baseline"] = {"full_field": dict(zip(("u_z", "eps_s", "theta_s"), baseline))}
    return scores


def _write(results: Path, run: str, scores: dict) -> None:
    (results / run).mkdir(parents=True)
    (results / run / "scores.json").write_text(json.dumps(scores))


def test_headline_takes_the_median_over_the_seeds_and_the_baseline_where_present(tmp_path):
    _write(tmp_path, "pipe/heights8", _scores(0.01, 0.02, 0.03, baseline=(0.1, 0.2, 0.3)))
    _write(tmp_path, "pipe/heights8_seed1", _scores(0.03, 0.04, 0.05))
    _write(tmp_path, "pipe/heights8_seed2", _scores(0.02, 0.06, 0.01, baseline=(0.3, 0.4, 0.5)))
    _write(tmp_path, "pipe/heights8_noise0.05", _scores(0.5, 0.5, 0.5))  # another case
    _write(tmp_path, "pipe/heights8_seedless", _scores(0.9, 0.9, 0.9))  # not a seed directory
    row = next(line for line in headline.headline_table(tmp_path).splitlines()
               if line.startswith("| `pipe` `heights8` |"))
    paper = PAPER_FULL_FIELD["heights8"]
    assert row == (f"| `pipe` `heights8` | 3 | 2.00e-2 / 4.00e-2 / 3.00e-2 | 2.00e-1 / 3.00e-1 / 4.00e-1 | "
                   f"{paper['u_z']:.1e} / {paper['eps_s']:.1e} / {paper['theta_s']:.1e} |".replace("e-0", "e-"))
    noisy = next(line for line in headline.headline_table(tmp_path).splitlines() if "5 % noise" in line)
    assert noisy == "| `pipe` `heights8`, 5 % noise | 1 | 5.00e-1 / 5.00e-1 / 5.00e-1 | n/a | n/a |"
    missing = next(line for line in headline.headline_table(tmp_path).splitlines() if "`pipe_glass`" in line)
    assert missing == "| `pipe_glass` `heights8` | 0 | n/a | n/a | n/a |"


def test_write_rewrites_a_stale_block_in_place_and_refuses_unknown_ones(tmp_path):
    page = tmp_path / "page.md"
    fresh = f"intro\n\n<!-- headline:start -->\n{headline.headline_table(RESULTS)}\n<!-- headline:end -->\n\nend\n"
    page.write_text(fresh.replace("1.28e-2", "1.29e-2"))
    assert headline.write(page, RESULTS) is True
    assert page.read_text() == fresh
    assert headline.write(page, RESULTS) is False
    assert list(tmp_path.iterdir()) == [page]  # no temporary left behind
    page.write_text("<!-- nosuch:start -->\nx\n<!-- nosuch:end -->\n")
    with pytest.raises(ValueError, match="nosuch"):
        headline.write(page, RESULTS)
    page.write_text("<!-- headline:start -->\nno end\n")
    with pytest.raises(ValueError, match="unmatched"):
        headline.write(page, RESULTS)


def test_the_command_line_rewrites_a_page(tmp_path):
    page = tmp_path / "README.md"
    shutil.copy(README, page)
    page.write_text(text(page).replace("| `pipe` `heights2` | 3 |", "| `pipe` `heights2` | 4 |"))
    assert headline.main(["--results", str(RESULTS), "--write", str(page)]) == 0
    assert text(page) == text(README)
    assert headline.main(["--results", str(RESULTS), "--write", str(tmp_path / "none.md")]) == 2


# --- links ---------------------------------------------------------------------------

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    heading = re.sub(r"[`*_]", lambda m: "_" if m.group() == "_" else "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", heading).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    body = re.sub(r"```.*?```", "", text(page), flags=re.DOTALL)
    return ({_slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", body, re.MULTILINE)}
            | set(re.findall(r'<a (?:id|name)="([^"]+)"', body)))


def _links():
    for page in PAGES:
        body = re.sub(r"```.*?```", "", text(page), flags=re.DOTALL)
        for target in _LINK.findall(body):
            if not re.match(r"[a-z]+:", target):
                yield page, target


@pytest.mark.parametrize("page, target", list(_links()),
                         ids=[f"{page.name}->{target}" for page, target in _links()])
def test_every_relative_link_leads_to_a_file_and_heading_that_exist(page, target):
    path, _, anchor = target.partition("#")
    destination = (page.parent / path).resolve() if path else page
    assert destination.is_file(), f"{page.name}: {target} leads nowhere"
    if anchor:
        assert anchor in _anchors(destination), f"{page.name}: no heading #{anchor} in {destination.name}"


def test_there_are_links_to_check():
    assert len(list(_links())) > 60


@pytest.mark.parametrize("anchor", ["soap", "lbfgs64", "thetares", "discrepancy2se", "walls", "mirror",
                                    "gradnorm"])
def test_every_kept_method_has_its_anchor(anchor):
    """Comments in the code point at docs/methods.md#<method>."""
    assert anchor in _anchors(ROOT / "docs" / "methods.md")


def test_the_linear_tolerance_anchor_exists():
    assert "linear-tolerance" in _anchors(ROOT / "docs" / "cfd.md")


# --- figures quoted in the prose -------------------------------------------------------

def _runs(scene: str, case: str) -> dict[int, dict]:
    return headline.seed_runs(RESULTS, scene, case)


def _medians(scene: str, case: str) -> dict[str, float]:
    return headline.case_medians(_runs(scene, case))


def test_accuracy_reading_of_the_headline():
    page = prose("accuracy.md")
    paper, paper640 = PAPER_FULL_FIELD["heights8"], PAPER_FULL_FIELD["random640"]
    h8, r640 = _medians("pipe", "heights8"), _medians("pipe", "random640")
    assert h8["eps_s"] < paper["eps_s"] and h8["theta_s"] < paper["theta_s"]
    assert f"{100 * (h8['u_z'] / paper['u_z'] - 1):.0f} % above it on u_z" in page
    assert all(value < paper[name] for name, value in _runs("pipe", "heights8")[1]["full_field"].items()
               if name in paper) and "seed 1 is below the paper on all three" in page
    assert r640["u_z"] < paper640["u_z"] and r640["eps_s"] < paper640["eps_s"]
    assert f"{100 * (r640['theta_s'] / paper640['theta_s'] - 1):.1f} % above" in page


def test_readme_reading_of_the_headline():
    assert "below the paper's figures or within 20 % above them; from two heights they do not reach them" \
        in re.sub(r"\s+", " ", text(README))
    for case in ("heights8", "random640"):
        medians, paper = _medians("pipe", case), PAPER_FULL_FIELD[case]
        assert all(medians[name] <= 1.2 * paper[name] for name in paper)
    medians, paper = _medians("pipe", "heights2"), PAPER_FULL_FIELD["heights2"]
    assert all(medians[name] > paper[name] for name in paper)


def _ratio_range(numerators: dict, denominators: dict) -> tuple[float, float]:
    ratios = [denominators[name] / numerators[name] for name in numerators]
    return min(ratios), max(ratios)


def _sparsity(strategy: str, noise: float) -> dict[str, float]:
    with open(STUDIES / "sparsity_pipe.csv", newline="") as stream:
        rows = [row for row in csv.DictReader(stream) if row["region"] == "full field"
                and row["strategy"] == strategy and float(row["noise"]) == noise]
    return {name: float(np.median([float(row[name]) for row in rows])) for name in headline.QUANTITIES}


def test_accuracy_sparsity_claims():
    page = prose("accuracy.md")
    low, high = _ratio_range(_sparsity("random640", 0.0), _sparsity("heights8", 0.0))
    assert f"by {low:.1f}-{high:.1f}x noise-free" in page
    noisy = [_ratio_range(_sparsity("random640", noise), _sparsity("heights8", noise)) for noise in (0.05, 0.1)]
    assert f"{min(r[0] for r in noisy):.1f}-{max(r[1] for r in noisy):.1f}x at 5 and 10 %" in page
    clean = _sparsity("heights4", 0.0)["theta_s"] / _sparsity("heights8", 0.0)["theta_s"]
    five = _sparsity("heights4", 0.05)["theta_s"] / _sparsity("heights8", 0.05)["theta_s"]
    assert f"it is {clean:.1f}x `heights8`'s error noise-free and {five:.0f}x at 5 % noise" in page


def test_accuracy_seed_mean_spread_is_the_scores_files():
    """The seeds' spread quoted for heights2 and heights8 (the table holds it too)."""
    spread = _runs("pipe", "heights8")[0]["seeds"]["disagreement"]
    assert all(f"{spread[name]:.1e}".replace("e-0", "e-") in headline.spread_table(RESULTS)
               for name in headline.QUANTITIES)


def _cfd_rows() -> dict[tuple[str, str], dict]:
    with open(STUDIES / "cost_cfd_pipe.csv", newline="") as stream:
        return {(f"{row['nx']} x {row['nz']}", row["convection"]): row for row in csv.DictReader(stream)}


def test_the_references_own_error_is_the_cfd_ladders():
    """Two routes to one figure: the committed fine field against the reference
    (the generated block) and the CFD ladder's 80 x 560 rung against its finest field
    (made at the old linear tolerance, 3.8e-5 apart) agree to the digits printed."""
    row = _cfd_rows()[("80 x 560", "van_leer")]
    ladder = [f"{float(row[f'l2_{name}']):.1e}".replace("e-0", "e-") for name in ("u_z", "eps_s", "theta_s")]
    block = headline.blocks(docs("accuracy.md"))["reference-error"][0]
    assert f"| full field | {' | '.join(ladder)} |" in block


def _pinn_final(budget: str, engine: str) -> dict:
    with open(STUDIES / "cost_pipe.csv", newline="") as stream:
        return next(row for row in csv.DictReader(stream)
                    if row["budget"] == budget and row["engine"] == engine and row["final"] == "1")


def test_pinn_cost_figures_in_the_prose():
    page = prose("cost.md")
    jets, autograd = _pinn_final("default", "jets"), _pinn_final("default", "autograd")
    long_jets, long_autograd = _pinn_final("long", "jets"), _pinn_final("long", "autograd")
    compiled, quick = _pinn_final("long", "jets-compiled"), _pinn_final("quick", "jets-compiled")
    assert (f"eager jets got through {jets['step']} of the 24000 steps and nested autograd "
            f"{autograd['step']}, {int(jets['step']) / int(autograd['step']):.1f}x fewer") in page
    assert (f"{long_jets['step']} and {long_autograd['step']} of 48000 "
            f"({int(long_jets['step']) / int(long_autograd['step']):.1f}x)") in page
    assert f"all {compiled['step']} of `long` in {float(compiled['wall_s']):.0f} s" in page
    per_step = {row: float(r["wall_s"]) / int(r["step"]) for row, r in (("compiled", compiled), ("jets", long_jets))}
    assert f"{per_step['jets'] / per_step['compiled']:.1f}x faster a step" in page
    assert f"`long`, {float(compiled['wall_s']) / 60:.0f} min" in page
    assert f"`long`'s {1000 * per_step['compiled']:.0f} ms a step" in page
    assert f"near {24000 * per_step['compiled'] / 60:.0f} min" in page
    assert "in two minutes" in page and 90 < float(quick["wall_s"]) < 150


def test_cfd_cost_figures_in_the_prose():
    page = prose("cost.md")
    rows = _cfd_rows()
    grids = ["20 x 140", "40 x 280", "80 x 560", "160 x 1120"]
    ratios = [float(rows[(fine, scheme)]["wall_s"]) / float(rows[(coarse, scheme)]["wall_s"])
              for coarse, fine in zip(grids, grids[1:]) for scheme in ("upwind", "van_leer")]
    assert f"costs about {min(ratios):.1f}-{max(ratios):.0f}x the wall time" in page
    upwind, van_leer = rows[("160 x 1120", "upwind")], rows[("80 x 560", "van_leer")]
    assert (f"({float(upwind['centre_eps_s_075']):.4f} against {float(van_leer['centre_eps_s_075']):.4f}, "
            "in a tenth of the time)") in page
    assert round(float(van_leer["wall_s"]) / float(upwind["wall_s"]), 1) == 0.1
    finest = rows[("160 x 1120", "van_leer")]
    assert max(float(finest[f"residual_{name}"]) for name in ("mass", "momentum_x", "momentum_z", "energy")) < 0.03
    assert max(float(upwind[f"residual_{name}"]) for name in ("mass", "momentum_x", "momentum_z", "energy")) > 0.03


def test_cfd_residual_figures_in_the_prose():
    page = prose("cfd.md")
    rows = _cfd_rows()
    names = ("mass", "momentum_x", "momentum_z", "energy")
    upwind = " / ".join(f"{100 * float(rows[('80 x 560', 'upwind')][f'residual_{n}']):.1f}" for n in names)
    coarse = " / ".join(f"{100 * float(rows[('40 x 280', 'van_leer')][f'residual_{n}']):.1f}" for n in names)
    assert f"Upwind on 80 x 560 reads {upwind} %" in page
    assert f"van Leer gives {coarse} % in {rows[('40 x 280', 'van_leer')]['steps']} steps" in page
    reference = rows[("80 x 560", "van_leer")]
    assert "same 1218 steps and 2779 sweeps" in page and (reference["steps"], reference["sweeps"]) == ("1218", "2779")


# --- the ablation figures of docs/methods.md ------------------------------------------

def _sig3(value: float) -> str:
    """Three significant digits, positional, as the methods page writes them."""
    decimals = max(2 - math.floor(math.log10(abs(value))), 0)
    return f"{value:.{decimals}f}"


def _held_out(stem: str, method: str, key: str = "heldout_geomean") -> float:
    with open(ABLATION / f"{stem}.csv", newline="") as stream:
        return float(next(row for row in csv.DictReader(stream) if row["method"] == method)[key])


#: (split table, base row, method row, column) of a representative set of the held-out
#: figures docs/methods.md quotes as "base → method".
QUOTED = [
    ("ablation_pipe_full", "fast+lbfgs64", "fast+lbfgs64+soap", "heldout_geomean"),
    ("ablation_pipe_fullheight", "fast+lbfgs64", "fast+lbfgs64+soap", "heldout_geomean"),
    ("ablation_pipe_fullheight", "fast+lbfgs64", "fast+lbfgs64+lbfgs3000", "heldout_geomean"),
    ("ablation_pipe_coarse", "fast", "fast+lbfgs64", "heldout_geomean"),
    ("ablation_pipe_coarse_seed1", "fast", "fast+lbfgs64", "heldout_geomean"),
    ("ablation_pipe_coarse", "fast", "fast+logtheta", "heldout_geomean"),
    ("ablation_pipe_coarse", "fast", "fast+fourier", "heldout_geomean"),
    ("ablation_pipe_coarse", "fast", "fast+rwf", "heldout_geomean"),
    ("ablation_pipe_coarse", "fast", "fast+rad", "heldout_geomean"),
    ("ablation_pipe_thetafull", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_thetafull_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_thetafour", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_thetafour_seed1", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_thetafour_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_thetasix", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_glass_thetaglass", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_coarse_thetaheight", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_coarse_thetaheight_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+thetares",
     "heldout_geomean"),
    ("ablation_pipe_noisetheta", "fast+lbfgs64+soap+discrepancy2se", "fast+lbfgs64+soap+discrepancy2se+thetares",
     "heldout_above_noise"),
    ("ablation_pipe_noisetheta_seed2", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+thetares", "heldout_above_noise"),
    ("ablation_pipe_thetarad", "fast+lbfgs64+soap+thetares", "fast+lbfgs64+soap+thetares+rad", "heldout_geomean"),
    ("ablation_pipe_noisefit", "fast+lbfgs64+soap", "fast+lbfgs64+soap+discrepancy2se", "heldout_geomean"),
    ("ablation_pipe_noisefit_seed1", "fast+lbfgs64+soap", "fast+lbfgs64+soap+discrepancy2se", "heldout_geomean"),
    ("ablation_pipe_noisefit", "fast+lbfgs64+soap", "fast+lbfgs64+soap+discrepancy", "heldout_geomean"),
    ("ablation_pipe_noisefit_seed1", "fast+lbfgs64+soap", "fast+lbfgs64+soap+discrepancy", "heldout_geomean"),
    ("ablation_pipe_noisefitheight", "fast+lbfgs64+soap", "fast+lbfgs64+soap+discrepancy2se",
     "heldout_above_noise"),
    ("ablation_pipe_coarse_wallsheight", "fast+lbfgs64+soap", "fast+lbfgs64+soap+walls", "heldout_geomean"),
    ("ablation_pipe_coarse_wallsheight_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+walls", "heldout_geomean"),
    ("ablation_pipe_wallsfour", "fast+lbfgs64+soap", "fast+lbfgs64+soap+walls", "heldout_geomean"),
    ("ablation_pipe_wallsfour_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+walls", "heldout_geomean"),
    ("ablation_pipe_glass_wallsglassfour", "fast+lbfgs64+soap", "fast+lbfgs64+soap+walls", "heldout_geomean"),
    ("ablation_pipe_noisewalls", "fast+lbfgs64+soap+discrepancy2se", "fast+lbfgs64+soap+discrepancy2se+walls",
     "heldout_geomean"),
    ("ablation_pipe_noisewalls_seed2", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+walls", "heldout_above_noise"),
    ("ablation_pipe_coarse_mirrorpairs", "fast+lbfgs64+soap", "fast+lbfgs64+soap+mirror", "heldout_geomean"),
    ("ablation_pipe_coarse_noisemirrorpairs", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+mirror", "heldout_above_noise"),
    ("ablation_pipe_coarse_noisemirrorpairs_seed1", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+mirror", "heldout_above_noise"),
    ("ablation_pipe_gradlong", "fast+lbfgs64+soap+thetares", "fast+lbfgs64+soap+thetares+gradnorm",
     "heldout_geomean"),
    ("ablation_pipe_gradlong_seed1", "fast+lbfgs64+soap+thetares", "fast+lbfgs64+soap+thetares+gradnorm",
     "heldout_geomean"),
    ("ablation_pipe_coarse_bandheight", "fast+lbfgs64+soap", "fast+lbfgs64+soap+bandres", "heldout_geomean"),
    ("ablation_pipe_coarse_bandheight_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+bandres", "heldout_geomean"),
    ("ablation_pipe_coarse_kineticwalls", "fast+lbfgs64+soap+walls", "fast+lbfgs64+soap+walls+kineticres",
     "heldout_geomean"),
    ("ablation_pipe_coarse_rootwalls", "fast+lbfgs64+soap+walls", "fast+lbfgs64+soap+walls+rootres",
     "heldout_geomean"),
    ("ablation_pipe_coarse_rootwalls", "fast+lbfgs64+soap+walls", "fast+lbfgs64+soap+walls+unitres",
     "heldout_geomean"),
    ("ablation_pipe_huberfour", "fast+lbfgs64+soap+walls", "fast+lbfgs64+soap+walls+huberres", "heldout_geomean"),
    ("ablation_pipe_huberfour_seed2", "fast+lbfgs64+soap+walls", "fast+lbfgs64+soap+walls+huberres",
     "heldout_geomean"),
    ("ablation_pipe_rowsfour", "fast+lbfgs64+soap", "fast+lbfgs64+soap+rowwarmup", "heldout_geomean"),
    ("ablation_pipe_rowsfour_seed2", "fast+lbfgs64+soap", "fast+lbfgs64+soap+rowwarmup", "heldout_geomean"),
    ("ablation_pipe_coarse_noisemirroreven", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+mirroreven", "heldout_geomean"),
    ("ablation_pipe_noisemirroreven", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+mirroreven", "heldout_geomean"),
    ("ablation_pipe_noiseprobes", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+mirrorprobes", "heldout_geomean"),
    ("ablation_pipe_noiseprobes_seed1", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+mirrorprobes", "heldout_geomean"),
    ("ablation_pipe_noiseweights", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+noiseweights", "heldout_geomean"),
    ("ablation_pipe_noiseweights_seed2", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+noiseweights", "heldout_above_noise"),
    ("ablation_pipe_noisefinish", "fast+lbfgs64+soap+discrepancy2se", "fast+lbfgs64+soap+discrepancy2se+nofinish",
     "heldout_geomean"),
    ("ablation_pipe_noisefinish_seed2", "fast+lbfgs64+soap+discrepancy2se",
     "fast+lbfgs64+soap+discrepancy2se+nofinish", "heldout_above_noise"),
    ("ablation_pipe_coarse_values", "fast", "fast+lr1e-3", "heldout_geomean"),
    ("ablation_pipe_coarse_values_seed1", "fast", "fast+lr1e-3", "heldout_geomean"),
    ("ablation_pipe_coarse_values", "fast", "fast+lr1e-2", "heldout_geomean"),
    ("ablation_pipe_coarse_values_seed1", "fast", "fast+lr1e-2", "heldout_geomean"),
    ("ablation_pipe_coarse_values", "fast", "fast+lr3e-2", "heldout_geomean"),
    ("ablation_pipe_coarse_values_seed1", "fast", "fast+lr3e-2", "heldout_geomean"),
    ("ablation_pipe_noise", "fast+lbfgs64+soap", "fast+lbfgs64+soap+wmin0.1", "heldout_geomean"),
]


@pytest.mark.parametrize("stem, base, method, key", QUOTED, ids=[f"{q[0]}:{q[2]}" for q in QUOTED])
def test_methods_page_quotes_the_ablation_tables(stem, base, method, key):
    quoted = f"{_sig3(_held_out(stem, base, key))} → {_sig3(_held_out(stem, method, key))}"
    assert quoted in prose("methods.md"), f"{stem}: {method} over {base} ({key}) is {quoted}"


#: (table, row, column) of the single figures quoted after an earlier one, "→ x".
QUOTED_AFTER = [
    ("ablation_pipe_noise", "fast+lbfgs64+soap+wmin0.03", "heldout_geomean"),
    ("ablation_pipe_coarse_values", "fast+batch1024", "heldout_geomean"),
    ("ablation_pipe_coarse_values_seed1", "fast+batch1024", "heldout_geomean"),
    ("ablation_pipe_coarse_values", "fast+batch4096", "heldout_geomean"),
    ("ablation_pipe_coarse_values", "fast+warmup2000", "heldout_geomean"),
    ("ablation_pipe_coarse_values_seed1", "fast+warmup2000", "heldout_geomean"),
    ("ablation_pipe_lengthshort", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_lengthlong", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_randomlong", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_fourlong", "fast+lbfgs64+soap", "heldout_geomean"),
    ("ablation_pipe_noiselong_seed2", "fast+lbfgs64+soap+discrepancy2se", "heldout_geomean"),
]


@pytest.mark.parametrize("stem, method, key", QUOTED_AFTER, ids=[f"{q[0]}:{q[1]}" for q in QUOTED_AFTER])
def test_single_quoted_ablation_figures(stem, method, key):
    value = _sig3(_held_out(stem, method, key))
    assert value in prose("methods.md") or value in prose("cost.md"), f"{stem}: {method} {key} is {value}"


#: The training-length pairs of docs/cost.md: (24000-step table, 32000-step table, row, column).
LENGTHS = [
    ("ablation_pipe_lengthshort", "ablation_pipe_lengthlong", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_lengthshort_seed1", "ablation_pipe_lengthlong_seed1", "fast+lbfgs64+soap+thetares",
     "heldout_geomean"),
    ("ablation_pipe_noiseshort", "ablation_pipe_noiselong", "fast+lbfgs64+soap+discrepancy2se", "heldout_geomean"),
    ("ablation_pipe_noiseshort_seed2", "ablation_pipe_noiselong_seed2", "fast+lbfgs64+soap+discrepancy2se",
     "heldout_geomean"),
    ("ablation_pipe_noiseshort_seed2", "ablation_pipe_noiselong_seed2", "fast+lbfgs64+soap+discrepancy2se",
     "heldout_above_noise"),
    ("ablation_pipe_randomshort", "ablation_pipe_randomlong", "fast+lbfgs64+soap+thetares", "heldout_geomean"),
    ("ablation_pipe_fourshort", "ablation_pipe_fourlong", "fast+lbfgs64+soap", "heldout_geomean"),
]


@pytest.mark.parametrize("short, long, method, key", LENGTHS, ids=[f"{q[0]}:{q[3]}" for q in LENGTHS])
def test_cost_page_quotes_the_training_length_tables(short, long, method, key):
    shorter, longer = _held_out(short, method, key), _held_out(long, method, key)
    quoted = f"{_sig3(shorter)} → {_sig3(longer)}"
    assert quoted in prose("cost.md"), f"{short} / {long}: {quoted}"
    if key == "heldout_geomean":
        assert f"{quoted} | {100 * (longer / shorter - 1):.0f} %" in prose("cost.md")
