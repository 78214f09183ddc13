"""Scores of a reconstruction against its reference (SPEC section 5).

The L2 relative error of paper eq. 32 for the nine quantities of SPEC section 5, over
the whole grid and along each analysis height (the nearest cell-centre row, as the
sampler picks rows). Derived quantities are recomputed for both fields from their
``eps_s`` and ``theta_s`` through the shared closures (``pipeline.io.add_derived``),
so that a score never depends on how a file stored them.
"""

from __future__ import annotations

import math

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from cfd.scene import Material, parse_scene
from pipeline import io
from pipeline.sample import ANALYSIS_HEIGHTS, nearest_rows

#: The paper's full-field L2 relative errors (SPEC section 5).
PAPER_FULL_FIELD = {
    "heights8": {"u_z": 1.1e-2, "eps_s": 1.6e-2, "theta_s": 3.7e-2},
    "random640": {"u_z": 7.5e-3, "eps_s": 1.4e-2, "theta_s": 2.4e-2},
    "heights2": {"u_z": 1.4e-1, "eps_s": 1.0e-1, "theta_s": 7.6e-1},
}


def time_to_paper(monitor_wall_s, l2_history: dict, probes: str) -> dict[str, float | None]:
    """For each of u_z, eps_s, theta_s: the training wall time (s) at which the
    full-field L2 first fell below the paper's figure for this probe case (SPEC
    section 5), from the monitor record of ``model.h5``; None if it never did or the
    paper gives no figure for the case. ``l2_history[q]`` is aligned with
    ``monitor_wall_s``."""
    paper = PAPER_FULL_FIELD.get(probes, {})
    result: dict[str, float | None] = {}
    for name in ("u_z", "eps_s", "theta_s"):
        result[name] = None
        values = l2_history.get(name)
        if name not in paper or values is None or monitor_wall_s is None:
            continue
        below = np.flatnonzero(np.asarray(values) <= paper[name])
        if below.size:
            result[name] = float(np.asarray(monitor_wall_s)[below[0]])
    return result


def spread(values) -> tuple[float | None, float | None, float | None]:
    """(median, min, max) of the values that are not None; (None, None, None) if none are."""
    present = [float(v) for v in values if v is not None]
    if not present:
        return None, None, None
    return float(np.median(present)), min(present), max(present)


def seed_spread(members: dict[int, dict]) -> dict:
    """What several seeds of one case give (``scores.json["seeds"]``): for every scored
    quantity the median, min and max of the full-field L2; for u_z, eps_s, theta_s how
    many seeds reached the paper's figure and the median time to it, a seed that never
    reached it counting as later than any (None when the median seed never did).
    ``members``: seed -> that seed's scores."""
    seeds = sorted(members)
    full = {}
    names = sorted({name for scores in members.values() for name in scores["full_field"]})
    for name in names:
        median, low, high = spread(members[seed]["full_field"].get(name) for seed in seeds)
        full[name] = {"median": median, "min": low, "max": high}
    reached = {}
    for name in ("u_z", "eps_s", "theta_s"):
        times = [(members[seed].get("time_to_paper_s") or {}).get(name) for seed in seeds]
        middle = float(np.median([math.inf if t is None else float(t) for t in times]))
        reached[name] = {"seeds_reached": sum(t is not None for t in times),
                         "median_s": None if math.isinf(middle) else middle}
    return {"seeds": seeds, "full_field": full, "time_to_paper_s": reached}


#: The fields whose disagreement across seeds a seed-0 run records (seed_disagreement).
DISAGREEING = ("u_x", "u_z", "eps_s", "theta_s")


def seed_disagreement(fields: list[dict[str, np.ndarray]]) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """How far apart several seeds' reconstructions of one case lie, read from the
    reconstructions alone (no reference): for each of :data:`DISAGREEING`, the standard
    deviation over the seeds in each cell (ddof 1) over the RMS of the seeds' mean field.
    Returns (its RMS over the cells, for ``scores.json``; the per-cell maps, for the
    figure). Where the seeds part, the probes and the equations leave the field open;
    agreement proves nothing (a bias every seed shares does not show). ``fields``: one
    {name: values} per seed, at least two, on one grid."""
    if len(fields) < 2:
        raise ValueError(f"seed disagreement needs at least two seeds' fields, got {len(fields)}")
    figures, maps = {}, {}
    for name in DISAGREEING:
        stack = np.stack([np.asarray(member[name], dtype=np.float64) for member in fields])
        scale = float(np.sqrt(np.mean(np.mean(stack, axis=0) ** 2)))
        if not scale > 0.0:
            continue  # a field that is zero everywhere has no relative spread
        maps[name] = np.std(stack, axis=0, ddof=1) / scale
        figures[name] = float(np.sqrt(np.mean(maps[name] ** 2)))
    return figures, maps


def l2_relative_error(predicted, reference) -> float:
    """sqrt(mean((y_hat - y)^2)) / sqrt(mean(y^2)) (paper eq. 32, SPEC section 5)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    return float(np.sqrt(np.mean((predicted - reference) ** 2)) / np.sqrt(np.mean(reference ** 2)))


def _l2_or_none(predicted: np.ndarray, reference: np.ndarray) -> float | None:
    """The L2 relative error, or None where the reference is zero (the ratio is undefined)."""
    if not np.any(reference != 0.0):
        return None
    return l2_relative_error(predicted, reference)


def material_of(*datasets: xr.Dataset) -> Material:
    """The material recorded in the first dataset whose attributes carry its scene."""
    for dataset in datasets:
        text = dataset.attrs.get("scene_toml")
        if text:
            return parse_scene(str(text), origin="scene_toml attribute").material
    raise BadInput("reconstruction and reference: neither records its scene (attribute 'scene_toml'), "
                   "so the closures' material is unknown")


def scored_fields(dataset: xr.Dataset, material: Material) -> dict[str, np.ndarray]:
    """The nine scored quantities on the (z, x) grid, derived ones from the closures."""
    primary = {name: np.asarray(dataset[name].transpose(io.Z, io.X).values, dtype=np.float64)
               for name in io.PRIMARY}
    every = io.add_derived(primary, material)
    return {name: np.asarray(every[name]) for name in io.SCORED}


def score(reconstruction: xr.Dataset, reference: xr.Dataset, material: Material | None = None) -> dict:
    """The SPEC section 7 ``scores.json`` content:
    ``{"full_field": {q: L2}, "heights": {"0.37425": {q: L2}, ...}, "wall_s": ..., "iterations": ...}``
    for the nine quantities q of SPEC section 5. ``material`` defaults to the scene
    recorded in the files' attributes. Both must be on the same grid.
    """
    for axis in (io.X, io.Z):
        ours, theirs = reconstruction[axis].values, reference[axis].values
        if ours.shape != theirs.shape or not np.allclose(ours, theirs, rtol=0, atol=1e-9):
            raise BadInput(f"reconstruction: coordinate '{axis}' ({ours.size} points) does not match "
                           f"the reference's ({theirs.size} points)")
    material = material or material_of(reconstruction, reference)
    predicted = scored_fields(reconstruction, material)
    truth = scored_fields(reference, material)
    z = np.asarray(reference[io.Z].values, dtype=np.float64)
    rows = nearest_rows(z, ANALYSIS_HEIGHTS, "reference")
    result: dict = {
        "full_field": {name: _l2_or_none(predicted[name], truth[name]) for name in io.SCORED},
        "heights": {
            repr(float(height)): {name: _l2_or_none(predicted[name][row], truth[name][row])
                                  for name in io.SCORED}
            for height, row in zip(ANALYSIS_HEIGHTS, rows)
        },
        "row_heights": {repr(float(height)): float(z[row]) for height, row in zip(ANALYSIS_HEIGHTS, rows)},
    }
    wall = reconstruction.attrs.get("wall_s", reconstruction.attrs.get("training_wall_s"))
    iterations = reconstruction.attrs.get("iterations", reconstruction.attrs.get("training_iterations"))
    result["wall_s"] = None if wall is None else float(wall)
    result["iterations"] = None if iterations is None else int(iterations)
    return result


def baseline_scores(baseline: xr.Dataset, reference: xr.Dataset, material: Material | None = None) -> dict:
    """``scores.json["baseline"]`` (SPEC section 7): the full-field and per-height L2 of
    the probes interpolated with no physics (:func:`pipeline.baseline.baseline_fields`),
    the same formula over the same quantities as :func:`score`; with the method
    (``linear-in-z`` or ``thin-plate-spline``) and the cells whose eps_s or theta_s the
    baseline clamped into the closures' range."""
    scores = score(baseline, reference, material)
    return {"full_field": scores["full_field"], "heights": scores["heights"],
            "method": str(baseline.attrs["baseline_method"]),
            "clamped_cells": {name: int(baseline.attrs.get(f"baseline_clamped_{name}", 0))
                              for name in ("eps_s", "theta_s")}}
