"""The probes alone, interpolated onto the reference grid with no physics: the baseline
beside every score (SPEC section 7, ``scores.json["baseline"]``).

What the physics buys is the PINN's error against this one, so it is the plainest
interpolant a user with the probes would reach for, with one method per probe layout:

- ``linear-in-z``, for probes that fill whole rows of cells (``heights8|6|4|2``): at a
  probe row the field is the probes; between two probe rows it is linear in z, column by
  column; below the lowest row and above the highest it holds that row's values (a
  constant extrapolation: a linear one from the two lowest rows drives theta_s
  negative in the four inlet rows below the lowest probe row of every ``pipe`` layout).
- ``thin-plate-spline``, for any other layout (``random640``, or rows with cells
  missing): ``scipy.interpolate.RBFInterpolator(..., kernel="thin_plate_spline")``
  with no smoothing, so it passes through every probe, in scaled coordinates
  ``(x / W, z / H)``, W and H the domain's width and height between the reference
  grid's outermost cell faces: the domain becomes a unit square. The scaling is the
  one held-out probes choose: leaving out each eighth of a random640 set in turn, the
  spline in metres (or any one scale for both axes) misses the left-out probes by more
  in every quantity, on all three seeds' sets (``python -m experiments.baseline_scaling``;
  no reference field enters it). Each of u_x, u_z, eps_s,
  theta_s is interpolated on its own (one linear system, one right-hand side each).

Noisy probes are interpolated as given: that is what a user has. The spline can
overshoot where the probes are sparse; the closures need ``0 <= eps_s < eps_max`` and
``theta_s >= 0``, so :func:`admissible_fields` clamps there and counts the cells it
moved. Derived quantities come from the shared closures (:func:`pipeline.io.add_derived`),
as the reconstruction's and the reference's do, so the baseline is scored on every
quantity the PINN is.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from cfd import closures
from cfd.errors import BadInput
from cfd.scene import Material
from pipeline import io
from pipeline.sample import cell_faces

LINEAR_IN_Z = "linear-in-z"
THIN_PLATE_SPLINE = "thin-plate-spline"
METHODS = (LINEAR_IN_Z, THIN_PLATE_SPLINE)


def _on_centres(values: np.ndarray, centres: np.ndarray) -> np.ndarray | None:
    """The index of the cell centre each value lies on (within a millionth of the
    smallest cell), or None when one of them lies on none."""
    index = np.clip(np.searchsorted(centres, values), 1, centres.size - 1)
    index = np.where(np.abs(values - centres[index - 1]) <= np.abs(values - centres[index]), index - 1, index)
    tolerance = 1e-6 * float(np.min(np.diff(centres)))
    return index if np.all(np.abs(values - centres[index]) <= tolerance) else None


def probe_rows(probe_x: np.ndarray, probe_z: np.ndarray, x: np.ndarray, z: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """Whether the probes fill whole rows of the (z, x) grid of cell centres ``x``, ``z``:
    (the rows, increasing; for each row, the probe index of each column), or None when
    they do not (a probe off the cell centres, a row with a cell missing or twice)."""
    rows, columns = _on_centres(probe_z, z), _on_centres(probe_x, x)
    if rows is None or columns is None:
        return None
    filled = np.unique(rows)
    order = np.full((filled.size, x.size), -1)
    for k, row in enumerate(filled):
        members = np.flatnonzero(rows == row)
        if members.size != x.size or np.unique(columns[members]).size != x.size:
            return None
        order[k, columns[members]] = members
    return filled, order


def linear_in_z(row_z: np.ndarray, row_values: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Values on the rows ``z`` (shape (len(z), nx)) from the probe rows at heights
    ``row_z`` (increasing, at least two) holding ``row_values`` (shape (len(row_z), nx)):
    linear in z between two rows, column by column, exactly the probes at a row, and
    the nearest row's values below the lowest and above the highest."""
    upper = np.clip(np.searchsorted(row_z, z), 1, row_z.size - 1)
    lower = upper - 1
    weight = np.clip((z - row_z[lower]) / (row_z[upper] - row_z[lower]), 0.0, 1.0)[:, None]
    return (1.0 - weight) * row_values[lower] + weight * row_values[upper]


def thin_plate_spline(points: np.ndarray, values: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The thin-plate-spline RBF interpolant (no smoothing, with the kernel's affine
    part) of ``values`` (shape (n, k): k quantities, each on its own) at ``points``
    (shape (n, 2)), evaluated at ``targets`` (shape (m, 2)); exact at the points and
    for any affine field. Raises :class:`numpy.linalg.LinAlgError` when the points
    cannot carry it (fewer than three, all on one line, or two at the same place)."""
    from scipy.interpolate import RBFInterpolator

    return RBFInterpolator(points, values, kernel="thin_plate_spline")(targets)


def admissible_fields(fields: dict[str, np.ndarray], eps_max: float) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The fields with eps_s clamped into [0, eps_max * closures.PACKING_RATIO_LIMIT]
    and theta_s to at least 0, where the closures are defined (g0 diverges at packing,
    the conductivity takes sqrt(theta_s)); and how many cells each clamp moved. An
    interpolant of admissible probes leaves the range only by overshooting."""
    upper = eps_max * closures.PACKING_RATIO_LIMIT
    eps_s, theta_s = fields["eps_s"], fields["theta_s"]
    moved = {"eps_s": int(np.count_nonzero((eps_s < 0.0) | (eps_s > upper))),
             "theta_s": int(np.count_nonzero(theta_s < 0.0))}
    return {**fields, "eps_s": np.clip(eps_s, 0.0, upper), "theta_s": np.maximum(theta_s, 0.0)}, moved


def interpolate_probes(probes: xr.Dataset, x: np.ndarray, z: np.ndarray, origin: str = "probes"
                       ) -> tuple[dict[str, np.ndarray], str]:
    """The four primary fields on the (z, x) grid of cell centres ``x``, ``z`` (m) from
    the probes alone, and the method used (:data:`METHODS`; module docstring). A probe
    file that no method can carry is a :class:`BadInput` naming ``origin``."""
    for name in (io.X, io.Z, *io.PRIMARY):
        if name not in probes.variables:
            raise BadInput(f"{origin}: variable '{name}' is missing")
        if not np.all(np.isfinite(np.asarray(probes[name].values, dtype=np.float64))):
            raise BadInput(f"{origin}: variable '{name}' has NaN or inf values; the baseline cannot "
                           f"interpolate them")
    probe_x = np.asarray(probes[io.X].values, dtype=np.float64)
    probe_z = np.asarray(probes[io.Z].values, dtype=np.float64)
    values = {name: np.asarray(probes[name].values, dtype=np.float64) for name in io.PRIMARY}
    rows = probe_rows(probe_x, probe_z, x, z)
    if rows is not None:
        filled, order = rows
        if filled.size < 2:
            raise BadInput(f"{origin}: the probes fill a single row (z = {z[filled[0]]:.6g} m); the "
                           f"baseline's interpolation in z needs at least two rows")
        return {name: linear_in_z(z[filled], values[name][order], z) for name in io.PRIMARY}, LINEAR_IN_Z
    (x_low, x_high), (z_low, z_high) = cell_faces(x), cell_faces(z)
    scale = np.array([x_high - x_low, z_high - z_low])
    grid_x, grid_z = np.meshgrid(x, z)
    targets = np.column_stack([grid_x.ravel(), grid_z.ravel()]) / scale
    stacked = np.column_stack([values[name] for name in io.PRIMARY])
    try:
        spline = thin_plate_spline(np.column_stack([probe_x, probe_z]) / scale, stacked, targets)
    except (np.linalg.LinAlgError, ValueError) as error:
        raise BadInput(f"{origin}: the {probe_x.size} probes cannot carry a thin-plate spline (fewer than "
                       f"three, all on one line, or two at one place): {error}") from None
    return ({name: spline[:, k].reshape(z.size, x.size) for k, name in enumerate(io.PRIMARY)},
            THIN_PLATE_SPLINE)


def baseline_fields(probes: xr.Dataset, reference: xr.Dataset, material: Material,
                    origin: str = "probes") -> xr.Dataset:
    """The baseline as a SPEC section 6 field Dataset on the reference's grid: the
    probes interpolated (:func:`interpolate_probes`), clamped where the closures need
    it (:func:`admissible_fields`), and every derived field from the shared closures.
    Attributes ``baseline_method`` and ``baseline_clamped_<name>`` (cells moved)."""
    x = np.asarray(reference[io.X].values, dtype=np.float64)
    z = np.asarray(reference[io.Z].values, dtype=np.float64)
    primary, method = interpolate_probes(probes, x, z, origin)
    primary, moved = admissible_fields(primary, material.eps_max)
    attrs = {key: reference.attrs[key] for key in ("scene", "scene_sha256", "scene_toml") if key in reference.attrs}
    attrs.update({"baseline_method": method, **{f"baseline_clamped_{name}": count for name, count in moved.items()}})
    return io.field_dataset(x, z, io.add_derived(primary, material),
                            title=f"baseline: {probes.attrs.get('strategy', 'probes')} interpolated ({method})",
                            source=f"granular-pinn {io.project_version()} pipeline.baseline",
                            history=f"interpolated {origin} with {method}, no physics", attrs=attrs)
