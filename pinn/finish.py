"""The finish of a run's last iterations.

The Adam (or SOAP) phase leaves the loss in a valley whose floor a first-order method
crosses slowly. The finish is L-BFGS with a strong-Wolfe line search (the recipes',
docs/methods.md#lbfgs64), or Levenberg-Marquardt steps on the loss as a sum of squares
(``polish_method = "gauss_newton"``, :mod:`pinn.gauss_newton`; not in a recipe yet), on
one fixed draw of collocation points renewed every ``polish_resample`` iterations,
optionally in float64. One iteration per training step, so checkpoints and the monitor
keep their rhythm.
"""

from __future__ import annotations

import torch

from pinn.gauss_newton import LevenbergMarquardt, residual_function
from pinn.losses import TrainingProblem, compiled_loss_terms, residual_vector
from pinn.residuals import jet_residuals

POLISH_METHODS = ("lbfgs", "gauss_newton")



#: Loss evaluations one L-BFGS iteration may spend, its line search included: torch's
#: default for max_iter=1 (one evaluation) leaves the strong-Wolfe search no trial
#: beyond the unit step, so the weights never move when it fails; 25 is torch's max_ls.
POLISH_EVALUATIONS = 26


def _make_polisher(model, preset) -> torch.optim.LBFGS:
    """One L-BFGS iteration per call of ``step`` (so that checkpoints and the monitor
    keep their rhythm), with a strong-Wolfe line search of up to
    :data:`POLISH_EVALUATIONS` - 1 trials."""
    return torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=1, max_eval=POLISH_EVALUATIONS,
                             history_size=preset.polish_history, line_search_fn="strong_wolfe")


def _polish_step(model, polisher, compute_terms, points, weigh):
    """One L-BFGS iteration; (terms, w_data) at the last evaluation, or None when the
    loss or the weights went non-finite. ``weigh(terms) -> (terms with loss, w_data)``."""
    evaluated = {}

    def closure():
        polisher.zero_grad(set_to_none=True)
        terms, w_data = weigh(compute_terms(points))
        if torch.isfinite(terms["loss"]):
            terms["loss"].backward()
        evaluated["terms"], evaluated["w_data"] = terms, w_data
        return terms["loss"]

    polisher.step(closure)
    terms = evaluated["terms"]
    if not bool(torch.isfinite(terms["loss"])) or not all_finite(model.parameters()):
        return None
    return terms, evaluated["w_data"]


class Polish:
    """The finish of the last ``preset.polish_iterations`` steps (:class:`pinn.recipes.Preset`):
    L-BFGS, or Levenberg-Marquardt steps (``polish_method``); its collocation draw, its
    optimiser and its precision.

    With ``polish_dtype`` "float64" the network is promoted when the polish begins and the
    loss is evaluated on a float64 copy of the problem (compiled anew when the budget
    compiles): L-BFGS's curvature pairs and its line search lose their meaning where
    float32 round-off is the size of the loss decrease they measure. The weights stay
    float64 from then on (:func:`pinn.training.predict` evaluates in the weights' precision).
    """

    def __init__(self, model, problem: TrainingProblem, preset, start: int,
                 compute_terms, compile_enabled: bool, residuals_of=jet_residuals):
        self.model, self.preset, self.start = model, preset, start
        self.dtype = getattr(torch, preset.polish_dtype) if preset.polish_dtype else None
        self.problem, self.compute_terms = problem, compute_terms
        self.compile_enabled, self.residuals_of = compile_enabled, residuals_of
        self.optimizer, self.index = None, None
        if preset.polish_method not in POLISH_METHODS:
            raise ValueError(f"preset {preset.name}: unknown polish method {preset.polish_method!r} "
                             f"(one of {', '.join(POLISH_METHODS)})")
        if preset.polish_method == "gauss_newton" and (preset.loss_balance != "sigmoid" or preset.data_discrepancy):
            raise ValueError(f"preset {preset.name}: the Gauss-Newton finish minimises the sigmoid-weighted loss "
                             f"as a sum of squares; it does not combine with loss_balance="
                             f"{preset.loss_balance!r} or the discrepancy control")

    def promote(self) -> None:
        """The network (and the problem the loss sees) in the polish's precision."""
        if self.dtype is None or self.problem.collocation.dtype == self.dtype:
            return
        self.model.to(self.dtype)
        self.problem = self.problem.to(self.dtype)
        self.compute_terms = compiled_loss_terms(self.model, self.problem, self.compile_enabled, self.residuals_of)

    def prepare(self, step: int, generator: torch.Generator, size: int) -> None:
        """Draw the collocation points (and start a fresh L-BFGS) when the polish begins and,
        with ``polish_resample``, every that many iterations after."""
        resample = self.preset.polish_resample
        due = self.optimizer is None or (resample and (step - self.start) % resample == 0)
        if not due:
            return
        self.promote()
        n_collocation = self.problem.collocation.shape[0]
        self.index = torch.randperm(n_collocation, generator=generator)[:min(size, n_collocation)]
        self.optimizer = self._make()

    def _make(self):
        if self.preset.polish_method == "gauss_newton":
            return _GaussNewtonPolisher()
        return _make_polisher(self.model, self.preset)

    def step(self, weigh):
        points = self.problem.collocation[self.index.to(self.problem.collocation.device)]
        if self.preset.polish_method == "gauss_newton":
            return self._gauss_newton_step(points, weigh)
        return _polish_step(self.model, self.optimizer, self.compute_terms, points, weigh)

    def _gauss_newton_step(self, points, weigh):
        """One Levenberg-Marquardt step on the loss at this step's data weight, as the
        residual vector of :func:`pinn.losses.residual_vector`; (terms, w_data) after
        it, or None when the loss or the weights went non-finite."""
        _, w_data = weigh(self.compute_terms(points))
        theta, residuals, load = residual_function(
            self.model, lambda model: residual_vector(model, self.problem, points, w_data, self.residuals_of))
        moved, _ = self.optimizer.method.step(residuals, theta)
        if not bool(torch.isfinite(moved).all()):
            return None
        load(moved)
        terms, w_data = weigh(self.compute_terms(points))
        if not bool(torch.isfinite(terms["loss"])):
            return None
        return terms, w_data

    def stop(self) -> None:
        self.optimizer = None

    def state_dict(self) -> dict:
        if self.optimizer is None:
            return {}
        return {"polish_optimizer": self.optimizer.state_dict(), "polish_index": self.index}

    def load_state_dict(self, state: dict) -> None:
        self.promote()
        self.index = state["polish_index"]
        self.optimizer = self._make()
        self.optimizer.load_state_dict(state["polish_optimizer"])


class _GaussNewtonPolisher:
    """The Levenberg-Marquardt finish's state between steps: its damping (a checkpoint
    carries it, so a resumed finish takes the straight run's steps)."""

    def __init__(self):
        self.method = LevenbergMarquardt()

    def state_dict(self) -> dict:
        return {"damping": torch.tensor(self.method.damping, dtype=torch.float64)}

    def load_state_dict(self, state: dict) -> None:
        self.method.damping = float(state["damping"])


def all_finite(tensors) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors if t is not None)
