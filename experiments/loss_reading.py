"""How well trained networks satisfy one probe set's training loss, read on a field
file's grid: the unweighted physics (each equation's mean squared residual over its
global scale, :func:`pinn.residuals.residual_scales`, with or without the temperature
scaling of the energy residual), where in z it lies, and the data misfit against the
probes (:func:`pinn.losses.data_losses`).

::

    python -m experiments.loss_reading --scene pipe --reference results/reference/pipe.nc \\
        --probes results/pipe/heights2/probes.nc results/pipe/heights2/model.h5 \\
        results/pipe/heights8/model.h5 [--thetares]

Why: a model trained on more probes, read against the heights2 probes, tells whether
training from two heights missed a lower minimum of its own loss (an optimisation
failure) or found the lowest one (a loss that does not single out the flow). Only
what a user has enters: the networks, the probes, the grid's coordinates (not its
values). Each line also gives the mean theta_s and eps_s of the wall layer (the outer
``WALL_LAYER`` of the half-width) over ``LAYER_Z``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from cfd.errors import BadInput
from cfd.scene import Scene, load_scene
from pinn.residuals import EQUATIONS, jet_residuals, residual_scales
from pinn.losses import TrainingProblem, data_losses, energy_scaled
from pipeline import io
from pipeline.train_stage import _probe_arrays, _read_probes, collocation_points, load_model

#: Lower edges (m) of the z bands the physics is read in; the last runs to the top.
BAND_EDGES = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
#: The wall layer: the outer share of the half-width, over this z range (m).
WALL_LAYER = 0.08
LAYER_Z = (0.05, 0.5)
#: Points per residual evaluation.
CHUNK = 8192


def band_index(z: np.ndarray) -> np.ndarray:
    """The band of :data:`BAND_EDGES` each height lies in (the top band is closed)."""
    return np.clip(np.searchsorted(BAND_EDGES, z, side="right") - 1, 0, len(BAND_EDGES) - 1)


def read_loss(model, scene: Scene, points: np.ndarray, probe_points: np.ndarray, probe_values: np.ndarray,
              thetares: bool = False) -> dict:
    """The reading of one network (see the module docstring), as plain numbers."""
    model = model.double()
    problem = TrainingProblem.from_arrays(scene, points, probe_points, probe_values, dtype=torch.float64)
    residuals_of = energy_scaled(jet_residuals) if thetares else jet_residuals
    scales = residual_scales(scene)
    squares = {equation: [] for equation in EQUATIONS}
    for start in range(0, len(points), CHUNK):
        residuals = residuals_of(model, problem.collocation[start:start + CHUNK], scene)
        for equation in EQUATIONS:
            squares[equation].append(((residuals[equation] / scales[equation]) ** 2).detach().numpy())
    squares = {equation: np.concatenate(parts) for equation, parts in squares.items()}
    total = sum(squares.values())
    band = band_index(points[:, 1])
    with torch.no_grad():
        data = {name: float(value) for name, value in data_losses(model, problem).items()}
        fields = model(problem.collocation)
    half = scene.geometry.width / 2.0
    layer = (np.abs(points[:, 0]) > (1.0 - WALL_LAYER) * half) & (points[:, 1] > LAYER_Z[0]) \
        & (points[:, 1] < LAYER_Z[1])
    return {
        "physics": float(total.mean()),
        **{f"physics_{equation}": float(values.mean()) for equation, values in squares.items()},
        "bands": [float(total[band == k].mean()) if np.any(band == k) else float("nan")
                  for k in range(len(BAND_EDGES))],
        "band_counts": [int(np.sum(band == k)) for k in range(len(BAND_EDGES))],
        **data,
        "wall_layer_theta_s": float(fields.theta_s.numpy()[layer].mean()) if layer.any() else float("nan"),
        "wall_layer_eps_s": float(fields.eps_s.numpy()[layer].mean()) if layer.any() else float("nan"),
    }


def _line(path: str, reading: dict) -> str:
    edges = [*BAND_EDGES, None]
    bands = " ".join(f"{lo:g}-{'top' if hi is None else f'{hi:g}'}: {value:.2e}"
                     for lo, hi, value in zip(edges[:-1], edges[1:], reading["bands"]))
    equations = " ".join(f"{equation} {reading[f'physics_{equation}']:.2e}" for equation in EQUATIONS)
    return (f"{path}\n  physics {reading['physics']:.3e} ({equations})  data {reading['loss_data']:.3e}\n"
            f"  by z band (m): {bands}\n"
            f"  wall layer: theta_s {reading['wall_layer_theta_s']:.4g}, eps_s {reading['wall_layer_eps_s']:.4g}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.loss_reading", description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="model.h5 files of trained networks")
    parser.add_argument("--scene", default="pipe")
    parser.add_argument("--reference", required=True, help="a field file whose grid the physics is read on")
    parser.add_argument("--probes", required=True, help="the probes.nc whose data misfit is read")
    parser.add_argument("--thetares", action="store_true", help="the energy residual over the network's theta_s")
    args = parser.parse_args(argv)
    try:
        scene = load_scene(args.scene)
        points = collocation_points(io.read_field(args.reference))
        probe_points, probe_values = _probe_arrays(_read_probes(Path(args.probes)), args.probes)
        for path in args.models:
            if not Path(path).is_file():
                raise BadInput(f"{path}: no such model file")
            print(_line(path, read_loss(load_model(Path(path), scene), scene, points, probe_points, probe_values,
                                        args.thetares)))
    except BadInput as error:
        print(f"loss_reading: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
