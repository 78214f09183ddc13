"""Scores of a reconstruction against its reference (SPEC section 5).

The L2 relative error of paper eq. 32 for the nine quantities of SPEC section 5, over
the whole grid and along each analysis height (the nearest cell-centre row, as the
sampler picks rows). Derived quantities are recomputed for both fields from their
``eps_s`` and ``theta_s`` through the shared closures (``pipeline.io.add_derived``),
so that a score never depends on how a file stored them.
"""

from __future__ import annotations


import numpy as np
import xarray as xr

from cfd.errors import BadInput
from cfd.scene import Material, parse_scene
from pipeline import io
from pipeline.sample import ANALYSIS_HEIGHTS, nearest_rows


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
