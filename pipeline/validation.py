"""Held-out probe validation: how well a recipe predicts measurements it did not see,
from what a user has (the probes), with no reference field.

A fixed, seeded eighth of the probe points (:data:`HELD_OUT_FRACTION`; for the
paper's 640-point cases 80 points, the size of one height) is held out, or with
``--validate height`` every probe of one interior supervised height
(:func:`holdout_height`), or with ``--validate pairs`` a seeded eighth of the probes'
mirror pairs about x = 0, both members of each (:func:`holdout_mirror_pairs`: the split
that judges a mirror-symmetric network fairly); a second PINN
is trained on the remaining probes with the same scene, budget and seed; its
prediction at the held-out points is compared with their measured values (noisy
ones, if the probes are noisy: that is what a user would have). The figure per
quantity is the L2 relative error of SPEC section 5 over the held-out points. The
validation training also records that figure at every monitor point
(``held_out_history``), so a budget length or a finishing stage can be judged by the
held-out curve, not only by its end.

Probes sit on cell centres of the reference grid (SPEC section 3), so the validation
model's reconstruction on that grid holds its prediction at each held-out point
exactly. The reference grid gives the collocation points; the reference *fields* enter
nothing here (the validation model's own training records their L2 in its model.h5,
as every run does, and validation.json does not read it).

Files: ``<run>/validation/`` holds the fit probes, the validation model.h5 and its
reconstruction (not committed); ``<run>/validation.json`` beside ``scores.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cfd.errors import BadInput
from cfd.scene import Scene
from pipeline import io

HELD_OUT_FRACTION = 1.0 / 8.0
#: The split's seed is the run's seed plus this, so the held-out set differs from any
#: random probe draw made with the run's seed.
SPLIT_SEED_OFFSET = 7919
QUANTITIES = ("u_x", "u_z", "eps_s", "theta_s")
VALIDATION_VERSION = 1
#: How the probes are split (``--validate [points|height|pairs]``): a seeded eighth of
#: the points, every probe of one supervised height, or a seeded eighth of the mirror pairs.
SPLITS = ("points", "height", "pairs")
#: Decimals (of a metre) to which two probes' |x| and z must agree to be mirror twins:
#: probes sit on cell centres, which a grid symmetric about x = 0 mirrors to rounding.
MIRROR_DECIMALS = 9


def holdout_indices(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(fit, held-out) probe indices, sorted: a seeded round(count / 8) (at least one)
    held out."""
    if count < 2:
        raise ValueError(f"{count} probe points cannot be split into a fit and a held-out set")
    held = max(1, int(round(count * HELD_OUT_FRACTION)))
    rng = np.random.default_rng(seed + SPLIT_SEED_OFFSET)
    held_out = np.sort(rng.choice(count, size=held, replace=False))
    fit = np.setdiff1d(np.arange(count), held_out)
    return fit, held_out


def holdout_mirror_pairs(x: np.ndarray, z: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(fit, held-out, pairs held out): a seeded round(pairs / 8) (at least one) of the
    probes' mirror pairs held out, both members of each. A pair is the probes at one
    height whose x are opposite (to :data:`MIRROR_DECIMALS`); a probe without a twin, or
    on the axis, is a pair of one.

    Why: the paper's height probes span the whole width, so nearly every probe's mirror
    twin is a probe too. A mirror-symmetric network (``mirror``) predicts a held-out
    probe by the fit of its twin, which for a symmetric reference measured the same
    value: the points split then scores a fit as a prediction, in favour of the mirror
    (the committed ablations' ``mirror`` rows were judged so). Holding out whole pairs
    gives every network, mirrored or not, only points it has no measurement of."""
    keys = np.stack([np.round(np.asarray(z, dtype=float), MIRROR_DECIMALS),
                     np.round(np.abs(np.asarray(x, dtype=float)), MIRROR_DECIMALS)], axis=1)
    pairs, member_of = np.unique(keys, axis=0, return_inverse=True)
    member_of = np.asarray(member_of).reshape(-1)
    if len(pairs) < 2:
        raise ValueError(f"{len(pairs)} mirror pair(s) of probes cannot be split into a fit and a held-out set")
    held = max(1, int(round(len(pairs) * HELD_OUT_FRACTION)))
    rng = np.random.default_rng(seed + SPLIT_SEED_OFFSET)
    chosen = rng.choice(len(pairs), size=held, replace=False)
    inside = np.isin(member_of, chosen)
    return np.flatnonzero(~inside), np.flatnonzero(inside), held


def holdout_height(z: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(fit, held-out, height): every probe at one supervised height held out, the
    height drawn (seeded) among the interior ones: the lowest and the highest are kept,
    so that the held-out row lies between supervised heights, where the full field
    needs the reconstruction to fill in (the points split holds out points on rows the
    model was fitted on, and cannot see what happens between them)."""
    heights = np.unique(z)
    if heights.size < 3:
        raise ValueError(f"{heights.size} probe height(s): the height split needs three or more "
                         f"(use --validate points)")
    rng = np.random.default_rng(seed + SPLIT_SEED_OFFSET)
    height = float(heights[1:-1][rng.integers(heights.size - 2)])
    return np.flatnonzero(z != height), np.flatnonzero(z == height), height


def held_out_predictions(reconstruction, probes, held_out: np.ndarray) -> dict[str, np.ndarray]:
    """The reconstruction at the held-out probes, read at the cell centre each probe
    sits on, per quantity."""
    x, z = reconstruction[io.X].values, reconstruction[io.Z].values
    px, pz = probes["x"].values[held_out], probes["z"].values[held_out]
    columns = np.abs(x[None, :] - px[:, None]).argmin(axis=1)
    rows = np.abs(z[None, :] - pz[:, None]).argmin(axis=1)
    return {name: np.asarray(reconstruction[name].values[rows, columns], dtype=np.float64) for name in QUANTITIES}


def held_out_errors(reconstruction, probes, held_out: np.ndarray) -> dict[str, float | None]:
    """L2 relative error (SPEC section 5) of the reconstruction at the held-out probes."""
    predicted = held_out_predictions(reconstruction, probes, held_out)
    return {name: relative_rms(predicted[name], probes[name].values[held_out]) for name in QUANTITIES}


def relative_rms(predicted: np.ndarray, measured: np.ndarray) -> float | None:
    """RMS(predicted - measured) / RMS(measured): SPEC section 5's L2 relative error over
    a set of points; None where every measured value is 0."""
    scale = float(np.sqrt(np.mean(measured ** 2)))
    return None if scale == 0.0 else float(np.sqrt(np.mean((predicted - measured) ** 2)) / scale)


def geometric_mean(errors: dict[str, float | None]) -> float | None:
    """The geometric mean of held-out errors over their quantities: the one figure a
    recipe is judged by; None when one of them is missing, zero or not finite."""
    values = list(errors.values())
    if not values or any(v is None or not np.isfinite(v) or v <= 0.0 for v in values):
        return None
    return float(np.exp(np.mean(np.log(values))))


def above_noise(errors: dict[str, float | None], noise: float) -> dict[str, float | None]:
    """The held-out L2 of each quantity with the probes' own noise taken out: the error of
    the prediction against the true values at the held-out points, estimated from the
    noisy ones alone.

    With the sampler's relative noise R (m = t (1 + R xi), SPEC section 3; a user's
    probes state theirs in the ``noise`` attribute), independent of the prediction p at a
    point the model did not see, E (p - m)^2 = (p - t)^2 + R^2 t^2 and E m^2 = (1 + R^2) t^2,
    so the measured L2 e and the true one epsilon obey e^2 = (epsilon^2 + R^2) / (1 + R^2):
    epsilon = sqrt((1 + R^2) e^2 - R^2). At 5 % noise a prediction 1 % off the truth
    reads e = 0.051, and 2 % off reads 0.054: the raw figures of two recipes differ by
    a few per cent where their errors differ twofold. The noise term is the same for
    every model scored on the same held-out probes, so rows compared on one split keep
    their order; the estimate's own scatter is the noise term's, about R^2 sqrt(2 / n)
    in epsilon^2 for n points. None where the estimate is not above zero (the error is
    lost in the noise) or the raw figure is missing; ``errors`` unchanged when R is 0."""
    if not np.isfinite(noise) or noise < 0.0:
        raise BadInput(f"probe noise {noise}: must be a finite relative noise >= 0")
    out = {}
    for name, error in errors.items():
        if error is None or not np.isfinite(error):
            out[name] = None
            continue
        square = (1.0 + noise ** 2) * error ** 2 - noise ** 2
        out[name] = float(np.sqrt(square)) if square > 0.0 else None
    return out


def paired_change(first: np.ndarray, second: np.ndarray, measured: np.ndarray, noise: float) -> float | None:
    """How far the second model's held-out error is from the first's on the same noisy
    probes, in standard errors of the probe noise: z = d / se with d the change of the
    squared L2 relative error, (sum (b - m)^2 - sum (a - m)^2) / sum m^2.

    Per point (b - m)^2 - (a - m)^2 = (b - a)(a + b - 2 t) - 2 (b - a)(m - t): the first
    part is the change against the truth, the second the noise's, with m - t = R t xi
    (:func:`above_noise`) and so a variance of 4 R^2 (b - a)^2 t^2 (t^2 estimated by
    m^2 / (1 + R^2)). The noise's own size R^2 t^2 cancels between the two models: |z|
    below 2 says the probes cannot tell them apart, whatever the raw figures read. None
    without noise or where the two predictions agree."""
    first, second, measured = (np.asarray(v, dtype=np.float64) for v in (first, second, measured))
    scale = float(np.sum(measured ** 2))
    if noise <= 0.0 or scale == 0.0:
        return None
    change = float(np.sum((second - measured) ** 2) - np.sum((first - measured) ** 2)) / scale
    spread = 2.0 * noise * float(np.sqrt(np.sum((second - first) ** 2 * measured ** 2 / (1.0 + noise ** 2)))) / scale
    return None if spread == 0.0 else change / spread


def held_out_points(probes, held_out: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The held-out probes as (points (n, 2) of x, z; {quantity: measured values})."""
    points = np.stack([probes["x"].values[held_out], probes["z"].values[held_out]], axis=1)
    return points.astype(np.float64), {name: probes[name].values[held_out].astype(np.float64)
                                       for name in QUANTITIES}


def validate(scene: Scene, reference_path: Path, probes_path: Path, run_dir: Path, *, budget: str,
             device: str, seed: int, probes: str, progress: bool = True, split: str = "points") -> dict:
    """Train the validation model (resuming / skipping as the training stage does) and
    write ``run_dir/validation.json``; returns its content. ``split``: :data:`SPLITS`."""
    from pipeline import train_stage

    all_probes = io.open_dataset(probes_path)
    count = all_probes.sizes[io.PROBE]
    height = None
    if split == "height":
        strategy = str(all_probes.attrs.get("strategy", probes))
        if not strategy.startswith("heights"):
            raise BadInput(f"{probes_path}: --validate height holds out one supervised height; the "
                           f"{strategy} probes have none (use --validate points)")
        try:
            fit, held_out, height = holdout_height(all_probes["z"].values, seed)
        except ValueError as error:
            raise BadInput(f"{probes_path}: {error}") from None
    elif split == "points":
        try:
            fit, held_out = holdout_indices(count, seed)
        except ValueError as error:
            raise BadInput(f"{probes_path}: {error} (--validate needs at least 2 probes)") from None
    elif split == "pairs":
        try:
            fit, held_out, pairs = holdout_mirror_pairs(all_probes["x"].values, all_probes["z"].values, seed)
        except ValueError as error:
            raise BadInput(f"{probes_path}: {error} (--validate pairs needs probes at two or more places)") from None
    else:
        raise BadInput(f"--validate {split}: one of {', '.join(SPLITS)}")
    directory = Path(run_dir) / "validation"
    fit_path = directory / "probes_fit.nc"
    source = f"{io.file_sha256(probes_path)} seed {seed + SPLIT_SEED_OFFSET} fraction {HELD_OUT_FRACTION}"
    if split != "points":
        source += f" split {split}"
    # the fit probes train with the budget of the whole layout (Budget.for_probes), not
    # of their own heights: a heights6 run held out at one height is still a heights6 run
    heights = train_stage.layout_heights(all_probes)
    source += f" layout heights {heights}"
    if not fit_path.is_file() or io.open_dataset(fit_path).attrs.get("validation_source") != source:
        # written only when the probes or the split change: the training stage keys
        # its cache on this file's bytes
        fit_probes = all_probes.isel({io.PROBE: fit})
        fit_probes.attrs.update({
            "validation_source": source, "layout_heights": heights,
            "validation_split": f"fit: {fit.size} of {count} probes, held out: {held_out.size}",
            "history": f"{all_probes.attrs.get('history', '')}; validation fit split".strip("; ")})
        io.write_atomic(fit_probes, fit_path)
    reconstruction_path = train_stage.run_train(
        scene, reference_path, fit_path, directory, budget=budget, device=device, resume=True,
        progress=progress, seed=seed, probes=probes, held_out=held_out_points(all_probes, held_out))
    reconstruction = io.open_dataset(reconstruction_path)
    model_history = _final_losses(directory / train_stage.MODEL_FILE)
    curve = held_out_history(directory / train_stage.MODEL_FILE)
    result = {
        "version": VALIDATION_VERSION,
        "probes": probes,
        "split": {"kind": split, "held_out": int(held_out.size), "fit": int(fit.size),
                  **({"height_m": height} if split == "height" else {"fraction": HELD_OUT_FRACTION}),
                  **({"pairs_held_out": pairs} if split == "pairs" else {}),
                  "seed": int(seed) + SPLIT_SEED_OFFSET, "held_out_indices": held_out.tolist()},
        "held_out_l2": held_out_errors(reconstruction, all_probes, held_out),
        "budget": budget,
        "iterations": int(reconstruction.attrs.get("iterations", 0)),
        "wall_s": float(reconstruction.attrs.get("wall_s", float("nan"))),
        "final_training_losses": model_history,
        **({"held_out_history": curve} if curve else {}),
        "note": "no reference field enters this file: errors are against the held-out probe values",
    }
    return result


def _final_losses(model_path: Path) -> dict[str, float]:
    from pipeline.figures import read_history

    history = read_history(model_path)
    return {name: float(values[-1]) for name, values in history.items()
            if name.startswith("loss") and len(values)}


def held_out_history(model_path: Path) -> dict[str, list[float]]:
    """The held-out L2 at every monitor point of the validation training (step, wall_s
    and one list per quantity), or {} for a model trained before this was recorded."""
    from pipeline.train_stage import read_checkpoint

    state, _ = read_checkpoint(model_path)
    monitor = state["history"]["monitor"]
    if not all(f"held_out_{name}" in monitor for name in QUANTITIES):
        return {}
    curve = {"step": [int(v) for v in monitor["step"]], "wall_s": [float(v) for v in monitor["wall_s"]]}
    for name in QUANTITIES:
        values = monitor[f"held_out_{name}"]
        if len(values) != len(curve["step"]):   # resumed from a model that lacked the record
            return {}
        curve[name] = [None if not np.isfinite(v) else float(v) for v in values]
    return curve


def write(result: dict, path: Path, key: str) -> Path:
    return io.write_bytes_atomic((json.dumps({**result, "inputs_sha256": key}, indent=2) + "\n").encode(), path)
