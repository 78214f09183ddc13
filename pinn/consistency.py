"""How well a gridded field satisfies a scene's steady KTGF equations.

The residual is the one the PINN is trained on (:func:`pinn.residuals.steady_residuals`,
SPEC section 1 with the corrected sign), evaluated with finite-difference jets on the
field's own grid (fourth-order central differences inside a uniform grid, second
order next to its edges and on a stretched one:
:func:`pinn.residuals.axis_derivatives`). For each
equation the figure is

    r = RMS(residual) / max_terms RMS(term)

over a region: 0 for a field that solves the equations exactly, about 1 for one that
ignores them. Where every term of an equation vanishes (a uniform flow, say), the
round-off of the differences would make that ratio 0/0; terms are therefore measured
against at least ROUND_OFF_FLOOR times the equation's characteristic scale (SPEC
section 4, :func:`pinn.residuals.residual_scales`). Momentum and energy are taken in the non-conservative form (their
residual minus u e_mass, resp. 3/2 Theta e_mass), so that the part of the
finite-difference mass imbalance they inherit is not counted twice.

Regions: ``developed``, the cells above ``developed_from_z`` and two cells or more off
the walls and the outlet (the one-sided differences and the wall layer's unresolved
curvature are left out), and ``whole``, every cell of the grid. Optionally ``bands``:
equal z-bands over the grid's height, each the cells two or more off the walls, the
inlet and the outlet, each figure relative to the largest term over its own band, so
that the inlet shock and the developed flow each read on their own scale.
"""

from __future__ import annotations

import numpy as np

from cfd.scene import Scene
from pinn.residuals import EQUATIONS, finite_difference_residuals, residual_scales

#: The paper's inlet-development section ends at z = 0.15 m of its 0.84 m channel
#: (SPEC section 2); by default the developed region starts at that fraction of the
#: field's height.
DEVELOPED_FRACTION = 0.15 / 0.84

PRIMARY_FIELDS = ("u_x", "u_z", "eps_s", "theta_s")

#: Fraction of an equation's characteristic scale below which its terms count as zero
#: (finite differences of a uniform field on a grid with round-off in its
#: coordinates leave about 1e-15 of the scale).
ROUND_OFF_FLOOR = 1e-9


def equation_balance(x: np.ndarray, z: np.ndarray, fields: dict[str, np.ndarray], scene: Scene
                     ) -> dict[str, dict[str, np.ndarray]]:
    """Per equation, its terms on the grid (arrays (len(z), len(x))), the momentum and
    energy ones with the carried mass imbalance taken out (module docstring)."""
    balance = finite_difference_residuals(x, z, {name: fields[name] for name in PRIMARY_FIELDS}, scene,
                                          terms=True)
    mass = sum(balance["mass"].values())
    carried = {"momentum_x": fields["u_x"] * mass, "momentum_z": fields["u_z"] * mass,
               "energy": 1.5 * fields["theta_s"] * mass}
    for equation, share in carried.items():
        balance[equation]["carried_mass_imbalance"] = -share
    return balance


def default_developed_from(z: np.ndarray) -> float:
    """DEVELOPED_FRACTION of the field's height (z of its last cell face, assuming
    uniform cells): where the developed region starts unless told otherwise."""
    top = float(z[-1] + 0.5 * (z[-1] - z[-2]))
    return DEVELOPED_FRACTION * top


def z_bands(z: np.ndarray, count: int) -> list[tuple[float, float, np.ndarray]]:
    """``count`` equal bands in z over the grid's height (from its first cell face to
    its last, assuming uniform cells), each the rows whose centres it holds (a centre
    on a band's edge goes to the band above): (z_from, z_to, rows) each, ``rows`` a
    mask over ``z`` and z_from, z_to the outer faces of those rows, so the bands are
    equal to within a cell and tile the grid. A ValueError when ``count`` is below 1
    or a band holds no cell centre."""
    if count < 1:
        raise ValueError(f"{count} bands: at least one is needed")
    faces = np.concatenate([[z[0] - 0.5 * (z[1] - z[0])], 0.5 * (z[1:] + z[:-1]),
                            [z[-1] + 0.5 * (z[-1] - z[-2])]])
    # to the picometre: the faces of centres like (j + 1/2) dz carry round-off (-1e-19 m);
    # + 0.0: no -0.0
    faces = np.round(faces, 12) + 0.0
    bottom, top = faces[0], faces[-1]
    # the 1e-9 puts a centre on an edge (nz / count not whole) above it whatever its round-off
    index = np.minimum(np.floor((z - bottom) / (top - bottom) * count + 1e-9).astype(int), count - 1)
    bands = []
    for band in range(count):
        rows = index == band
        if not np.any(rows):
            low, high = bottom + (top - bottom) * band / count, bottom + (top - bottom) * (band + 1) / count
            raise ValueError(f"{count} bands: the band z in [{low:.4g}, {high:.4g}) m holds none of the "
                             f"field's {len(z)} rows")
        held = np.flatnonzero(rows)
        bands.append((float(faces[held[0]]), float(faces[held[-1] + 1]), rows))
    return bands


def interior_region(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Mask (len(z), len(x)) of the cells two or more off the walls, the inlet and the
    outlet, where the differences are central."""
    dx, dz = x[1] - x[0], z[1] - z[0]
    rows = (z > z[0] + 1.5 * dz) & (z < z[-1] - 1.5 * dz)
    columns = (x > x[0] + 1.5 * dx) & (x < x[-1] - 1.5 * dx)
    return rows[:, None] & columns[None, :]


def developed_region(x: np.ndarray, z: np.ndarray, developed_from_z: float) -> np.ndarray:
    """Mask (len(z), len(x)) of the developed region (module docstring)."""
    dx, dz = x[1] - x[0], z[1] - z[0]
    rows = (z > developed_from_z) & (z < z[-1] - 1.5 * dz)
    columns = (x > x[0] + 1.5 * dx) & (x < x[-1] - 1.5 * dx)
    return rows[:, None] & columns[None, :]


def _rms(values: np.ndarray, region: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(values)[region] ** 2)))


def largest_term(terms: dict[str, np.ndarray], region: np.ndarray, scale: float) -> float:
    """The RMS over ``region`` of an equation's largest physical term, at least
    ROUND_OFF_FLOOR ``scale``: what its residual is measured against."""
    physical = [_rms(term, region) for name, term in terms.items() if name != "carried_mass_imbalance"]
    return max(max(physical), ROUND_OFF_FLOOR * scale)


def relative_residuals(balance: dict[str, dict[str, np.ndarray]], region: np.ndarray,
                       scales: dict[str, float]) -> dict[str, float]:
    """RMS residual over ``region`` relative to the RMS of the largest term (at least
    ROUND_OFF_FLOOR ``scales[equation]``), per equation."""
    if not np.any(region):
        raise ValueError("the region holds no cell")
    return {equation: _rms(sum(balance[equation].values()), region)
            / largest_term(balance[equation], region, scales[equation]) for equation in EQUATIONS}


def band_regions(x: np.ndarray, z: np.ndarray, count: int) -> list[tuple[float, float, np.ndarray]]:
    """(z_from, z_to, mask (len(z), len(x))) of each of ``count`` z-bands
    (:func:`z_bands`), its cells those of :func:`interior_region`; a ValueError when a
    band holds none."""
    interior = interior_region(x, z)
    regions = []
    for low, high, rows in z_bands(z, count):
        region = interior & rows[:, None]
        if not np.any(region):
            raise ValueError(f"{count} bands: the band z in [{low:.4g}, {high:.4g}) m holds no cell two or more "
                             f"off the walls, the inlet and the outlet")
        regions.append((low, high, region))
    return regions


def band_residuals(balance: dict[str, dict[str, np.ndarray]], x: np.ndarray, z: np.ndarray, count: int,
                   scales: dict[str, float]) -> list[dict[str, float]]:
    """Per z-band (:func:`band_regions`): ``{"z_from": .., "z_to": .., equation: r,
    ...}``, each r the band's RMS residual over the RMS of the equation's largest term
    over that band, as for the regions."""
    return [{"z_from": low, "z_to": high, **relative_residuals(balance, region, scales)}
            for low, high, region in band_regions(x, z, count)]


def field_consistency(x: np.ndarray, z: np.ndarray, fields: dict[str, np.ndarray], scene: Scene,
                      developed_from_z: float | None = None, bands: int | None = None) -> dict:
    """The SPEC section 7 ``check --residual`` figures of a gridded field:
    ``{"developed": {equation: r}, "whole": {equation: r}, "developed_from_z": z0}``,
    and with ``bands`` a ``"bands"`` list (:func:`band_residuals`).
    ``developed_from_z`` defaults to :func:`default_developed_from`."""
    return consistency_maps(x, z, fields, scene, developed_from_z, bands)[0]


def consistency_maps(x: np.ndarray, z: np.ndarray, fields: dict[str, np.ndarray], scene: Scene,
                     developed_from_z: float | None = None, bands: int | None = None
                     ) -> tuple[dict, dict[str, np.ndarray], np.ndarray]:
    """:func:`field_consistency`'s figures, and from the same balance, per equation,
    the residual of every cell (len(z), len(x)) over the RMS of the equation's largest
    term in the developed region (where a field breaks the equations; a map's RMS over
    that region is its figure), and the developed region's mask."""
    if developed_from_z is None:
        developed_from_z = default_developed_from(z)
    balance = equation_balance(x, z, fields, scene)
    developed = developed_region(x, z, developed_from_z)
    everywhere = np.ones((len(z), len(x)), dtype=bool)
    scales = residual_scales(scene)
    figures = {
        "developed": relative_residuals(balance, developed, scales),
        "whole": relative_residuals(balance, everywhere, scales),
        "developed_from_z": float(developed_from_z),
    }
    if bands is not None:
        figures["bands"] = band_residuals(balance, x, z, bands, scales)
    maps = {equation: sum(balance[equation].values()) / largest_term(balance[equation], developed, scales[equation])
            for equation in EQUATIONS}
    return figures, maps, developed
