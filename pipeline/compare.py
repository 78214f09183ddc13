"""``pipeline compare A.nc B.nc``: the L2 relative difference of two field files.

Each file is read the way ``pipeline check`` and ``--reference`` read a field from
anywhere (:func:`pipeline.io.read_any_field`: aliases, ``--var NAME=SOURCE`` maps, units
brought to SI), with one scene's material for both (``--scene``, else the scene A
records, else ``pipe``). A is the reference: each figure is SPEC section 5's

    L2 = sqrt(mean((b - a)^2)) / sqrt(mean(a^2))

for u_x, u_z, eps_s, theta_s, and for the derived quantities of section 5 that both
files carry (their values, like every stage's, recomputed from each file's eps_s and
theta_s through the shared closures). Where the grids differ, the finer field is
averaged conservatively onto the coarser one, direction by direction (the mean of the
k_x x k_z fine cells each coarse cell covers, :func:`coarsened`); so the grids must
span one domain and one must refine the other by a whole factor in each direction.
Figures: the full field, the developed flow (above where ``pipeline check
--residual`` starts its developed region, text only) and equal z-bands of the
compared grid (:func:`pinn.consistency.z_bands`).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from pipeline import io
from pipeline.sample import cell_faces
from pipeline.score import l2_relative_error

#: The derived quantities of SPEC section 5, compared where both files carry them.
DERIVED_COMPARED = tuple(name for name in io.SCORED if name in io.DERIVED)
#: Coordinates agree when within this fraction of the finer grid's smallest cell.
GRID_TOLERANCE = 1e-3


def coarsened(fine: np.ndarray, factor: int | tuple[int, int]) -> np.ndarray:
    """Conservative average of (nz, nx) cells onto the grid ``factor`` times coarser
    (one factor for both directions, or (factor_z, factor_x)): each coarse cell the
    mean of the fine cells it covers, exact for uniform cells."""
    factor_z, factor_x = (factor, factor) if isinstance(factor, int) else factor
    nz, nx = fine.shape
    return fine.reshape(nz // factor_z, factor_z, nx // factor_x, factor_x).mean(axis=(1, 3))


def _describe(origin: str, dataset: xr.Dataset) -> str:
    x, z = dataset[io.X].values, dataset[io.Z].values
    (x_low, x_high), (z_low, z_high) = cell_faces(x), cell_faces(z)
    return (f"{origin} ({x.size}x{z.size} cells, x in [{x_low:.6g}, {x_high:.6g}] m, "
            f"z in [{z_low:.6g}, {z_high:.6g}] m)")


def _refinement(coarse: np.ndarray, fine: np.ndarray) -> int | str:
    """The whole factor by which the cell centres ``fine`` refine ``coarse``, or why
    they do not."""
    if fine.size % coarse.size:
        return f"{fine.size} and {coarse.size} cells are not whole multiples of one another"
    factor = fine.size // coarse.size
    tolerance = GRID_TOLERANCE * float(np.min(np.diff(fine)))
    if not np.allclose(cell_faces(coarse), cell_faces(fine), rtol=0.0, atol=tolerance):
        return "they span different domains"
    if not np.allclose(fine.reshape(coarse.size, factor).mean(axis=1), coarse, rtol=0.0, atol=tolerance):
        return f"the fine cells do not nest {factor} to a coarse one"
    return factor


def common_grid(a: xr.Dataset, b: xr.Dataset, origin_a: str, origin_b: str
                ) -> tuple[tuple[int, int], tuple[int, int]]:
    """The averaging factors (factor_z, factor_x) of A and of B that bring both onto
    the coarser grid in each direction; a :class:`BadInput` naming both files and
    their grids when the grids do not nest."""
    factors = {"a": [1, 1], "b": [1, 1]}
    for slot, axis in enumerate((io.Z, io.X)):
        centres_a, centres_b = a[axis].values, b[axis].values
        finer, coarse, fine = (("b", centres_a, centres_b) if centres_b.size >= centres_a.size
                               else ("a", centres_b, centres_a))
        factor = _refinement(coarse, fine)
        if isinstance(factor, str):
            raise BadInput(f"{_describe(origin_a, a)} and {_describe(origin_b, b)}: in {axis}, {factor}; "
                           f"compare needs grids over one domain, one refining the other by a whole "
                           f"factor in each direction")
        factors[finer][slot] = factor
    return tuple(factors["a"]), tuple(factors["b"])


def grid_label(nx: int, nz: int, factors_a: tuple[int, int], factors_b: tuple[int, int]) -> str:
    """``"80x560"``, followed by which file was averaged and by how much (x by z),
    e.g. ``"80x560 (B averaged 2x2)"``."""
    averaged = [f"{name} averaged {factor_x}x{factor_z}"
                for name, (factor_z, factor_x) in (("A", factors_a), ("B", factors_b))
                if (factor_z, factor_x) != (1, 1)]
    return f"{nx}x{nz}" + (f" ({', '.join(averaged)})" if averaged else "")


def l2_or_none(compared: np.ndarray, reference: np.ndarray) -> float | None:
    """SPEC section 5's L2 of ``compared`` against ``reference``; None where the
    reference is zero throughout (the ratio is undefined)."""
    if not np.any(reference != 0.0):
        return None
    return l2_relative_error(compared, reference)


def compare_fields(a: xr.Dataset, b: xr.Dataset, names, bands: int,
                   origin_a: str = "A", origin_b: str = "B") -> dict:
    """The SPEC section 7 ``compare --json`` figures of B against A (both contract
    Datasets): ``{"full_field": {q: L2}, "bands": [{"z_from", "z_to", q: L2, ...}],
    "grid": label}``, and ``"developed"`` ({q: L2} above
    :func:`pinn.consistency.default_developed_from`) with its ``"developed_from_z"``,
    which the command prints but leaves out of its JSON line."""
    from pinn.consistency import default_developed_from, z_bands

    factors_a, factors_b = common_grid(a, b, origin_a, origin_b)
    on_grid = {"a": {name: coarsened(np.asarray(a[name].values, dtype=np.float64), factors_a) for name in names},
               "b": {name: coarsened(np.asarray(b[name].values, dtype=np.float64), factors_b) for name in names}}
    z = (a if factors_a[0] == 1 else b)[io.Z].values
    nx = (a if factors_a[1] == 1 else b)[io.X].size
    try:
        band_rows = z_bands(z, bands)
    except ValueError as error:
        raise BadInput(f"--bands {bands}: {error}") from None
    developed_from = default_developed_from(z)

    def figures(rows: np.ndarray) -> dict[str, float | None]:
        return {name: l2_or_none(on_grid["b"][name][rows], on_grid["a"][name][rows]) for name in names}

    return {
        "full_field": figures(np.ones(z.size, dtype=bool)),
        "bands": [{"z_from": low, "z_to": high, **figures(rows)} for low, high, rows in band_rows],
        "grid": grid_label(nx, z.size, factors_a, factors_b),
        "developed": figures(z > developed_from),
        "developed_from_z": developed_from,
    }


def compared_names(raw_a: xr.Dataset, raw_b: xr.Dataset) -> tuple[str, ...]:
    """The four unknowns, and the derived quantities of section 5 both files carry."""
    shared = [name for name in DERIVED_COMPARED if name in raw_a.variables and name in raw_b.variables]
    return (*io.PRIMARY, *shared)


def _name_map(both: list[str], own: list[str], flag: str) -> dict[str, str]:
    return io.parse_name_map([*both, *own], origin=f"--var/{flag}")


def _table(result: dict, names, args: argparse.Namespace, grids: dict[str, str]) -> list[str]:
    def cell(value) -> str:
        return f"{'n/a':>9}" if value is None else f"{value:>9.3g}"

    lines = [f"{args.b} against {args.a}: L2 relative difference (SPEC section 5), on {result['grid']}",
             f"  A {grids['a']}", f"  B {grids['b']}",
             f"  {'region':<22}" + "".join(f"{name:>9}" for name in names)]
    rows = [("full field", result["full_field"]),
            (f"developed z > {result['developed_from_z']:.4g}", result["developed"])]
    rows += [(f"z {band['z_from']:.4g} - {band['z_to']:.4g}", band) for band in result["bands"]]
    for label, figures in rows:
        lines.append(f"  {label:<22}" + "".join(cell(figures[name]) for name in names))
    return lines


def main(args: argparse.Namespace) -> int:
    """``pipeline compare A.nc B.nc [--var ...] [--var-a ...] [--var-b ...] [--scene S]
    [--bands N] [--json]``."""
    from pipeline.check import band_count, field_scene
    from pipeline.stages import say

    bands = band_count(args)
    maps = {"a": _name_map(args.var, args.var_a, "--var-a"), "b": _name_map(args.var, args.var_b, "--var-b")}
    raw_a, raw_b = io.open_dataset(args.a), io.open_dataset(args.b)
    scene = field_scene(raw_a, args.a, args.scene)
    a, _ = io.read_any_field(args.a, scene.material, maps["a"])
    b, _ = io.read_any_field(args.b, scene.material, maps["b"])
    names = compared_names(raw_a, raw_b)
    result = compare_fields(a, b, names, bands, str(args.a), str(args.b))
    if args.json:
        print(json.dumps({key: result[key] for key in ("full_field", "bands", "grid")}), flush=True)
        return 0
    grids = {slot: f"{path}: {data[io.X].size}x{data[io.Z].size} cells"
             for slot, path, data in (("a", args.a, a), ("b", args.b, b))}
    for line in _table(result, names, args, grids):
        say(line)
    return 0
