"""Levenberg-Marquardt steps on a residual vector: the second-order finish's core.

The PINN's loss is a sum of squares, L(theta) = ||r(theta)||^2, r the scaled residuals
at the collocation points and the scaled misfits at the probes. A Gauss-Newton step
with Levenberg-Marquardt damping lambda solves

    (J^T J + lambda I) delta = -J^T r,          J = dr/dtheta  (m x P),

which the Woodbury identity turns into the m x m system of the residual space,

    delta = -J^T (J J^T + lambda I)^-1 r,

the smaller one while m < P (Jnini, Vella & Zeinhofer 2024). With many more rows than
parameters, which converging the physics needs (../shared/OPTIMISERS.md), neither is
formed: :func:`lm_direction` runs conjugate gradients on the parameter-space system,
each iteration one Jacobian-vector product (forward mode) and one vector-Jacobian
product (reverse mode) over the rows. :func:`dense_directions` forms both systems, for
checks on small problems. :class:`LevenbergMarquardt` accepts a step when the loss
falls (lambda divided by ``shrink``) and rejects it otherwise (lambda times ``grow``).

Not in a recipe yet: the finish is to be chosen on pipe_coarse by the reconstruction's
residual on every cell centre and by held-out rows (issue 51).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch.func import jvp, vjp

ResidualFunction = Callable[[torch.Tensor], torch.Tensor]


class _Reparametrised:
    """The model with its parameters replaced by the given tensors while inside, so that
    a residual function written against the model (any of its methods) sees them and
    forward- and reverse-mode derivatives flow to them."""

    def __init__(self, model: torch.nn.Module, values: dict[str, torch.Tensor]):
        self.model, self.values, self.saved = model, values, {}

    def __enter__(self):
        for name, value in self.values.items():
            module, attribute = self._owner(name)
            self.saved[name] = module._parameters[attribute]
            module._parameters[attribute] = value
        return self.model

    def __exit__(self, *exc) -> bool:
        for name, value in self.saved.items():
            module, attribute = self._owner(name)
            module._parameters[attribute] = value
        return False

    def _owner(self, name: str):
        *path, attribute = name.split(".")
        module = self.model
        for part in path:
            module = getattr(module, part)
        return module, attribute


def residual_function(model: torch.nn.Module, residuals: Callable[[torch.nn.Module], torch.Tensor]
                      ) -> tuple[torch.Tensor, ResidualFunction, Callable[[torch.Tensor], None]]:
    """(theta0, r, load): the model's trainable parameters as one vector, the residual
    vector ``residuals(model)`` as a function of such a vector, and a function that
    writes a vector back into the model's parameters."""
    named = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
    shapes, sizes = [p.shape for _, p in named], [p.numel() for _, p in named]

    def unflatten(vector: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: part.view(shape) for (name, _), part, shape in zip(named, torch.split(vector, sizes), shapes)}

    def r(vector: torch.Tensor) -> torch.Tensor:
        with _Reparametrised(model, unflatten(vector)):
            return residuals(model)

    @torch.no_grad()
    def load(vector: torch.Tensor) -> None:
        for (_, parameter), part in zip(named, torch.split(vector, sizes)):
            parameter.copy_(part.view(parameter.shape))

    theta = torch.cat([p.detach().reshape(-1) for _, p in named])
    return theta, r, load


def jacobian(r: ResidualFunction, theta: torch.Tensor) -> torch.Tensor:
    """The dense m x P Jacobian of ``r`` at ``theta`` (small problems and tests only)."""
    return torch.autograd.functional.jacobian(r, theta, vectorize=True)


def dense_directions(r: ResidualFunction, theta: torch.Tensor, damping: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The Levenberg-Marquardt step solved in parameter space and in residual space
    (the module docstring's two forms), for checking one against the other."""
    J, residual = jacobian(r, theta), r(theta).detach()
    m, p = J.shape
    parameter_space = -torch.linalg.solve(J.T @ J + damping * torch.eye(p, dtype=J.dtype), J.T @ residual)
    residual_space = -J.T @ torch.linalg.solve(J @ J.T + damping * torch.eye(m, dtype=J.dtype), residual)
    return parameter_space, residual_space


def lm_direction(r: ResidualFunction, theta: torch.Tensor, damping: float, iterations: int = 50,
                 tolerance: float = 1e-10) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(delta, r(theta), CG iterations): (J^T J + lambda I) delta = -J^T r by conjugate
    gradients, matrix-free (one JVP and one VJP an iteration), stopped when the
    residual of the normal equations falls below ``tolerance`` of its start."""
    residual, pullback = vjp(r, theta)
    residual = residual.detach()

    def normal(v: torch.Tensor) -> torch.Tensor:
        _, Jv = jvp(r, (theta,), (v,))
        return pullback(Jv.detach())[0] + damping * v

    b = -pullback(residual)[0]
    x = torch.zeros_like(theta)
    rest, direction = b.clone(), b.clone()
    start = rest_norm = float(rest @ rest)
    done = 0
    for done in range(1, iterations + 1):
        if rest_norm <= tolerance ** 2 * start:   # also a zero gradient: nothing to solve
            done -= 1
            break
        product = normal(direction)
        curvature = float(direction @ product)
        if curvature <= 0.0:   # J^T J + lambda I is positive definite; round-off only
            break
        alpha = rest_norm / curvature
        x = x + alpha * direction
        rest = rest - alpha * product
        new_norm = float(rest @ rest)
        if new_norm <= tolerance ** 2 * start:
            break
        direction = rest + (new_norm / rest_norm) * direction
        rest_norm = new_norm
    return x, residual, done


@dataclass
class LevenbergMarquardt:
    """Damped Gauss-Newton on ``r`` from ``theta`` (module docstring); ``state`` of the
    last step in ``history``: loss before and after, lambda, accepted, CG iterations."""

    damping: float = 1e-3
    shrink: float = 3.0
    grow: float = 5.0
    cg_iterations: int = 50
    min_damping: float = 1e-12

    def step(self, r: ResidualFunction, theta: torch.Tensor) -> tuple[torch.Tensor, dict]:
        delta, residual, used = lm_direction(r, theta, self.damping, self.cg_iterations)
        before = float(residual @ residual)
        trial = theta + delta
        with torch.no_grad():
            after_residual = r(trial)
        after = float(after_residual @ after_residual)
        accepted = bool(torch.isfinite(after_residual).all()) and after < before
        record = {"loss": before, "trial_loss": after, "damping": self.damping, "accepted": accepted,
                  "cg_iterations": used}
        if accepted:
            self.damping = max(self.damping / self.shrink, self.min_damping)
            return trial.detach(), record
        self.damping *= self.grow
        return theta, record
