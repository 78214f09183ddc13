"""Sparse probe data taken from a reference field as an experiment would (SPEC section 3).

Every probe point is a cell centre of the reference grid: a requested height maps to
the nearest row of cell centres, never to an interpolated value, on any grid, so an
external file is sampled the same way as the project's own reference. A height
outside the domain (beyond the outermost cell faces) is an error.

Measurement noise, when asked for, is relative and Gaussian, independent per point and
per variable: ``y_noisy = y (1 + R xi)``, ``xi ~ N(0, 1)`` from the recorded seed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from pipeline import io

#: Supervised sampling heights (m), SPEC section 3. heights8 is the paper's case;
#: the 6 and 4 sets are this project's fixed choice.
HEIGHTS = {
    "heights8": (0.00675, 0.03825, 0.08175, 0.11325, 0.20925, 0.42225, 0.63375, 0.82725),
    "heights6": (0.00675, 0.08175, 0.11325, 0.20925, 0.42225, 0.82725),
    "heights4": (0.00675, 0.11325, 0.42225, 0.82725),
    "heights2": (0.00675, 0.82725),
}
#: Random strategy: this many distinct cell centres, half at z <= RANDOM_SPLIT_Z.
RANDOM_POINTS = 640
RANDOM_SPLIT_Z = 0.15
#: Heights never supervised, where the reconstruction is analysed (m).
ANALYSIS_HEIGHTS = (0.37425, 0.48825, 0.68475, 0.74925)
#: Every probe strategy, in the order the studies list them.
STRATEGIES = (*HEIGHTS, "random640")
#: Largest relative noise accepted: at 0.25 a sign change needs a 4-sigma draw.
MAX_NOISE = 0.25


def cell_faces(centres: np.ndarray) -> tuple[float, float]:
    """The outermost cell faces of a strictly increasing row of cell centres, assuming
    the first and last cells are centred on their faces' midpoint."""
    return (float(centres[0] - 0.5 * (centres[1] - centres[0])),
            float(centres[-1] + 0.5 * (centres[-1] - centres[-2])))


def nearest_rows(z: np.ndarray, heights, origin: str = "reference") -> list[int]:
    """For each height, the index of the nearest cell-centre row; a height outside
    [lowest face, highest face] of the grid is a :class:`BadInput`."""
    z = np.asarray(z, dtype=np.float64)
    low, high = cell_faces(z)
    rows = []
    for height in heights:
        if not low <= height <= high:
            raise BadInput(f"{origin}: height z = {height} m lies outside the domain "
                           f"[{round(low, 12):.6g}, {round(high, 12):.6g}] m of coordinate 'z'")
        rows.append(int(np.argmin(np.abs(z - height))))
    return rows


def sample_probes(reference: xr.Dataset, strategy: str, seed: int = 0, noise: float = 0.0,
                  eps_max: float = 0.63, origin: str = "reference") -> xr.Dataset:
    """Probe data from a SPEC section 6 field Dataset.

    ``strategy``: ``heights8|6|4|2`` (every cell centre of the nearest row to each
    height of :data:`HEIGHTS`) or ``random640`` (640 distinct cell centres, half with
    z <= 0.15 m and half above, drawn with ``numpy.random.default_rng(seed)``).
    ``noise`` R >= 0 multiplies each value by (1 + R xi), xi ~ N(0, 1), drawn after the
    points from the same generator; a noisy eps_s is clipped into [0, eps_max) and a
    noisy theta_s to at least 1e-3 of its clean value (the training's data weight
    divides by it), and the count of clipped values is recorded. ``origin`` names the reference in
    error messages.
    """
    if strategy not in STRATEGIES:
        raise BadInput(f"--probes {strategy!r}: unknown strategy (one of {', '.join(STRATEGIES)})")
    if not 0.0 <= noise <= MAX_NOISE or not np.isfinite(noise):
        raise BadInput(f"--noise {noise}: relative noise must lie in [0, {MAX_NOISE}]")
    x = np.asarray(reference[io.X].values, dtype=np.float64)
    z = np.asarray(reference[io.Z].values, dtype=np.float64)
    rng = np.random.default_rng(seed)
    attrs: dict = {"strategy": strategy, "seed": int(seed), "noise": float(noise)}
    if strategy in HEIGHTS:
        rows = nearest_rows(z, HEIGHTS[strategy], origin)
        if len(set(rows)) != len(rows):
            raise BadInput(f"{origin}: coordinate 'z': the grid is too coarse for {strategy}: two heights fall "
                           f"on the same cell row (rows z = {[round(z[r], 6) for r in rows]})")
        row_index = np.repeat(rows, x.size)
        column_index = np.tile(np.arange(x.size), len(rows))
        attrs["heights"] = np.asarray(HEIGHTS[strategy], dtype=np.float64)
        attrs["row_heights"] = z[rows]
    else:
        lower_rows = np.flatnonzero(z <= RANDOM_SPLIT_Z)
        upper_rows = np.flatnonzero(z > RANDOM_SPLIT_Z)
        half = RANDOM_POINTS // 2
        picks = []
        for part, rows in (("z <= 0.15 m", lower_rows), ("z > 0.15 m", upper_rows)):
            cells = rows.size * x.size
            if cells < half:
                raise BadInput(f"{origin}: coordinate 'z' has only {cells} cell centres with "
                               f"{part}; random640 needs {half}")
            flat = rng.choice(cells, size=half, replace=False)
            picks.append((rows[flat // x.size], flat % x.size))
        row_index = np.concatenate([p[0] for p in picks])
        column_index = np.concatenate([p[1] for p in picks])
        attrs["heights"] = np.asarray([], dtype=np.float64)
        attrs["split_z"] = RANDOM_SPLIT_Z
    values = {name: np.asarray(reference[name].values, dtype=np.float64)[row_index, column_index]
              for name in io.PRIMARY}
    clipped = 0
    if noise > 0.0:
        for name in io.PRIMARY:
            values[name] = values[name] * (1.0 + noise * rng.standard_normal(values[name].size))
        upper = eps_max * (1.0 - 1e-6)
        clean_theta = np.asarray(reference["theta_s"].values, dtype=np.float64)[row_index, column_index]
        theta_floor = 1e-3 * clean_theta  # the data weight u0^2 / theta_s needs theta_s > 0
        clipped += int(np.count_nonzero((values["eps_s"] < 0) | (values["eps_s"] > upper)))
        clipped += int(np.count_nonzero(values["theta_s"] < theta_floor))
        values["eps_s"] = values["eps_s"].clip(0.0, upper)
        values["theta_s"] = np.maximum(values["theta_s"], theta_floor)
    attrs["noise_clipped_values"] = clipped
    attrs["fraction_sampled"] = row_index.size / (x.size * z.size)
    attrs["grid_cells"] = int(x.size * z.size)
    for key in ("scene", "scene_sha256", "scene_toml", "effects"):
        if key in reference.attrs:
            attrs[key] = reference.attrs[key]
    return io.probe_dataset(
        x[column_index], z[row_index], values,
        title=f"probe data, {strategy}",
        source=f"granular-pinn {io.project_version()} pipeline.sample",
        history=f"sampled {strategy} (seed {seed}, noise {noise}) from {reference.attrs.get('title', 'a reference')}",
        attrs=attrs,
    )


def read_probes(path: str | Path) -> xr.Dataset:
    """Read and validate a probe file (see :func:`pipeline.io.read_probes`)."""
    return io.read_probes(path)
