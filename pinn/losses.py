"""The inverse problem's tensors and its loss terms.

Loss (paper eqs. 24-29, SPEC section 4)::

    Loss = w_phy (L_mass + L_mom_x + L_mom_z + L_energy) + w_data L_data

    L_eq   = mean over collocation points of (e_eq / scale_eq)^2,
             scales rho u0/L, rho u0^2/L, rho u0^2/L, rho u0^3/L (pinn.residuals.residual_scales)
    L_data = mean over probes of ((u_x - u_x')/u0)^2 + ((u_z - u_z')/u0)^2 + (eps - eps')^2
                                 + lambda_Th ((Th - Th')/u0^2)^2,   lambda_Th = u0^2 / Th'

(primes: the probe data). How w_data is set is :mod:`pinn.weighting`'s job.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

import numpy as np
import torch

from cfd.scene import Scene
from pinn.network import GranularPINN
from pinn.residuals import EQUATIONS, autograd_residuals, jet_residuals, jet_wall_residuals, residual_scales, \
    wall_points

PHYSICS_TERMS = tuple(f"loss_{equation}" for equation in EQUATIONS)
DATA_TERMS = ("loss_data_u_x", "loss_data_u_z", "loss_data_eps_s", "loss_data_theta_s")
LOSS_TERMS = PHYSICS_TERMS + ("loss_data",) + DATA_TERMS + ("loss",)
#: Floor on the probe temperature in lambda_Th = u0^2 / Th' (m2 s-2), so that a zero
#: temperature in a foreign probe file cannot make the weight infinite.
TEMPERATURE_WEIGHT_FLOOR = 1e-12
RESIDUAL_FUNCTIONS = {"jets": jet_residuals, "autograd": autograd_residuals}


@dataclass
class TrainingProblem:
    """Tensors of one inverse problem: collocation points (M, 2) in m, probe points
    (P, 2) in m and probe values (P, 4) in the order u_x, u_z, eps_s, theta_s."""

    scene: Scene
    collocation: torch.Tensor
    probe_points: torch.Tensor
    probe_values: torch.Tensor
    #: The probes' stated relative noise R (m = t (1 + R xi), SPEC section 3); 0: exact.
    probe_noise: float = 0.0
    #: Points (2 nz, 2) on the walls where their conditions are residuals (``walls``).
    wall_points: torch.Tensor | None = None

    @classmethod
    def from_arrays(cls, scene: Scene, collocation: np.ndarray, probe_points: np.ndarray,
                    probe_values: np.ndarray, dtype: torch.dtype = torch.float32,
                    device: str | torch.device = "cpu", probe_noise: float = 0.0) -> "TrainingProblem":
        def tensor(array):
            return torch.as_tensor(np.asarray(array, dtype=np.float64), dtype=dtype, device=device)

        return cls(scene, tensor(collocation), tensor(probe_points), tensor(probe_values), float(probe_noise))

    def to(self, dtype: torch.dtype) -> "TrainingProblem":
        """The same problem with its tensors in ``dtype``."""
        walls = None if self.wall_points is None else self.wall_points.to(dtype)
        return dataclasses.replace(self, collocation=self.collocation.to(dtype),
                                   probe_points=self.probe_points.to(dtype),
                                   probe_values=self.probe_values.to(dtype), wall_points=walls)

    def with_walls(self) -> "TrainingProblem":
        """The same problem with the scene's wall points (:func:`pinn.residuals.wall_points`)."""
        points = torch.as_tensor(wall_points(self.scene), dtype=self.collocation.dtype,
                                 device=self.collocation.device)
        return dataclasses.replace(self, wall_points=points)

    @property
    def temperature_weight(self) -> torch.Tensor:
        """lambda_Th = u0^2 / Th' per probe (paper eq. 30), with Th' floored at 1e-12."""
        u0 = self.scene.inlet.u_z
        return u0 ** 2 / self.probe_values[:, 3].clamp(min=TEMPERATURE_WEIGHT_FLOOR)


def probe_heights(z) -> int:
    """The number of distinct heights of probes at heights ``z``."""
    return int(np.unique(np.asarray(torch.as_tensor(z).detach().cpu().double())).size)


def physics_losses(model: GranularPINN, points: torch.Tensor, scene: Scene,
                   residuals_of=jet_residuals) -> dict[str, torch.Tensor]:
    """Mean squared dimensionless residuals at ``points``; ``residuals_of`` is
    :func:`pinn.residuals.jet_residuals` (training) or ``autograd_residuals`` (reference)."""
    residuals = residuals_of(model, points, scene)
    scales = residual_scales(scene)
    return {f"loss_{eq}": ((residuals[eq] / scales[eq]) ** 2).mean() for eq in EQUATIONS}


#: The floor of the size in :func:`relative_weight`, as a fraction of its RMS over the
#: step's collocation points.
LOCAL_SCALE_FLOOR = 0.1


def relative_weight(size: torch.Tensor) -> torch.Tensor:
    """w_i = mean_j(sigma_j^2) / sigma_i^2 with sigma_i = size_i + LOCAL_SCALE_FLOOR
    rms_j(size_j): a residual in proportion to the size costs what it costs unweighted."""
    sigma = size + LOCAL_SCALE_FLOOR * size.pow(2).mean().sqrt()
    return sigma.pow(2).mean() / sigma.pow(2)


def energy_scaled(residuals_of):
    """``residuals_of`` with each point's energy residual multiplied by sqrt(w_i) of
    :func:`relative_weight` of the network's own theta_s there, no gradient through w;
    the other equations unchanged (``residual_scaling = "temperature"``).

    Every term of the energy balance carries a power of Theta, so a region the network
    holds cold leaves a small residual at the global scale rho u0^3 / L whatever its
    balance; per unit of temperature it counts (docs/methods.md#thetares)."""

    def scaled(model, points, scene, *, terms: bool = False):
        if terms:
            raise ValueError("energy-scaled residuals have no separate terms")
        residuals = dict(residuals_of(model, points, scene))
        with torch.no_grad():
            factor = relative_weight(model(points).theta_s).sqrt()
        residuals["energy"] = residuals["energy"] * factor
        return residuals

    return scaled


def residual_function(engine: str, scaling: str):
    """The residuals of ``engine`` (:data:`RESIDUAL_FUNCTIONS`) under a preset's
    ``residual_scaling``."""
    residuals_of = RESIDUAL_FUNCTIONS[engine]
    if scaling == "temperature":
        return energy_scaled(residuals_of)
    if scaling != "global":
        raise ValueError(f"unknown residual scaling {scaling!r}: global or temperature")
    return residuals_of


def data_losses(model: GranularPINN, problem: TrainingProblem) -> dict[str, torch.Tensor]:
    """The four parts of L_data (means over probes) and their sum."""
    u0 = problem.scene.inlet.u_z
    fields = model(problem.probe_points)
    data = problem.probe_values
    parts = {
        "loss_data_u_x": (((fields.u_x - data[:, 0]) / u0) ** 2).mean(),
        "loss_data_u_z": (((fields.u_z - data[:, 1]) / u0) ** 2).mean(),
        "loss_data_eps_s": ((fields.eps_s - data[:, 2]) ** 2).mean(),
        "loss_data_theta_s": (problem.temperature_weight * ((fields.theta_s - data[:, 3]) / u0 ** 2) ** 2).mean(),
    }
    parts["loss_data"] = parts["loss_data_u_x"] + parts["loss_data_u_z"] + parts["loss_data_eps_s"] \
        + parts["loss_data_theta_s"]
    return parts


def _floor_parts(problem: TrainingProblem) -> tuple[float, dict[str, torch.Tensor]]:
    """R^2 / (1 + R^2) and, per data term, each probe's m^2 with the term's own weight in
    :func:`data_losses` (1 / u0^2 for the velocities, 1 for eps_s, lambda_Th / u0^4 for
    theta_s), in float64."""
    u0 = problem.scene.inlet.u_z
    values = problem.probe_values.detach().double()
    theta = problem.temperature_weight.detach().double() / u0 ** 4
    weights = torch.stack([torch.full_like(theta, 1.0 / u0 ** 2), torch.full_like(theta, 1.0 / u0 ** 2),
                           torch.ones_like(theta), theta], dim=1)
    noise = problem.probe_noise
    share = noise ** 2 / (1.0 + noise ** 2)
    return share, {name: weights[:, k] * values[:, k] ** 2 for k, name in enumerate(DATA_TERMS)}


def noise_floors(problem: TrainingProblem) -> dict[str, float]:
    """Each data term of :func:`data_losses` as the true field would read it against the
    probes, in expectation over their noise: with m = t (1 + R xi), (t - m)^2 = R^2 t^2 xi^2,
    and t^2 is estimated by m^2 / (1 + R^2), so each term is R^2 / (1 + R^2) times its
    weighted mean of m^2. All zero for exact probes."""
    share, parts = _floor_parts(problem)
    return {name: float(share * part.mean()) for name, part in parts.items()}


def noise_floor_spreads(problem: TrainingProblem) -> dict[str, float]:
    """The relative standard deviation, over noise draws, of what the true field reads
    against the probes (the scatter about :func:`noise_floors`): the term is
    mean_i(c_i xi_i^2) with c_i its probe's share, and var(xi^2) = 2 for Gaussian xi, so
    sqrt(2 sum c_i^2) / sum c_i. Zero where a term's probes are all zero."""
    _, parts = _floor_parts(problem)
    return {name: float((2.0 * (part ** 2).sum()).sqrt() / part.sum()) if float(part.sum()) > 0.0 else 0.0
            for name, part in parts.items()}


def loss_terms(model: GranularPINN, problem: TrainingProblem, points: torch.Tensor,
               residuals_of=jet_residuals) -> dict[str, torch.Tensor]:
    """The physics terms at ``points`` (with the wall conditions' where the problem has
    wall points) and the data terms at the probes (no weights)."""
    terms = physics_losses(model, points, problem.scene, residuals_of)
    if problem.wall_points is not None:
        for equation, residual in jet_wall_residuals(model, problem.wall_points, problem.scene).items():
            terms[f"loss_{equation}"] = terms[f"loss_{equation}"] + (residual ** 2).mean()
    terms.update(data_losses(model, problem))
    return terms


def weighted_total(terms: dict[str, torch.Tensor], w_data: float) -> dict[str, torch.Tensor]:
    """Adds ``loss`` = (1 - w_data) sum(L_phys) + w_data L_data to ``terms``."""
    physics = terms["loss_mass"] + terms["loss_momentum_x"] + terms["loss_momentum_z"] + terms["loss_energy"]
    return {**terms, "loss": (1.0 - w_data) * physics + w_data * terms["loss_data"]}


def residual_vector(model: GranularPINN, problem: TrainingProblem, points: torch.Tensor, w_data: float,
                    residuals_of=jet_residuals) -> torch.Tensor:
    """The loss as a sum of squares, ``loss = ||r||^2`` of :func:`weighted_total` at
    ``w_data``: each equation's scaled residual at ``points`` (and at the wall points,
    where the problem has them) times sqrt((1 - w_data) / count), and each probe's
    scaled misfit of :func:`data_losses` times sqrt(w_data / P); for a Gauss-Newton
    finish (:mod:`pinn.gauss_newton`)."""
    scales = residual_scales(problem.scene)
    physics = (1.0 - w_data) ** 0.5
    residuals = residuals_of(model, points, problem.scene)
    parts = [residuals[eq] / scales[eq] * (physics / points.shape[0] ** 0.5) for eq in EQUATIONS]
    if problem.wall_points is not None:
        walls = jet_wall_residuals(model, problem.wall_points, problem.scene)
        parts += [residual * (physics / residual.shape[0] ** 0.5) for residual in walls.values()]
    u0 = problem.scene.inlet.u_z
    fields, data = model(problem.probe_points), problem.probe_values
    share = (w_data / data.shape[0]) ** 0.5
    parts += [(fields.u_x - data[:, 0]) / u0 * share, (fields.u_z - data[:, 1]) / u0 * share,
              (fields.eps_s - data[:, 2]) * share,
              problem.temperature_weight.sqrt() * (fields.theta_s - data[:, 3]) / u0 ** 2 * share]
    return torch.cat([part.reshape(-1) for part in parts])


def total_loss(model: GranularPINN, problem: TrainingProblem, points: torch.Tensor,
               w_data: float, residuals_of=jet_residuals) -> dict[str, torch.Tensor]:
    """Every loss term and ``loss`` = w_phy sum(L_phys) + w_data L_data."""
    return weighted_total(loss_terms(model, problem, points, residuals_of), w_data)


def warmup_terms(model: GranularPINN, problem: TrainingProblem) -> dict[str, torch.Tensor]:
    """The data warm-up (:class:`pinn.recipes.Preset`): the paper's data terms for the
    record, the physics terms zero, and ``loss`` = the velocity and fraction terms plus
    mean (ln Th - ln Th')^2."""
    terms = data_losses(model, problem)
    zero = torch.zeros((), dtype=problem.probe_values.dtype, device=problem.probe_values.device)
    theta = model(problem.probe_points).theta_s
    log_misfit = ((torch.log(theta) - torch.log(problem.probe_values[:, 3].clamp(min=TEMPERATURE_WEIGHT_FLOOR)))
                  ** 2).mean()
    loss = terms["loss_data_u_x"] + terms["loss_data_u_z"] + terms["loss_data_eps_s"] + log_misfit
    return {**{name: zero for name in PHYSICS_TERMS}, **terms, "loss": loss}


def compiled_loss_terms(model: GranularPINN, problem: TrainingProblem, enabled: bool = True,
                        residuals_of=jet_residuals):
    """``points -> loss_terms(model, problem, points)``, through ``torch.compile`` when
    ``enabled``. The weight w_data stays outside, so its change every step does not
    recompile. If compilation fails (no C++ compiler, an unsupported platform), the
    function says so on stderr once and runs eagerly."""
    def eager(points):
        return loss_terms(model, problem, points, residuals_of)

    if not enabled:
        return eager
    compiled = torch.compile(eager, dynamic=False)
    chosen = {"function": None}

    def call(points):
        if chosen["function"] is not None:
            return chosen["function"](points)
        try:
            result = compiled(points)
            chosen["function"] = compiled
        except Exception as error:  # torch._dynamo / inductor raise many types
            print(f"pinn: torch.compile failed ({type(error).__name__}: {str(error).splitlines()[0][:200]}); "
                  f"training eagerly", file=sys.stderr)
            chosen["function"] = eager
            result = eager(points)
        return result

    return call
