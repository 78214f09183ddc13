"""Where the physics is enforced each step: the collocation minibatch.

``batch`` cell centres drawn uniformly with replacement from the whole pool (every
cell centre) every step, from the training's seeded generator, so that a resumed run
draws what the straight one did. Residual-adaptive draws (RAD) were measured and not
kept (docs/methods.md#rad).
"""

from __future__ import annotations

import torch


class CollocationSampler:
    """The minibatch of collocation points of each physics step; ``batch`` None: the
    whole pool every step (the paper's full batch)."""

    def __init__(self, problem, batch: int | None):
        self.problem, self.batch = problem, batch

    def draw(self, step: int, generator: torch.Generator) -> torch.Tensor:
        pool = self.problem.collocation
        if self.batch is None:
            return pool
        index = torch.randint(pool.shape[0], (self.batch,), generator=generator)
        return pool[index.to(pool.device)]
