"""An ablation of the PINN methods of :class:`pinn.training.Preset` over the ``fast`` recipe.

::

    python -m pipeline.ablation --scene pipe_coarse --out /tmp/abl [--iterations N]
        [--methods logtheta,gradnorm,mirror,lbfgs64] [--combine logtheta+mirror] [--base lbfgs64]
        [--table-dir results/studies]

Every row is the ``fast`` preset with the named methods switched on (and the
``--base`` methods in every row, the first row being ``fast`` with only those)
(:data:`pinn.training.METHOD_VARIANTS`), trained for the same number of iterations
(the ``default`` budget's, unless ``--iterations``), the same seed and probe set,
through the ordinary stages: sample, train, score and the held-out probe validation
(:mod:`pipeline.validation`, a second model trained on most of the probes). Each
variant has its own results tree under ``--out``
(``<out>/runs/<row>[_iterations<N>][_noise<r>][_seed<N>]/``, :func:`row_name`) sharing
the scene's reference (``<out>/reference/<scene>.nc``, made first when missing, used
as it is when present), so a rerun skips whatever is up to date.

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
import sys
import time
from pathlib import Path

import numpy as np

from pipeline import io, report, stages, validation

#: Relative change of the held-out geometric mean beyond which a row is called a change
#: (one seed: the seed-to-seed spread is not measured here, so smaller changes are not read).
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


def register_budget(methods: tuple[str, ...], iterations: int) -> str:
    """Register (in this process) the budget of one row: ``default`` with ``iterations``,
    no wall-time guard (every row runs every iteration), the preset ``fast+methods`` for
    noisy probes too."""
    from pinn import training

    preset = training.variant_preset("fast", methods) if methods else training.PRESETS["fast"]
    training.PRESETS.setdefault(preset.name, preset)
    name = f"ablation{iterations}-{preset.name}"
    training.BUDGETS[name] = dataclasses.replace(training.BUDGETS["default"], name=name, preset=preset.name,
                                                 iterations=iterations, max_wall_s=None, noisy_preset=None,
                                                 sparse_preset=None)
    return name


def row_case(scene, out: Path, label: str, probes: str) -> stages.Case:
    """The case of one row, under ``out/runs/<label>``, with the shared reference linked in."""
    return stages.linked_case(scene, out / "runs" / label, probes, out / "reference" / f"{scene.name}.nc")


def row_name(label: str, iterations: int, seed: int, noise: float) -> str:
    """A row's directory under ``<out>/runs``: its methods, its length where it is not the
    default budget's (so that ablations of one method at two lengths in one ``--out``
    never train over each other's rows), its noise and its seed."""
    from pinn.training import BUDGETS

    length = "" if iterations == BUDGETS["default"].iterations else f"_iterations{iterations}"
    return label + length + stages.variant_name(seed, noise)


def final_losses(model_path: Path) -> tuple[float, float]:
    """Unweighted physics sum and data loss, averaged over the last logged steps."""
    from pinn.training import PHYSICS_TERMS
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
    head, changed = report.code_state()
    if head is None:
        return "unknown"
    return head + (" with uncommitted changes" if changed else "")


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


#: What each group of split tables holds, by its ``--label`` ("" for the methods).
GROUPS = {
    "values": "The `fast` recipe's own values, one changed at a time (learning rate with its 100:1 decay, "
              "minibatch, data warm-up), over `fast` as it was before this choice.",
    "": "The methods of the PINN-accuracy issue, each alone or combined, over `fast` as it is now. The rows "
        "with `mirror` were judged by the points split, which lets a mirror-symmetric network predict most "
        "held-out probes from their measured twins (the split favours it); `mirrorpairs` below judges it "
        "fairly.",
    "full": "On the paper's 80 x 560 grid (scene `pipe`): `fast+lbfgs64`, the `default` budget's recipe "
            "until this table chose SOAP over it, and it with one more method or value, 24000 iterations.",
    "fullheight": "As `full`, judged by the height split (`--split height`: the validation model never sees "
                  "one interior probe height, and is scored on it).",
    "noise": "heights8 with 5 % relative probe noise (`--noise 0.05`; the held-out probes are noisy too, "
             "so each held-out L2 carries the noise itself, about 0.05): the end of the data weight's "
             "sigmoid lowered, over the `default` budget's recipe, 24000 iterations.",
    "noisefit": "heights8 with 5 % relative probe noise, as `noise`: the discrepancy principle (no data term "
                "fitted below the probes' own noise, `discrepancy`) over the `default` budget's recipe, "
                "24000 iterations; judged with the probes' own noise taken out of the held-out L2 "
                "(`heldout_above_noise`), a direction only where the noisy probes resolve it "
                "(`heldout_noise_z`, two standard errors of the probe noise). `discrepancy2se` holds each "
                "factor while its misfit lies within two standard errors of the floor's own scatter.",
    "noisefitheight": "As `noisefit`, judged by the height split (`--split height`: the validation model "
                      "never sees one interior probe height, and is scored on its noisy probes).",
    "mirrorpairs": "Exact mirror symmetry (`mirror`) over the `default` budget's recipe, judged by the "
                   "mirror-pairs split (`--split pairs`: both probes of each held-out mirror pair about x = 0 "
                   "held out, so that no network can predict a held-out probe from its measured twin).",
    "noisemirrorpairs": "As `mirrorpairs`, heights8 with 5 % relative probe noise over the noisy recipe "
                        "(`fast+lbfgs64+soap+discrepancy2se`), judged as `noisefit` (the probes' own noise "
                        "taken out, a direction only where the noisy probes resolve it).",
    "mirroreven": "As `mirrorpairs`, the one-pass mirror (`mirroreven`: the network of the folded input "
                  "(2 s_x^2 - 1, s_z), u_x = s_x N_0) in place of the two-pass average (`mirror`, "
                  "whose rows are in `mirrorpairs`).",
    "noisemirroreven": "As `noisemirrorpairs`, the one-pass mirror (`mirroreven`) over the noisy recipe.",
    "twoheights": "heights2 (the paper's two probe heights), noise-free: the one-pass mirror (`mirroreven`), "
                  "the z-band residual scale (`bandres`) and the scene's wall conditions as residuals "
                  "(`walls`) over the noise-free recipe (`fast+lbfgs64+soap`), "
                  "judged by the pairs split. Its held-out probes lie on the two supervised rows, so no "
                  "split sees the development between them: the full field there is shown, never used.",
    "bandheight": "heights8, noise-free: each equation's residual over its z-band's own terms (`bandres`, 16 "
                  "bands of equal height) over the noise-free recipe (`fast+lbfgs64+soap`), judged by the "
                  "height split, seeds 0 and 2 (held out z = 0.11325 m in the entry region and 0.42225 m in "
                  "the widest gap of the developed flow; both named before any run).",
    "wallsheight": "As `bandheight`, the scene's wall conditions as residuals (`walls`: no slip and adiabatic "
                   "walls for `pipe_coarse`; beyond the paper, whose problem has no boundary conditions).",
    "thetaheight": "As `bandheight`, the energy residual over the network's own granular temperature at each "
                   "point (`thetares`; the other equations keep the global scale).",
    "thetatwo": "As `twoheights` (shown only: its held-out probes lie on the two supervised rows), the "
                "energy residual over the network's own temperature (`thetares`), alone and with the "
                "scene's wall conditions (`walls+thetares`).",
    "thetafull": "On the paper's 80 x 560 grid (scene `pipe`), heights8, noise-free: the energy residual over "
                 "the network's own temperature (`thetares`) over the noise-free recipe (`fast+lbfgs64+soap`), "
                 "24000 iterations, judged by the height split, seeds 0 and 2 (z = 0.11325 m and 0.42225 m "
                 "held out, as `bandheight`).",
    "kineticheight": "As `bandheight`, the energy residual over the network's own eps_s sqrt(theta_s) at each "
                     "point (`kineticres`; the other equations keep the global scale).",
    "kinetictwo": "As `thetatwo`, the energy residual over the network's own eps_s sqrt(theta_s) "
                  "(`kineticres`).",
    "noiseband": "As `noisefit`, the banded rule `discrepancy2se` alone over the recipe (the plain rule's "
                 "rows, where measured, are in `noisefit`).",
    "noisetheta": "On the paper's 80 x 560 grid (scene `pipe`), heights8 with 5 % relative probe noise: the "
                  "energy residual over the network's own temperature (`thetares`) over the noisy recipe "
                  "(`fast+lbfgs64+soap+discrepancy2se`), 24000 iterations, judged by the height split as "
                  "`thetafull` (seeds 0 and 2), with the probes' own noise taken out as `noisefit`.",
    "thetaglass": "As `thetafull`, on `pipe_glass` (glass beads and another inlet), where the choice of "
                  "`thetares` made on `pipe` is checked: `thetares` over the noise-free recipe, heights8, 24000 "
                  "iterations, the height split, seed 0.",
    "thetafour": "As `thetafull`, from 4 probe heights (`heights4`, seeds 0, 1 and 2, the last two "
                 "with `--held-out-only`; seeds 0 and 1 hold out the same height), where `thetares` was adopted from the 8-height rows: `thetares` over "
                 "the noise-free recipe, 24000 iterations, judged by the height split (one interior height "
                 "of the four never seen by the validation model). Why layouts of fewer than six heights "
                 "train without it (`pinn.training.SPARSE_HEIGHTS`).",
    "thetasix": "As `thetafour`, from 6 probe heights (`heights6`, seed 0): where between four heights and "
                "eight the sign of `thetares`'s change lies.",
    "lengthshort": "The budget's length under the noise-free recipe (`fast+lbfgs64+soap+thetares`), heights8, "
                   "the height split (seed 0 holds out z = 0.11325 m, seed 1 z = 0.08175 m), `--held-out-only`: "
                   "the default's 24000 iterations, each seed on the host of its `lengthlong` row.",
    "lengthlong": "As `lengthshort`, 32000 iterations (seed 1 beside seed 1 of `lengthshort`).",
    "randomshort": "As `lengthshort` from the 640 random probes (`random640`), judged by the points split "
                   "(a seeded eighth of the probes held out), seed 0: 24000 iterations.",
    "randomlong": "As `randomshort`, 32000 iterations, beside it.",
    "fourshort": "As `lengthshort` from 4 probe heights (`heights4`), over the sparse layouts' recipe "
                 "(`fast+lbfgs64+soap`), the height split (z = 0.11325 m, one interior height of the four, held "
                 "out), seed 0: 24000 iterations.",
    "fourlong": "As `fourshort`, 32000 iterations, beside it.",
    "noiseshort": "As `lengthshort` at 5 % relative probe noise, over the noisy recipe "
                  "(`fast+lbfgs64+soap+discrepancy2se`), seeds 0 and 2 (z = 0.11325 m and 0.42225 m held "
                  "out): 24000 iterations.",
    "noiselong": "As `noiseshort`, 32000 iterations, each seed beside its `noiseshort` row: whether the "
                 "longer budget helps noisy probes too. Shown raw (`heldout_geomean`, not above the noise as "
                 "`noiseshort`): at split 0 the held-out u_z error lies below the 5 % noise, so that split "
                 "has no figure above it; read it against the `heldout_geomean` column of `noiseshort`'s "
                 "split tables.",
    "rowsfour": "As `thetafour` (seeds 0 and 2, `--held-out-only`), the data warm-up also fitting the probe "
                "rows interpolated linearly in z (`rowwarmup`) over the sparse layouts' recipe "
                "(`fast+lbfgs64+soap`): whether a start that spans the gaps between the rows helps "
                "where the rows are few.",
    "thetarad": "As `thetafull` (seed 0), residual-adaptive collocation draws (`rad`) over the noise-free "
                "recipe with `thetares` (`fast+lbfgs64+soap+thetares`).",
    "noiseprobes": "On the paper's 80 x 560 grid (scene `pipe`), heights8 with 5 % relative probe noise, over "
                   "the noisy recipe (`fast+lbfgs64+soap+discrepancy2se`), 32000 iterations, judged by the "
                   "mirror-pairs split (`--split pairs`, seeds 0 and 1: no held-out probe's twin in the fit): each "
                   "probe averaged with its mirror twin before training (`mirrorprobes`), half the noise "
                   "variance of the data. Both rows alone on the machine at two torch threads.",
    "noisewalls": "As `noiselong` (seeds 0 and 2, 32000 iterations, the height split), the scene's wall "
                  "conditions as residuals (`walls`: no slip and adiabatic walls for `pipe`) over the noisy "
                  "recipe: whether the walls hold the wall layer between the rows, where the noisy "
                  "reconstruction's own near-wall u_z falls below zero (z = 0.3 m, between the rows at "
                  "0.20925 and 0.42225 m).",
    "gradlong": "As `lengthlong` (heights8 over the noise-free recipe `fast+lbfgs64+soap+thetares`, 32000 "
                "iterations, the height split), the losses balanced by their gradient norms (`gradnorm`), "
                "measured before only over `fast` and `fast+lbfgs64` on `pipe_coarse` and, without "
                "`thetares`, seen to collapse theta_s on `pipe`: whether the energy residual over the "
                "network's own temperature keeps the balance from it.",
    "noisefinish": "As `noiselong` (32000 iterations, the height split, seeds 0 and 2: z = 0.11325 m and "
                   "0.42225 m held out), the noisy recipe without its L-BFGS finish (`nofinish`: SOAP to the "
                   "last step): whether the float64 finish on a fixed collocation set fits the noisy probes "
                   "below their noise.",
    "noiseweights": "As `noiselong` (32000 iterations, the height split, seeds 0 and 2: z = 0.11325 m and "
                    "0.42225 m held out), each probe's misfit over its own noise variance (`noiseweights`, "
                    "generalised least squares for relative noise, the true field's expected misfit per term "
                    "unchanged) over the noisy recipe: whether the probes of small value, the slow dilute wall "
                    "layer that the noisy reconstruction leaves slow between the rows, hold it when they "
                    "count at their own small noise.",
    "wallsfour": "As `fourlong` (heights4 over the sparse layouts' recipe `fast+lbfgs64+soap`, 32000 "
                 "iterations, the height split, seeds 0 and 2: z = 0.11325 m and 0.42225 m held out), the "
                 "scene's wall conditions as residuals (`walls`: no slip and adiabatic walls for `pipe`): "
                 "whether, where the rows are few, the walls' shear holds the hot, slow wall layer that "
                 "the reconstruction from two rows (`heights2`) leaves cold and slipping between them.",
    "wallsglassfour": "As `wallsfour` on `pipe_glass` (glass beads and another inlet), where nothing was "
                      "chosen: heights4 over the sparse layouts' recipe, 32000 iterations, the height split, "
                      "seed 0 (z = 0.11325 m held out).",
    "huberfour": "As `wallsfour` (heights4, 32000 iterations, the height split, seeds 0 and 2: z = 0.11325 m "
                 "and 0.42225 m held out), over the sparse layouts' recipe with the walls "
                 "(`fast+lbfgs64+soap+walls`), each residual under the pseudo-Huber loss about its "
                 "equation's median (`huberres`): whether the entry's granular shock, costed in proportion "
                 "to its residual and not its square, leaves the developed flow's balance room to count.",
    "rowswalls": "As `huberfour` (heights4 over `fast+lbfgs64+soap+walls`, 32000 iterations, the height "
                 "split, seeds 0 and 2), the data warm-up also fitting the probe rows interpolated linearly "
                 "in z (`rowwarmup`, measured without the walls in `rowsfour`): whether a start whose wall "
                 "layer is hot between the rows keeps it hot when the walls' shear is there to heat it.",
    "kineticwalls": "As `kinetictwo` (heights2 on `pipe_coarse`, 9000 iterations, the pairs split; shown "
                    "only), over the recipe with the scene's wall conditions (`fast+lbfgs64+soap+walls`): "
                    "the energy residual over the network's own eps_s sqrt(theta_s) (`kineticres`), under "
                    "which a cold layer's shear production no longer vanishes, where no slip keeps the "
                    "wall layer sheared.",
    "rootwalls": "As `kineticwalls` (heights2 on `pipe_coarse` over `fast+lbfgs64+soap+walls`, 9000 "
                 "iterations, the pairs split; shown only): the residuals' values kept and their gradient "
                 "that of the energy balance per sqrt(theta_s) (`rootres`), or per eps_s sqrt(theta_s) with "
                 "the momentum balances per eps_s (`unitres`), so that a sheared layer's cold root and a "
                 "decelerating layer's empty one no longer attract the descent.",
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


def group_lines(tables: dict[int, dict], stem: str) -> list[str]:
    """One group's rows side by side over the splits, judged by the held-out errors."""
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

    lines = ["Split tables: " + ", ".join(f"`{stem}{'' if split == 0 else f'_seed{split}'}.md`" for split in splits)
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
    group's first row over the same splits."""
    scenes = (scenes,) if isinstance(scenes, str) else tuple(scenes)
    by_scene = {scene: split_tables(directory, scene, scenes) for scene in scenes}
    missing = [scene for scene, groups in by_scene.items() if not groups]
    if missing:
        raise SystemExit(f"{directory / f'ablation_{missing[0]}.csv'}: not found; run the ablation first")
    lines = [
        f"# Ablation of the PINN recipe and methods, scene{'s' if len(scenes) > 1 else ''} "
        + ", ".join(f"`{scene}`" for scene in scenes), "",
        "Rows measured by `python -m pipeline.ablation` (one table per held-out split, `--seed`), "
        "summarised by `python -m pipeline.ablation --summarise`. Each row is the group's first row with "
        "the named methods or values changed, the same iterations and seed. `heldout split N` is the "
        "geometric mean over u_x, u_z, eps_s, theta_s of the held-out probe L2 of a model trained on the "
        "other probes (for heights8 7/8 of them; each group's own table says how many); `both` is the "
        "geometric mean over the splits that measured the row, and "
        "the verdict compares it with the first row's over the same splits, at a "
        f"{100 * VERDICT_MARGIN:.0f} % margin; \"mixed\": one split better and another worse, each beyond "
        "the margin (the change is then not read as either). The full-field L2 (`l2_*`, the full-probe model) is the "
        "test-set score: shown, never used to choose.", ""]
    for scene, groups in by_scene.items():
        for label in sorted(groups, key=lambda name: (name not in GROUPS, list(GROUPS).index(name)
                                                      if name in GROUPS else 0, name)):
            stem = f"ablation_{scene}" + (f"_{label}" if label else "")
            title = GROUPS.get(label, f"Group `{label}`.")
            heading = title if len(scenes) == 1 else f"`{scene}`: {title}"
            lines += [f"## {heading}", ""] + group_lines(groups[label], stem) + [""]
    out.write_text("\n".join(lines).rstrip() + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    from pinn.training import BUDGETS, METHOD_VARIANTS, SETTING_VARIANTS

    parser = argparse.ArgumentParser(prog="python -m pipeline.ablation", description=__doc__.splitlines()[0])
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
    parser.add_argument("--table-dir", type=Path, default=Path("results/studies"))
    parser.add_argument("--label", default="",
                        help="a group name for the tables: ablation_<scene>_<label>[_seed<N>]")
    parser.add_argument("--held-out-only", action="store_true",
                        help="train only each row's validation model, not its full-probe model (which "
                             "--seed does not change: the seed-0 table has it); no l2_* or final_loss_* "
                             "columns")
    parser.add_argument("--summarise", action="store_true",
                        help="only write <table-dir>/ablation_pipe.md from the split tables of --scene "
                             "(several, comma-separated: one part each)")
    args = parser.parse_args(argv)
    if not re.fullmatch(r"(?!seed)[a-z]*", args.label):
        parser.error(f"--label {args.label}: lower-case letters only, not starting with 'seed'")
    if args.summarise:
        scenes = tuple(args.scene.split(","))
        print(f"ablation: wrote {summarise(args.table_dir, scenes, args.table_dir / 'ablation_pipe.md')}")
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
    command = "python -m pipeline.ablation " + " ".join(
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
