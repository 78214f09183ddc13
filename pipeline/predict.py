"""A trained PINN as a field anyone can query: ``pipeline predict`` and a Python entry point.

The network is continuous in (x, z), so it can be read on any grid (finer than the
reference it was trained against, say) or at any points inside the scene's domain::

    pipeline predict results/pipe/heights8/model.h5 --grid 160x1120 --out fine.nc
    pipeline predict results/pipe/heights8/model.h5 --points probes.csv --out at_points.nc

From Python, without the pipeline's stages::

    from pipeline.predict import load_field
    field = load_field("results/pipe/heights8/model.h5")
    values = field([0.0, 0.01], [0.4, 0.4])   # dict: u_x, u_z, eps_s, theta_s, mu_s, ... (SI)

The scene (geometry, material, for the domain and the derived fields) is ``--scene``
when given, else the one recorded in the ``reconstruction.nc`` beside the model, else
``pipe``. Outputs are CF NetCDF: on a grid the SPEC section 6 field form, at points
the probe form (dim ``probe``) with the derived fields.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from cfd.errors import BadInput
from cfd.scene import Scene, load_scene, parse_scene
from pipeline import io


class TrainedField:
    """``field(x, z)`` -> the four fields and the derived ones at the points (SI)."""

    def __init__(self, model, scene: Scene, origin: str):
        self.model, self.scene, self.origin = model, scene, origin

    def __call__(self, x, z) -> dict[str, np.ndarray]:
        import torch

        from pinn.training import predict

        x, z = np.asarray(x, dtype=np.float64).ravel(), np.asarray(z, dtype=np.float64).ravel()
        check_points(x, z, self.scene, self.origin)
        dtype = next(self.model.parameters()).dtype
        points = torch.as_tensor(np.stack([x, z], axis=1), dtype=dtype)
        with torch.no_grad():
            values = predict(self.model, points)
        return io.add_derived({name: values[name] for name in io.PRIMARY}, self.scene.material)


def check_points(x: np.ndarray, z: np.ndarray, scene: Scene, origin: str) -> None:
    """Finite points inside the scene's domain, or one clear BadInput."""
    if x.shape != z.shape or x.size == 0:
        raise BadInput(f"{origin}: x and z must be equal, non-empty lists of points")
    finite = np.isfinite(x) & np.isfinite(z)
    if not np.all(finite):
        index = int(np.flatnonzero(~finite)[0])
        raise BadInput(f"{origin}: point {index} is not finite (x = {x[index]}, z = {z[index]})")
    half, height = 0.5 * scene.geometry.width, scene.geometry.height
    outside = (np.abs(x) > half) | (z < 0.0) | (z > height)
    if np.any(outside):
        index = int(np.flatnonzero(outside)[0])
        raise BadInput(f"{origin}: point {index} (x = {x[index]:g} m, z = {z[index]:g} m) lies outside the "
                       f"domain of scene {scene.name}: x in [{-half:g}, {half:g}] m, z in [0, {height:g}] m")


def scene_for(model_path: Path, scene: str | None) -> Scene:
    if scene:
        return load_scene(scene)
    beside = Path(model_path).parent / "reconstruction.nc"
    if beside.is_file():
        recorded = io.open_dataset(beside).attrs.get("scene_toml")
        if isinstance(recorded, str) and recorded.strip():
            return parse_scene(recorded, origin=f"{beside} (its scene_toml attribute)")
    return load_scene("pipe")


def load_field(model_path: str | Path, scene: str | None = None) -> TrainedField:
    """The trained network of a ``model.h5`` as a callable field (module docstring)."""
    from pipeline.train_stage import load_model

    model_path = Path(model_path)
    if not model_path.is_file():
        raise BadInput(f"{model_path}: model file not found")
    chosen = scene_for(model_path, scene)
    model = load_model(model_path, chosen)
    model.eval()
    return TrainedField(model, chosen, str(model_path))


def parse_grid(text: str) -> tuple[int, int]:
    try:
        nx, nz = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise BadInput(f"--grid {text}: expected NXxNZ, e.g. 160x1120") from None
    if nx < 1 or nz < 1:
        raise BadInput(f"--grid {text}: both counts must be positive")
    return nx, nz


def read_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """x and z (m) from a CSV file with a header naming columns ``x`` and ``z``."""
    if not path.is_file():
        raise BadInput(f"{path}: points file not found")
    lines = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not lines:
        raise BadInput(f"{path}: empty points file")
    header = [name.strip().lower() for name in lines[0].split(",")]
    if "x" not in header or "z" not in header:
        raise BadInput(f"{path}: the header must name columns 'x' and 'z' (m), got {lines[0]!r}")
    ix, iz = header.index("x"), header.index("z")
    x, z = [], []
    for number, line in enumerate(lines[1:], start=2):
        cells = line.split(",")
        if len(cells) != len(header):
            raise BadInput(f"{path}: line {number} has {len(cells)} columns, the header {len(header)}")
        try:
            x.append(float(cells[ix]))
            z.append(float(cells[iz]))
        except ValueError:
            raise BadInput(f"{path}: line {number}: not a number in x or z ({line!r})") from None
    return np.array(x), np.array(z)


def main(args: argparse.Namespace) -> int:
    if (args.grid is None) == (args.points is None):
        raise BadInput("pipeline predict: give exactly one of --grid NXxNZ or --points FILE.csv")
    field = load_field(args.model, args.scene)
    scene = field.scene
    provenance = {**io.scene_attributes(scene), "model": str(args.model),
                  "model_sha256": io.file_sha256(Path(args.model))}
    source = f"granular-pinn {io.project_version()} PINN reconstruction, evaluated by pipeline predict"
    if args.grid is not None:
        nx, nz = parse_grid(args.grid)
        # cell centres as the scene computes its own (so the reference grid is met exactly)
        on_grid = dataclasses.replace(scene, grid=dataclasses.replace(scene.grid, nx=nx, nz=nz))
        x, z = on_grid.x_centres, on_grid.z_centres
        xx, zz = np.meshgrid(x, z)
        values = field(xx, zz)
        dataset = io.field_dataset(x, z, {name: v.reshape(nz, nx) for name, v in values.items()},
                                   title=f"PINN reconstruction of scene {scene.name} on {nx} x {nz} cell centres",
                                   source=source, history=f"pipeline predict {args.model} --grid {args.grid}",
                                   attrs=provenance)
    else:
        x, z = read_points(Path(args.points))
        values = field(x, z)
        dataset = io.probe_dataset(x, z, values, title=f"PINN reconstruction of scene {scene.name} at {x.size} points",
                                   source=source, history=f"pipeline predict {args.model} --points {args.points}",
                                   attrs=provenance)
        for name in set(values) - set(io.PRIMARY):
            units, long_name = io.VARIABLES[name]
            dataset[name] = ((io.PROBE,), values[name], {"units": units, "long_name": f"{long_name} at the point"})
    io.write_atomic(dataset, args.out)
    print(f"predict   wrote        {args.out} ({x.size if args.points else f'{nx} x {nz}'} points)")
    return 0
