"""An ablation of the PINN methods of :class:`pinn.recipes.Preset` over the ``fast`` recipe.

::

    python -m experiments.ablation --scene pipe_coarse --out /tmp/abl [--iterations N]
        [--methods logtheta,gradnorm,mirror,lbfgs64] [--combine logtheta+mirror] [--base lbfgs64]
        [--table-dir results/studies/ablation]
    python -m experiments.ablation --summarise --scene pipe_coarse,pipe,pipe_glass
        [--table-dir results/studies/ablation] [--summary results/studies/ablation_pipe.md]

Every row is the ``fast`` preset with the named methods switched on (and the
``--base`` methods in every row, the first row being ``fast`` with only those)
(:data:`pinn.recipes.METHOD_VARIANTS`, and :data:`SETTING_VARIANTS` here), trained for the same number of iterations
(the ``default`` budget's, unless ``--iterations``), the same seed and probe set,
through the ordinary stages: sample, train, score and the held-out probe validation
(:mod:`pipeline.validation`, a second model trained on most of the probes). Each
variant has its own results tree under ``--out``
(``<out>/runs/<row>[_iterations<N>][_noise<r>][_seed<N>]/``, :func:`row_name`) sharing
the scene's reference (``<out>/reference/<scene>.nc``, made first when missing, used
as it is when present), so a rerun skips whatever is up to date. The tables go to
``--table-dir`` (``results/studies/ablation/``, one per group and held-out split);
``--summarise`` writes the page a reader opens, ``results/studies/ablation_pipe.md``.

The verdict: a method "helps" only by what a user would have -- the held-out probe
errors (their geometric mean over u_x, u_z, eps_s, theta_s) -- never by the full-field
L2 against the reference, which is the test-set score and is shown only. Threads: one
(``$GRANULAR_PINN_THREADS`` is set to 1 unless already set), so that the wall times
compare and a second process on the machine is not slowed.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import fractions
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pinn.recipes import DynamicWeight
from pipeline import io, report, stages, validation

#: Relative change of the held-out geometric mean beyond which a row is called a change
#: (one seed: the seed-to-seed spread is not measured here, so smaller changes are not read).
#: One value of ``fast`` changed at a time (the learning rates keep their 100:1 decay),
#: for re-choosing the recipe's own values by held-out probes (``--methods lr1e-3,...``);
#: registered only by the rows that run them (docs/methods.md#the-recipes-own-values).
SETTING_VARIANTS = {
    "lr1e-3": {"learning_rate": 1e-3, "final_learning_rate": 1e-5},
    "lr1e-2": {"learning_rate": 1e-2, "final_learning_rate": 1e-4},
    "lr3e-2": {"learning_rate": 3e-2, "final_learning_rate": 3e-4},
    "batch1024": {"batch_size": 1024},
    "batch4096": {"batch_size": 4096},
    "warmup2000": {"data_warmup": 2000},
    "lbfgs3000": {"polish_iterations": 3000},
    "nofinish": {"polish_iterations": 0},
    "wmin0.1": {"weight": DynamicWeight(w_min=0.1)},
    "wmin0.03": {"weight": DynamicWeight(w_min=0.03)},
    # the Levenberg-Marquardt finish (pinn/gauss_newton.py) in place of L-BFGS, over
    # lbfgs64's float64 draw: 50 steps on a draw renewed every 10, set before any run
    # (issue 51: to be chosen by the reconstruction's residual and held-out rows)
    "lm50": {"polish_method": "gauss_newton", "polish_iterations": 50, "polish_resample": 10},
}
VERDICT_MARGIN = 0.10
COLUMNS = ("method", "iterations", "wall_s", "l2_u_z", "l2_eps_s", "l2_theta_s",
           "heldout_u_x", "heldout_u_z", "heldout_eps_s", "heldout_theta_s", "heldout_geomean",
           "heldout_above_noise", "heldout_noise_z", "final_loss_physics", "final_loss_data", "verdict")
#: The columns only noisy rows have (:func:`pipeline.validation.above_noise`, :func:`noise_z`).
NOISE_COLUMNS = ("heldout_above_noise", "heldout_noise_z")
#: |z| of :func:`pipeline.validation.paired_change` below which noisy probes cannot tell
#: a row from the baseline in a quantity (two standard errors of the probe noise).
NOISE_Z = 2.0
#: Logged steps averaged for the final training losses (the minibatch losses are noisy).
FINAL_LOSS_WINDOW = 20
#: Where the split tables go (one per group and held-out split), and their summary one folder up,
#: the file a reader opens (SPEC section 7).
TABLE_DIR = Path("results/studies/ablation")
SUMMARY = Path("results/studies/ablation_pipe.md")
#: Where the groups' measurements are read (the summary links it).
METHODS_PAGE = Path("docs/methods.md")


def register_budget(methods: tuple[str, ...], iterations: int) -> str:
    """Register (in this process) the budget of one row: ``default`` with ``iterations``,
    no wall-time guard (every row runs every iteration), the preset ``fast+methods`` for
    noisy probes too."""
    from pinn import recipes

    preset = recipes.variant_preset("fast", methods, SETTING_VARIANTS) if methods else recipes.PRESETS["fast"]
    recipes.PRESETS.setdefault(preset.name, preset)
    name = f"ablation{iterations}-{preset.name}"
    recipes.BUDGETS[name] = dataclasses.replace(recipes.BUDGETS["default"], name=name, preset=preset.name,
                                                 iterations=iterations, noisy_preset=None,
                                                 sparse_preset=None)
    return name


def row_case(scene, out: Path, label: str, probes: str) -> stages.Case:
    """The case of one row, under ``out/runs/<label>``, with the shared reference linked in."""
    return stages.linked_case(scene, out / "runs" / label, probes, out / "reference" / f"{scene.name}.nc")


def row_name(label: str, iterations: int, seed: int, noise: float) -> str:
    """A row's directory under ``<out>/runs``: its methods, its length where it is not the
    default budget's (so that ablations of one method at two lengths in one ``--out``
    never train over each other's rows), its noise and its seed."""
    from pinn.recipes import BUDGETS

    length = "" if iterations == BUDGETS["default"].iterations else f"_iterations{iterations}"
    return label + length + stages.variant_name(seed, noise)


def final_losses(model_path: Path) -> tuple[float, float]:
    """Unweighted physics sum and data loss, averaged over the last logged steps."""
    from pinn.losses import PHYSICS_TERMS
    from pipeline.figures import read_history

    history = read_history(model_path)
    physics = sum(np.asarray(history[name], dtype=float) for name in PHYSICS_TERMS)
    data = np.asarray(history["loss_data"], dtype=float)
    return float(physics[-FINAL_LOSS_WINDOW:].mean()), float(data[-FINAL_LOSS_WINDOW:].mean())


def run_row(scene, out: Path, methods: tuple[str, ...], iterations: int, probes: str, seed: int,
            split: str = "points", noise: float = 0.0, held_out_only: bool = False) -> dict:
    """One row: the full-probe model (trained, scored) and the validation model; with
    ``held_out_only`` the validation model alone (its wall time in ``wall_s``, the
    full-field and final-loss columns None)."""
    label = "+".join(("fast", *methods))
    budget = register_budget(methods, iterations)
    case = row_case(scene, out, row_name(label, iterations, seed, noise), probes)
    stages.stage_sample(case, seed=seed, noise=noise)
    if not held_out_only:
        stages.stage_train(case, budget=budget, progress=True)
        stages.stage_score(case)
    stages.stage_validate(case, budget=budget, seed=seed, progress=True, split=split)
    validated = json.loads(case.validation_path.read_text())
    held = validated["held_out_l2"]
    if held_out_only:
        full = {"iterations": validated["iterations"], "wall_s": validated["wall_s"],
                **{f"l2_{q}": None for q in ("u_z", "eps_s", "theta_s")},
                "final_loss_physics": None, "final_loss_data": None}
    else:
        scores = json.loads(case.scores_path.read_text())
        physics, data = final_losses(case.model_path)
        full = {"iterations": scores["iterations"], "wall_s": scores["wall_s"],
                **{f"l2_{q}": scores["full_field"][q] for q in ("u_z", "eps_s", "theta_s")},
                "final_loss_physics": physics, "final_loss_data": data}
    row = {"method": label, **full, **{f"heldout_{q}": held[q] for q in ("u_x", "u_z", "eps_s", "theta_s")},
           "_split": (validated["split"]["fit"], validated["split"]["held_out"])}
    row["heldout_geomean"] = validation.geometric_mean({q: held[q] for q in validation.QUANTITIES})
    if noise:
        row["heldout_above_noise"] = validation.geometric_mean(
            validation.above_noise({q: held[q] for q in validation.QUANTITIES}, noise))
        row["_held_out"] = held_out_values(case, noise)
    return row


def held_out_values(case: stages.Case, noise: float) -> dict:
    """The validation model's predictions and the measured values at the held-out probes
    (for :func:`noise_z`), with the noise level they carry."""
    from pipeline.train_stage import RECONSTRUCTION_FILE

    indices = np.asarray(json.loads(case.validation_path.read_text())["split"]["held_out_indices"], dtype=int)
    probes = io.open_dataset(case.probes_path)
    predicted = validation.held_out_predictions(
        io.open_dataset(case.run_dir / "validation" / RECONSTRUCTION_FILE), probes, indices)
    return {"indices": indices, "noise": noise, "predicted": predicted,
            "measured": {q: probes[q].values[indices].astype(np.float64) for q in validation.QUANTITIES}}


def noise_z(base: dict, row: dict) -> dict[str, float] | None:
    """Per quantity, the row's held-out error change over the baseline's in standard
    errors of the probe noise (:func:`pipeline.validation.paired_change`); None unless
    both rows hold the same noisy held-out probes."""
    first, second = base.get("_held_out"), row.get("_held_out")
    if (first is None or second is None or not np.array_equal(first["indices"], second["indices"])
            or any(not np.array_equal(first["measured"][q], second["measured"][q]) for q in validation.QUANTITIES)):
        return None
    z = {q: validation.paired_change(first["predicted"][q], second["predicted"][q], first["measured"][q],
                                     first["noise"]) for q in validation.QUANTITIES}
    return {q: value for q, value in z.items() if value is not None}


def z_text(z: dict[str, float]) -> str:
    return " / ".join(f"{q} {value:+.1f}" for q, value in z.items())


def variant_list(base: str, methods: str, combine: list[str]) -> list[tuple[str, ...]]:
    """The rows' method tuples: ``base`` ("a+b") alone first (the baseline), then base
    plus each of ``methods`` ("m1,m2"), then base plus each ``combine`` ("m1+m2")."""
    base_methods = tuple(m for m in base.split("+") if m)
    return ([base_methods] + [base_methods + (m,) for m in methods.split(",") if m]
            + [base_methods + tuple(c.split("+")) for c in combine])


def judged_by(rows) -> str:
    """The held-out figure the verdicts read: ``heldout_above_noise`` (the held-out L2
    with the probes' noise taken out, :func:`pipeline.validation.above_noise`) when the
    rows have noisy probes and the baseline has that figure, else ``heldout_geomean``.
    (At 5 % noise every raw held-out L2 sits near 0.05 whatever the model, so the raw
    geometric mean moves a few per cent where the errors move twofold.)"""
    return "heldout_above_noise" if rows[0].get("heldout_above_noise") is not None else "heldout_geomean"


def _change(value: float | None, base: float, raw_change: float) -> tuple[float | None, str]:
    """The relative change of ``value`` over ``base`` and its text; for a value lost in
    the probe noise (None), no change and the raw change's text."""
    if value is None:
        return None, f"below the probe noise, raw {100 * raw_change:+.0f} %"
    change = value / base - 1.0
    return change, f"{100 * change:+.0f} %"


def verdict(value: float | None, base: float, raw_change: float) -> str:
    """"helps" / "hurts" / "no clear change" for a change of ``value`` over ``base``;
    a value lost in the probe noise (None) is named so, with the raw change beside it."""
    change, size = _change(value, base, raw_change)
    if change is None:
        return f"below the probe noise (raw {100 * raw_change:+.0f} %)"
    word = "helps" if change < -VERDICT_MARGIN else "hurts" if change > VERDICT_MARGIN else "no clear change"
    return f"{word} ({size})"


def noisy_verdict(value: float | None, base: float, raw_change: float, z: dict[str, float],
                  note: str = "") -> str:
    """The verdict of a noisy row: its direction from the paired z-scores (:func:`noise_z`:
    "helps" where some quantity's held-out error fell by more than :data:`NOISE_Z`
    standard errors of the probe noise and none rose by as much, "hurts" the other way,
    "mixed" for both, "not resolved" for neither), its size from :func:`_change`, then
    ``note``; a resolved change inside the margin is "no clear change"."""
    change, size = _change(value, base, raw_change)
    size += note
    better = any(v < -NOISE_Z for v in z.values())
    worse = any(v > NOISE_Z for v in z.values())
    if better == worse:
        return f"{'mixed' if better else 'not resolved by the noisy probes'} ({size})"
    if change is not None and abs(change) <= VERDICT_MARGIN:
        return f"no clear change ({size})"
    return f"{'helps' if better else 'hurts'} ({size})"


def verdicts(rows: list[dict]) -> None:
    """The verdict of each row against the first (the baseline), by the held-out figure
    of :func:`judged_by` alone; for noisy rows whose held-out predictions pair with the
    baseline's, :func:`noisy_verdict` (column ``heldout_noise_z``)."""
    key = judged_by(rows)
    rows[0]["verdict"] = "baseline"
    for row in rows[1:]:
        raw_change = row["heldout_geomean"] / rows[0]["heldout_geomean"] - 1.0
        z = noise_z(rows[0], row)
        if z:
            row["heldout_noise_z"] = z_text(z)
            row["verdict"] = noisy_verdict(row.get(key), rows[0][key], raw_change, z)
        else:
            row["verdict"] = verdict(row.get(key), rows[0][key], raw_change)


def _commit() -> str:
    """The commit of the code, and whether the package or this driver (experiments/, which
    :data:`pipeline.report.CODE_PATHS` leaves out) has uncommitted changes."""
    head, changed = report.code_state()
    if head is None:
        return "unknown"
    try:
        driver = subprocess.run(["git", "status", "--porcelain", "--", "experiments"], capture_output=True,
                                text=True, timeout=5, cwd=Path(__file__).resolve().parent.parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        driver = ""
    return head + (" with uncommitted changes" if changed or driver else "")


def split_words(rows: list[dict]) -> str:
    """How many probes the rows' validation model fitted and how many it was scored on."""
    splits = {row["_split"] for row in rows if "_split" in row}
    if len(splits) != 1:
        return "a model trained on most of the probes, scored on the others"
    (fit, held_out), = splits
    held = fractions.Fraction(held_out, fit + held_out)
    return f"a model trained on {1 - held} of the probes, scored on the other {held}"


def write_tables(rows: list[dict], directory: Path, scene: str, command: str, iterations: int,
                 probes: str, seed: int, label: str = "", noise: float = 0.0,
                 held_out_only: bool = False) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    stem = f"ablation_{scene}" + (f"_{label}" if label else "") + (f"_seed{seed}" if seed else "")
    csv_path = directory / f"{stem}.csv"
    columns = COLUMNS if noise else tuple(c for c in COLUMNS if c not in NOISE_COLUMNS)
    with open(csv_path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({key: row.get(key) for key in columns})

    def cell(value):
        if isinstance(value, float):
            return f"{value:.0f}" if value >= 100 else f"{value:.3g}"
        return "n/a" if value is None else str(value)

    lines = [
        f"# Ablation of the PINN methods over the `fast` preset, scene `{scene}`",
        "",
        f"Probes `{probes}`" + (f" with relative noise {noise:g} (held-out probes noisy too)" if noise else "")
        + f", seed {seed}, {iterations} iterations per row (the same for every row), "
        f"{_torch_threads()}; machine: {stages.machine_description()}; code: {_commit()}.",
        "",
        f"Command: `{command}`",
        "",
        f"**Verdict column decided by `{judged_by(rows)}` only** (geometric mean of the held-out probe L2 "
        f"errors of u_x, u_z, eps_s, theta_s: {split_words(rows)}; `validation.json`"
        + ("; `heldout_above_noise`: the same with the probes' own noise taken out, "
           "pipeline.validation.above_noise; with noisy probes the direction of a "
           "verdict also needs some quantity's held-out error to change by more than "
           f"{NOISE_Z:g} standard errors of the probe noise, `heldout_noise_z`, "
           "pipeline.validation.paired_change" if noise else "")
        + f"), against the first row, with a margin of {100 * VERDICT_MARGIN:.0f} % "
        "(one seed: the seed-to-seed spread is not measured). The training losses (`final_loss_*`, "
        f"unweighted, mean of the last {FINAL_LOSS_WINDOW} logged steps of the full-probe model) are shown "
        "beside it. The full-field L2 columns (`l2_*`, `scores.json`) are the test-set score against the "
        "reference: reported, never used to judge. `--seed` sets the held-out split and the validation "
        "model's seed; the full-probe model (scores.json, `final_loss_*`) is the training stage's, seed 0."
        + (" `--held-out-only`: no full-probe model was trained (with `--seed` N > 0 it is the seed-0 "
           "table's), so the `l2_*` and `final_loss_*` columns are n/a and `wall_s` is the validation "
           "model's."
           if held_out_only else ""),
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    lines += ["| " + " | ".join(cell(row.get(key)) for key in columns) + " |" for row in rows]
    md_path = directory / f"{stem}.md"
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def read_table(path: Path) -> dict[str, dict]:
    """method -> row of one ablation CSV (numbers as floats, blanks as None)."""
    rows = {}
    with open(path, newline="") as stream:
        for row in csv.DictReader(stream):
            rows[row["method"]] = {key: (value if key in ("method", "verdict", "heldout_noise_z") else
                                         float(value) if value not in ("", None) else None)
                                   for key, value in row.items()}
    return rows


#: What each group of split tables holds, by its ``--label`` ("" for the methods): one line,
#: the summary's heading; what each measured and how it reads is in docs/methods.md.
GROUPS = {
    "values": "The `fast` recipe's own values, one changed at a time (learning rate, minibatch, data warm-up).",
    "": "The methods of the PINN-accuracy issue over `fast`, alone or combined (`mirror`: see `mirrorpairs`).",
    "full": "80 x 560 grid (`pipe`): `fast+lbfgs64` and it with one more method or value, 24000 iterations.",
    "fullheight": "As `full`, judged by the height split.",
    "noise": "heights8 at 5 % probe noise: the data weight's sigmoid ending lower, 24000 iterations.",
    "noisefit": "heights8 at 5 % probe noise: the discrepancy principle (`discrepancy`, `discrepancy2se`).",
    "noisefitheight": "As `noisefit`, judged by the height split.",
    "mirrorpairs": "Exact mirror symmetry (`mirror`), judged by the mirror-pairs split.",
    "noisemirrorpairs": "As `mirrorpairs` at 5 % probe noise, over the noisy recipe.",
    "mirroreven": "As `mirrorpairs`, the one-pass mirror (`mirroreven`).",
    "noisemirroreven": "As `noisemirrorpairs`, the one-pass mirror (`mirroreven`).",
    "twoheights": "heights2: `mirroreven`, `bandres`, `walls` over `fast+lbfgs64+soap`, the pairs split (shown only).",
    "bandheight": "heights8: the z-band residual scale (`bandres`) over `fast+lbfgs64+soap`, the height split.",
    "wallsheight": "As `bandheight`, the wall conditions as residuals (`walls`).",
    "thetaheight": "As `bandheight`, the energy residual over the network's own theta_s (`thetares`).",
    "thetatwo": "As `twoheights` (shown only): `thetares`, alone and with `walls`.",
    "thetafull": "80 x 560 grid (`pipe`), heights8: `thetares` over `fast+lbfgs64+soap`, the height split.",
    "kineticheight": "As `bandheight`, the energy residual over eps_s sqrt(theta_s) (`kineticres`).",
    "kinetictwo": "As `thetatwo`, the energy residual over eps_s sqrt(theta_s) (`kineticres`).",
    "noiseband": "As `noisefit`, the banded rule `discrepancy2se` alone.",
    "noisetheta": "80 x 560 grid at 5 % probe noise: `thetares` over the noisy recipe, the height split.",
    "thetaglass": "As `thetafull`, on `pipe_glass`.",
    "thetafour": "As `thetafull`, from heights4.",
    "thetasix": "As `thetafour`, from heights6.",
    "lengthshort": "`fast+lbfgs64+soap+thetares`, heights8, the height split, `--held-out-only`: 24000 iterations.",
    "lengthlong": "As `lengthshort`, 32000 iterations.",
    "randomshort": "As `lengthshort` from random640, the points split.",
    "randomlong": "As `randomshort`, 32000 iterations.",
    "fourshort": "As `lengthshort` from heights4, over the sparse layouts' recipe (`fast+lbfgs64+soap`).",
    "fourlong": "As `fourshort`, 32000 iterations.",
    "noiseshort": "As `lengthshort` at 5 % probe noise, over the noisy recipe.",
    "noiselong": "As `noiseshort`, 32000 iterations (judged raw: `heldout_geomean`).",
    "rowsfour": "As `thetafour` over `fast+lbfgs64+soap`, the warm-up also fitting the rows in z (`rowwarmup`).",
    "thetarad": "As `thetafull`, residual-adaptive collocation draws (`rad`) over the recipe with `thetares`.",
    "noiseprobes": "80 x 560 grid at 5 % noise, the pairs split: each probe averaged with its twin (`mirrorprobes`).",
    "noisewalls": "As `noiselong`, the wall conditions as residuals (`walls`).",
    "gradlong": "As `lengthlong`, the losses balanced by their gradient norms (`gradnorm`).",
    "noisefinish": "As `noiselong`, without the L-BFGS finish (`nofinish`).",
    "noiseweights": "As `noiselong`, each probe's misfit over its own noise variance (`noiseweights`).",
    "wallsfour": "As `fourlong`, the wall conditions as residuals (`walls`).",
    "wallsglassfour": "As `wallsfour`, on `pipe_glass`.",
    "huberfour": "As `wallsfour`, each residual under the pseudo-Huber loss (`huberres`).",
    "rowswalls": "As `huberfour`, the data warm-up also fitting the rows interpolated in z (`rowwarmup`).",
    "kineticwalls": "As `kinetictwo`, over the recipe with the walls (`fast+lbfgs64+soap+walls`).",
    "rootwalls": "As `kineticwalls`, the residuals' gradients rescaled per equation (`rootres`, `unitres`).",
}


def _torch_threads() -> str:
    """The trainings' torch threads as the table states them ($GRANULAR_PINN_THREADS, which
    :func:`main` sets to 1 unless it is already set)."""
    threads = os.environ.get("GRANULAR_PINN_THREADS", "1")
    return "one torch thread" if threads == "1" else f"{threads} torch threads ($GRANULAR_PINN_THREADS)"


def split_tables(directory: Path, scene: str, others: tuple[str, ...] = ()) -> dict[str, dict[int, dict]]:
    """label -> held-out split -> table, from ``ablation_<scene>[_<label>][_seed<N>].csv``;
    the tables of the scenes ``others`` whose names extend this one (``pipe_coarse``
    beside ``pipe``) are theirs, not a label of this scene's."""
    pattern = re.compile(re.escape(f"ablation_{scene}") + r"(?:_(?P<label>(?!seed)[a-z]+))?(?:_seed(?P<seed>[0-9]+))?")
    theirs = [f"ablation_{other}" for other in others if other != scene and other.startswith(scene)]
    groups: dict[str, dict[int, dict]] = {}
    for path in sorted(directory.glob(f"ablation_{scene}*.csv")):
        match = pattern.fullmatch(path.stem)
        if match and not any(path.stem == stem or path.stem.startswith(stem + "_") for stem in theirs):
            groups.setdefault(match["label"] or "", {})[int(match["seed"] or 0)] = read_table(path)
    return groups


def group_lines(tables: dict[int, dict], stem: str, folder: str = ".") -> list[str]:
    """One group's rows side by side over the splits, judged by the held-out errors;
    ``folder``: where the split tables lie, relative to the summary (its links)."""
    splits = sorted(tables)
    methods = list(tables[splits[0]]) + [m for split in splits[1:] for m in tables[split]
                                         if m not in tables[splits[0]]]
    base = methods[0]
    key = ("heldout_above_noise" if all(judged_by([tables[split][base]]) == "heldout_above_noise"
                                        for split in splits if base in tables[split]) else "heldout_geomean")

    def over(method, measured, key=key):
        return validation.geometric_mean({split: tables[split][method].get(key) for split in measured})

    def cell(value):
        return "n/a" if value is None else f"{value:.0f}" if value >= 100 else f"{value:.3g}"

    names = [f"{stem}{'' if split == 0 else f'_seed{split}'}.md" for split in splits]
    lines = ["Split tables: " + ", ".join(f"[`{name}`]({(Path(folder) / name).as_posix()})" for name in names)
             + ".", "",
             "| method | wall_s | l2_u_z | l2_eps_s | l2_theta_s | "
             + " | ".join(f"heldout split {split}" for split in splits) + " | both | verdict |",
             "|" + "---|" * (7 + len(splits))]
    for method in methods:
        measured = [split for split in splits if method in tables[split] and base in tables[split]]
        if not measured:
            continue
        first = tables[measured[0]][method]
        both = over(method, measured)
        raw = over(method, measured, "heldout_geomean") / over(base, measured, "heldout_geomean") - 1.0
        z = combined_z([tables[split][method].get("heldout_noise_z") for split in measured])
        if method == base:
            said = "baseline"
        elif z:
            # noisy splits: the direction from their z-scores, combined
            said = noisy_verdict(both, over(base, measured), raw, z, note=f"; z {z_text(z)}")
        elif both is None:
            said = verdict(None, 1.0, raw)
        else:
            change = both / over(base, measured) - 1.0
            each = [over(method, [split]) / over(base, [split]) - 1.0 for split in measured]
            said = (f"mixed ({100 * change:+.0f} %)" if max(each) > VERDICT_MARGIN and min(each) < -VERDICT_MARGIN
                    else verdict(both, over(base, measured), 0.0))
        held = [cell(tables[split][method].get(key)) if method in tables[split] else "not run" for split in splits]
        lines.append(f"| {method} | " + " | ".join(cell(first.get(column)) for column in
                                                    ("wall_s", "l2_u_z", "l2_eps_s", "l2_theta_s"))
                     + " | " + " | ".join(held) + f" | {cell(both)} | {said} |")
    if key != "heldout_geomean":
        lines += ["", f"Judged by `{key}`: the held-out L2 with the probes' own noise taken out "
                      "(pipeline.validation.above_noise); a direction only where the noisy probes resolve it: "
                      f"some quantity's z beyond {NOISE_Z:g} (pipeline.validation.paired_change, the splits' "
                      "z-scores combined as sum / sqrt(splits), each split an independent noise draw)."]
    return lines


def combined_z(texts: list[str | None]) -> dict[str, float] | None:
    """Stouffer's combination, sum z / sqrt(k), of the splits' ``heldout_noise_z``
    (:func:`z_text`) per quantity; None unless every split has one. The splits draw
    their probe noise and their held-out points independently (``--seed``)."""
    if not texts or any(not text for text in texts):
        return None
    per_split = [{name: float(value) for name, value in (part.split() for part in text.split(" / "))}
                 for text in texts]
    names = [name for name in per_split[0] if all(name in z for z in per_split)]
    return {name: sum(z[name] for z in per_split) / len(per_split) ** 0.5 for name in names}


def summarise(directory: Path, scenes: str | tuple[str, ...], out: Path) -> Path:
    """``out`` (``ablation_pipe.md``, SPEC section 7): for each of ``scenes`` in turn, every
    group of its split tables (:func:`split_tables`), each row over the splits that
    measured it, judged by the geometric mean of its held-out geometric means against the
    group's first row over the same splits; each group links its split tables in ``directory``."""
    scenes = (scenes,) if isinstance(scenes, str) else tuple(scenes)
    folder = os.path.relpath(directory, out.parent)
    by_scene = {scene: split_tables(directory, scene, scenes) for scene in scenes}
    missing = [scene for scene, groups in by_scene.items() if not groups]
    if missing:
        raise SystemExit(f"{directory / f'ablation_{missing[0]}.csv'}: not found; run the ablation first")
    lines = [
        f"# Ablation of the PINN recipe and methods, scene{'s' if len(scenes) > 1 else ''} "
        + ", ".join(f"`{scene}`" for scene in scenes), "",
        "Rows measured by `python -m experiments.ablation` (one table per held-out split, `--seed`), "
        "summarised by `python -m experiments.ablation --summarise`. Each row is the group's first row with "
        "the named methods or values changed, the same iterations and seed. `heldout split N` is the "
        "geometric mean over u_x, u_z, eps_s, theta_s of the held-out probe L2 of a model trained on the "
        "other probes (for heights8 7/8 of them; each group's own table says how many); `both` is the "
        "geometric mean over the splits that measured the row, and "
        "the verdict compares it with the first row's over the same splits, at a "
        f"{100 * VERDICT_MARGIN:.0f} % margin; \"mixed\": one split better and another worse, each beyond "
        "the margin (the change is then not read as either). The full-field L2 (`l2_*`, the full-probe model) is the "
        "test-set score: shown, never used to choose. What each group measured, and how it reads: "
        f"[`docs/methods.md`]({Path(os.path.relpath(METHODS_PAGE, out.parent)).as_posix()}).", ""]
    for scene, groups in by_scene.items():
        for label in sorted(groups, key=lambda name: (name not in GROUPS, list(GROUPS).index(name)
                                                      if name in GROUPS else 0, name)):
            stem = f"ablation_{scene}" + (f"_{label}" if label else "")
            title = GROUPS.get(label, f"Group `{label}`.")
            heading = title if len(scenes) == 1 else f"`{scene}`: {title}"
            lines += [f"## {heading}", ""] + group_lines(groups[label], stem, folder) + [""]
    out.write_text("\n".join(lines).rstrip() + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    from pinn.recipes import BUDGETS, METHOD_VARIANTS

    parser = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="pipe_coarse")
    parser.add_argument("--out", type=Path, help="results tree of the runs (required unless --summarise)")
    parser.add_argument("--probes", default="heights8")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.0,
                        help="relative probe noise of every row (pipeline run sample --noise); the held-out "
                             "probes are noisy too, as a user's would be; wants its own --label")
    parser.add_argument("--iterations", type=int, default=BUDGETS["default"].iterations)
    parser.add_argument("--methods", default=",".join(METHOD_VARIANTS),
                        help="comma-separated methods, each a row alone")
    parser.add_argument("--base", default="",
                        help="methods every row has, joined by + (e.g. lbfgs64: the rows are the current "
                             "recipe and the recipe plus each method); default: none, the plain fast preset")
    parser.add_argument("--split", choices=validation.SPLITS, default="points",
                        help="the held-out split that judges the rows (pipeline.validation); a split "
                             "other than the default wants its own --out and --label")
    parser.add_argument("--combine", action="append", default=[],
                        help="a row with several methods on, e.g. logtheta+mirror (repeatable)")
    parser.add_argument("--table-dir", type=Path, default=TABLE_DIR, help=f"the split tables (default: {TABLE_DIR})")
    parser.add_argument("--summary", type=Path, default=SUMMARY,
                        help=f"the summary --summarise writes (default: {SUMMARY})")
    parser.add_argument("--label", default="",
                        help="a group name for the tables: ablation_<scene>_<label>[_seed<N>]")
    parser.add_argument("--held-out-only", action="store_true",
                        help="train only each row's validation model, not its full-probe model (which "
                             "--seed does not change: the seed-0 table has it); no l2_* or final_loss_* "
                             "columns")
    parser.add_argument("--summarise", action="store_true",
                        help="only write --summary from the split tables of --scene "
                             "(several, comma-separated: one part each)")
    args = parser.parse_args(argv)
    if not re.fullmatch(r"(?!seed)[a-z]*", args.label):
        parser.error(f"--label {args.label}: lower-case letters only, not starting with 'seed'")
    if args.summarise:
        scenes = tuple(args.scene.split(","))
        print(f"ablation: wrote {summarise(args.table_dir, scenes, args.summary)}")
        return 0
    if args.out is None:
        parser.error("--out is required")
    os.environ.setdefault("GRANULAR_PINN_THREADS", "1")

    from cfd.scene import load_scene

    scene = load_scene(args.scene)
    base = stages.Case(scene, args.out, args.probes)
    if not base.reference_path.is_file():
        # an existing reference is used as it is: the rows compare with each other, and a
        # solver change since it was made must not re-run the CFD in the middle of a study
        stages.stage_reference(base, resume=False, progress=True)
    variants = variant_list(args.base, args.methods, args.combine)
    for variant in variants:
        unknown = [m for m in variant if m not in METHOD_VARIANTS and m not in SETTING_VARIANTS]
        if unknown:
            raise SystemExit(f"unknown method(s) {unknown}; known: "
                             f"{', '.join([*METHOD_VARIANTS, *SETTING_VARIANTS])}")
    if args.split == "points" and any(METHOD_VARIANTS.get(m, {}).get("mirror") for v in variants for m in v):
        print("ablation: a mirror row judged by the points split predicts many held-out probes from their "
              "measured twins (pipeline.validation.holdout_mirror_pairs); --split pairs compares it fairly",
              file=sys.stderr)
    # the runs' directory is this machine's; the table names the commit instead
    command = "python -m experiments.ablation " + " ".join(
        [f"--scene {args.scene}", "--out DIR", f"--probes {args.probes}", f"--seed {args.seed}"]
        + ([f"--noise {args.noise:g}"] if args.noise else [])
        + [f"--iterations {args.iterations}", f"--methods {args.methods}"]
        + ([f"--base {args.base}"] if args.base else []) + ([f"--split {args.split}"] if args.split != "points" else [])
        + [f"--combine {c}" for c in args.combine] + ([f"--label {args.label}"] if args.label else [])
        + (["--held-out-only"] if args.held_out_only else []))
    rows = []
    for variant in variants:
        started = time.perf_counter()
        rows.append(run_row(scene, args.out, variant, args.iterations, args.probes, args.seed, args.split,
                            args.noise, args.held_out_only))
        print(f"ablation: {rows[-1]['method']} done in {time.perf_counter() - started:.0f} s: "
              f"held-out geomean {rows[-1]['heldout_geomean']:.3g}", flush=True)
        verdicts(rows)
        write_tables(rows, args.table_dir, scene.name, command, args.iterations, args.probes, args.seed, args.label,
                     args.noise, args.held_out_only)
    for path in write_tables(rows, args.table_dir, scene.name, command, args.iterations, args.probes, args.seed,
                             args.label, args.noise, args.held_out_only):
        print(f"ablation: wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
