"""Where training from few probe rows goes from other starts: a diagnostic, not a
method (no budget uses it), for reading with :mod:`experiments.loss_reading`.

::

    python -m experiments.row_starts --scene pipe_coarse --reference REF.nc \\
        --probes results/pipe/heights2/probes.nc --out DIR --start rows [--walls]
    python -m experiments.row_starts ... --start every-cell

``--start rows``: the network is first fitted (``--prefit`` data-only steps) to the probe
rows interpolated linearly in z at every grid row between the lowest and the highest
(:func:`interpolated_rows`; what a user of the rows has), then trained on the probes
themselves. ``--start every-cell``: trained on every cell of the field file instead of
the probes (uses the answer on purpose: the network closest to the CFD field that also
lowers the residual, to read against the rows' own loss). Both train the budget's
recipe with the data weight held at 0.3 and no data-only steps (``--walls``: with the
wall conditions as residuals too) for ``--iterations``, one seed; each stage is an
ordinary resumable run (``DIR/prefit``, ``DIR/rows``, ``DIR/every-cell``).

Why: on ``pipe_coarse`` the rows start reaches a far lower heights2 loss than the
recipe's own run yet stays as cold at the wall; the every-cell network, hot at the
wall, reads about the same physics, so the two rows do not single out the flow
(docs/methods.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from cfd.scene import load_scene
from pinn import recipes
from pipeline import io, train_stage

#: The probe variables a pseudo-probe file carries.
NAMES = ("u_x", "u_z", "eps_s", "theta_s")
#: The data weight held through the run (the recipe's final weight).
HELD_DATA_WEIGHT = 0.3


def _pseudo_probes(values: dict[str, np.ndarray], x: np.ndarray, z: np.ndarray, like: xr.Dataset) -> xr.Dataset:
    """A probes dataset with ``like``'s attributes and variable units."""
    pseudo = xr.Dataset({name: ("probe", values[name]) for name in NAMES},
                        coords={"x": ("probe", x), "z": ("probe", z)}, attrs=dict(like.attrs))
    for name in (*NAMES, "x", "z"):
        pseudo[name].attrs = dict(like[name].attrs)
    return pseudo


def row_table(points: np.ndarray, values: np.ndarray, grid_z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Probe rows interpolated linearly in z: at every height of ``grid_z`` from the lowest
    probe row to the highest, each value between the two rows around it, at the rows'
    shared x. ``points`` (P, 2) are (x, z) of probes that lie in two or more rows with the
    same x positions (a heights layout); ``values`` (P, V). Returns (points, values) of
    the interpolated rows (a supervised row that is a height of ``grid_z`` carries its
    probes' values exactly), rows ordered by z and each by x. ValueError names a layout
    that is not rows."""
    points, values = np.asarray(points, dtype=np.float64), np.asarray(values, dtype=np.float64)
    heights = np.unique(points[:, 1])
    if heights.size < 2:
        raise ValueError(f"row interpolation needs at least two probe rows; these probes lie at z = "
                         f"{heights.tolist()}")
    rows = [np.flatnonzero(points[:, 1] == height) for height in heights]
    rows = [row[np.argsort(points[row, 0])] for row in rows]
    x = points[rows[0], 0]
    if any(row.size != x.size or not np.allclose(points[row, 0], x) for row in rows):
        raise ValueError(f"row interpolation needs every probe row at the same x positions (a heights "
                         f"layout, not scattered points): {len(rows)} rows of {sorted({r.size for r in rows})} "
                         f"probes")
    grid_z = np.unique(np.asarray(grid_z, dtype=np.float64))
    targets = grid_z[(grid_z >= heights[0]) & (grid_z <= heights[-1])]
    upper = np.clip(np.searchsorted(heights, targets, side="right"), 1, heights.size - 1)
    weight = (targets - heights[upper - 1]) / (heights[upper] - heights[upper - 1])
    table = np.stack([values[row] for row in rows])  # (rows, x, V)
    interpolated = (1.0 - weight)[:, None, None] * table[upper - 1] + weight[:, None, None] * table[upper]
    grid = np.stack([np.tile(x, targets.size), np.repeat(targets, x.size)], axis=1)
    return grid, interpolated.reshape(-1, values.shape[1])


def interpolated_rows(probes: xr.Dataset, grid_z: np.ndarray) -> xr.Dataset:
    """The probe rows interpolated linearly in z, at every height of ``grid_z`` from the
    lowest row to the highest, each between the two rows around it, at the rows' shared x
    (:func:`row_table`)."""
    points = np.stack([probes["x"].values, probes["z"].values], axis=1)
    values = np.stack([probes[name].values for name in NAMES], axis=1)
    try:
        grid, interpolated = row_table(points, values, grid_z)
    except ValueError as error:
        raise BadInput(f"row starts: {error}") from None
    return _pseudo_probes({name: interpolated[:, k] for k, name in enumerate(NAMES)}, grid[:, 0], grid[:, 1],
                          probes)


def every_cell(field: xr.Dataset, like: xr.Dataset) -> xr.Dataset:
    """Every cell of a field file as a probe."""
    x, z = np.meshgrid(field["x"].values, field["z"].values)
    values = {name: field[name].transpose("z", "x").values.ravel() for name in NAMES}
    return _pseudo_probes(values, x.ravel(), z.ravel(), like)


def _budget(name: str, iterations: int, **changes) -> str:
    """Register (in this process) the default budget with the recipe changed by ``changes``."""
    preset = dataclasses.replace(recipes.PRESETS[recipes.RECIPE], name=f"{recipes.RECIPE}+{name}", **changes)
    recipes.PRESETS[preset.name] = preset
    recipes.BUDGETS[name] = dataclasses.replace(recipes.BUDGETS["default"], name=name, preset=preset.name,
                                                 iterations=iterations, noisy_preset=None,
                                                 sparse_preset=None)
    return name


def _train(scene, reference: Path, probes: Path, out: Path, budget: str, seed: int, start=None) -> Path:
    """One resumable run; ``start``: a network to train on instead of a fresh one."""
    build = train_stage.build_model
    if start is not None:
        train_stage.build_model = lambda *args, **kwargs: start
    try:
        return train_stage.run_train(scene, reference, probes, out, budget=budget, resume=True, seed=seed,
                                     probes=train_stage._probe_label(probes, "rows"), progress=True)
    finally:
        train_stage.build_model = build


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.row_starts", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="pipe_coarse")
    parser.add_argument("--reference", required=True, help="the field file (its grid; every-cell: its values)")
    parser.add_argument("--probes", required=True, help="the probes.nc of the rows")
    parser.add_argument("--out", required=True, help="a directory for the runs")
    parser.add_argument("--start", choices=("rows", "every-cell"), default="rows")
    parser.add_argument("--walls", action="store_true", help="the wall conditions as residuals too")
    parser.add_argument("--iterations", type=int, default=9000)
    parser.add_argument("--prefit", type=int, default=2000, help="data-only steps on the interpolated rows")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        scene = load_scene(args.scene)
        reference, out = Path(args.reference), Path(args.out)
        field, probes = io.read_field(reference), train_stage._read_probes(Path(args.probes))
        out.mkdir(parents=True, exist_ok=True)
        then = _budget("held" + ("+walls" if args.walls else ""), args.iterations, data_warmup=0,
                       weight=recipes.DynamicWeight(w_max=HELD_DATA_WEIGHT, w_min=HELD_DATA_WEIGHT),
                       walls=args.walls)
        label = args.start + ("-walls" if args.walls else "")
        if args.start == "every-cell":
            cells = out / "every_cell.nc"
            io.write_atomic(every_cell(field, probes), cells)
            _train(scene, reference, cells, out / label, then, args.seed)
            return 0
        rows = out / "interpolated_rows.nc"
        io.write_atomic(interpolated_rows(probes, field["z"].values), rows)
        fit = _budget("prefit", args.prefit, data_warmup=args.prefit, polish_iterations=0)
        _train(scene, reference, rows, out / "prefit", fit, args.seed)
        start = train_stage.load_model(out / "prefit" / "model.h5", scene).float()
        _train(scene, reference, Path(args.probes), out / label, then, args.seed, start=start)
    except BadInput as error:
        print(f"row_starts: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
