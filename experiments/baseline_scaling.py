"""The thin-plate-spline baseline's coordinate scaling, chosen by held-out probes alone
(pipeline/baseline.py): for each committed random640 probe set, eight folds, each eighth
of the probes left out in turn, the spline fitted to the rest in the unit square (x / W,
z / H) and in metres; the RMS relative error at the left-out probes of u_z / eps_s /
theta_s. No reference field enters it.

    python -m experiments.baseline_scaling
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RBFInterpolator

from pipeline import io

NAMES = ("u_x", "u_z", "eps_s", "theta_s")
SCALES = {"unit square": (0.12, 0.84), "metres": (1.0, 1.0)}


def held_out_errors(probes, scale: tuple[float, float], folds: int = 8, seed: int = 0) -> list[float]:
    x, z = probes[io.X].values, probes[io.Z].values
    values = np.stack([probes[name].values for name in NAMES], axis=1)
    fold = np.random.default_rng(seed).permutation(x.size) % folds
    points = np.stack([x / scale[0], z / scale[1]], axis=1)
    predicted = np.empty_like(values)
    for k in range(folds):
        out = fold == k
        predicted[out] = RBFInterpolator(points[~out], values[~out], kernel="thin_plate_spline")(points[out])
    return [float(np.sqrt(np.mean((predicted[:, i] - values[:, i]) ** 2) / np.mean(values[:, i] ** 2)))
            for i in range(len(NAMES))]


def main() -> int:
    for run in ("random640", "random640_seed1", "random640_seed2"):
        probes = io.read_probes(f"results/pipe/{run}/probes.nc")
        errors = {label: held_out_errors(probes, scale) for label, scale in SCALES.items()}
        print(run, "; ".join(f"{label}: " + " / ".join(f"{e:.3g}" for e in values[1:])
                             for label, values in errors.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
