"""A small inverse problem on the pipe scene for the PINN's unit tests: collocation
points and probes drawn uniformly, probe values shaped like the paper's flow (a fast,
dense core and a hot, dilute wall layer), in float64."""

from __future__ import annotations

import numpy as np
import torch

from cfd.scene import load_scene
from pinn.losses import TrainingProblem

SCENE = load_scene("pipe")


def small_problem(seed: int = 0, collocation: int = 300, probes: int = 40) -> TrainingProblem:
    rng = np.random.default_rng(seed)

    def uniform(n):
        return np.stack([rng.uniform(-0.06, 0.06, n), rng.uniform(0.0, 0.84, n)], axis=1)

    points = uniform(probes)
    core = 1.0 - (points[:, 0] / 0.06) ** 2
    values = np.stack([np.zeros(probes), 2.0 * core, 0.1 + 0.3 * core, 1e-3 + 0.05 * (1.0 - core)], axis=1)
    return TrainingProblem.from_arrays(SCENE, uniform(collocation), points, values, dtype=torch.float64)
