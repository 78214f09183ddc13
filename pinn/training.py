"""Losses, the dynamic global weight, presets and budgets, and the training loop.

Loss (paper eqs. 24-29, SPEC section 4)::

    Loss = w_phy (L_mass + L_mom_x + L_mom_z + L_energy) + w_data L_data

    L_eq   = mean over collocation points of (e_eq / scale_eq)^2,
             scales rho u0/L, rho u0^2/L, rho u0^2/L, rho u0^3/L (pinn.residuals.residual_scales)
    L_data = mean over probes of ((u_x - u_x')/u0)^2 + ((u_z - u_z')/u0)^2 + (eps - eps')^2
                                 + lambda_Th ((Th - Th')/u0^2)^2,   lambda_Th = u0^2 / Th'

(primes: the probe data). Dynamic global weight (paper eq. 31, Li et al. 2022)::

    w_data(k) = w_min + (w_max - w_min) / (1 + exp(beta (k/K - c))),   w_phy = 1 - w_data

with w_max 0.7, w_min 0.3, beta 10, c 0.5, k the iteration and K the budget's total.

A :class:`Preset` is an optimisation recipe (learning-rate schedule, collocation
minibatch); a :class:`Budget` is a preset run for a number of iterations. The loop,
:func:`train`, never touches a file: it hands its complete state (weights, optimiser
state, RNG state, history) to a ``checkpoint`` callable and accepts one back to resume;
because the learning rate is a pure function of the iteration and the minibatches come
from one seeded generator whose state is part of that state, a resumed run repeats an
uninterrupted one exactly. A non-finite loss or gradient never reaches the weights:
the loop restores the last good in-memory snapshot, halves the learning rate and
records the event in the history.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import torch

from cfd.errors import SolverFailure
from cfd.scene import Scene
from pinn.network import MIRROR_PARITY, Fields, GranularPINN
from pinn.residuals import (EQUATIONS, autograd_residuals, jet_residuals, jet_wall_residuals, residual_scales,
                            wall_points)
from pinn.sampling import CollocationSampler, RowWarmup
from pinn.weighting import DiscrepancyControl, GradientNormBalance

PHYSICS_TERMS = tuple(f"loss_{equation}" for equation in EQUATIONS)
DATA_TERMS = ("loss_data_u_x", "loss_data_u_z", "loss_data_eps_s", "loss_data_theta_s")
LOSS_TERMS = PHYSICS_TERMS + ("loss_data",) + DATA_TERMS + ("loss",)
#: Floor on the probe temperature in lambda_Th = u0^2 / Th' (m2 s-2), so that a zero
#: temperature in a foreign probe file cannot make the weight infinite.
TEMPERATURE_WEIGHT_FLOOR = 1e-12
#: The floor of a probe's noise variance under ``noise_weights``, as this fraction of the
#: term's RMS probe value, squared: no probe weighs more than 1 / 0.1^2 = 100 times one
#: at the RMS value. Set before any run, not chosen.
NOISE_WEIGHT_FLOOR = 0.1


@dataclass(frozen=True)
class DynamicWeight:
    """The paper's sigmoid schedule of w_data (eq. 31); see the module docstring."""

    w_max: float = 0.7
    w_min: float = 0.3
    beta: float = 10.0
    c: float = 0.5

    def data_weight(self, step: int, total: int) -> float:
        progress = step / max(total, 1)
        return self.w_min + (self.w_max - self.w_min) / (1.0 + math.exp(self.beta * (progress - self.c)))


@dataclass(frozen=True)
class Preset:
    """An optimisation recipe.

    ``schedule``: "constant" (``learning_rate`` throughout) or "exponential" (geometric
    decay from ``learning_rate`` to ``final_learning_rate`` over the run), after
    ``warmup`` iterations of linear ramp. ``batch_size``: collocation points per step,
    drawn uniformly with replacement from all cell centres (None: every cell centre
    every step, the paper's full batch). ``polish_iterations``: the last iterations of a
    run are L-BFGS (strong-Wolfe line search, ``polish_history`` pairs) on one fixed
    draw of ``batch_size`` collocation points instead of Adam. ``data_warmup``: the first
    iterations fit the probes alone, no residuals, with the temperature misfit taken
    as (ln Th - ln Th')^2 instead of lambda_Th ((Th - Th')/u0^2)^2, so that the physics
    starts from fields that already pass through the data. (Why the logarithm: under
    the paper's term the many cold core probes pull softplus into its exponential tail,
    where the gradient of the hot wall probes scales with Th itself and vanishes; the
    wall temperatures then stay two decades low for thousands of steps. Measured on
    pipe.nc: 2000 warm-up steps, 16 s, give a paper data loss of 3.6e-4 with the
    logarithm and 2.9e-2 without.)

    Methods, each off by default (the recipe above, bit for bit, when off):

    * ``temperature_output``: "softplus" (paper) or "log", theta_s = exp(a + b N) with a, b
      the mean and standard deviation of ln theta_s over the training probes
      (:class:`pinn.network.GranularPINN`).
    * ``loss_balance``: "sigmoid" (paper eq. 31, ``weight``) or "gradient_norm", one weight
      per equation and per data term from the norms of their gradients, re-estimated every
      ``balance_every`` steps with moving-average factor ``balance_alpha``
      (:mod:`pinn.weighting`, Wang, Teng & Perdikaris 2021).
    * ``mirror``: exact symmetry about x = 0 (u_x odd, the others even); ``mirror_form``:
      "average" of two network passes, or one "even" pass of the folded input
      (:class:`pinn.network.GranularPINN`).
    * ``polish_dtype``: None (the training's precision) or "float64", the precision of
      the L-BFGS finish (the network and the problem are promoted for it, and the
      weights stay float64 after it); ``polish_resample``: a fresh draw of the polish's
      collocation points (and a fresh L-BFGS memory, since the objective changed) every
      that many iterations, 0 for one fixed draw.
    * ``optimizer``: "adam" (paper) or "soap" (Vyas et al. 2024: Adam in the eigenbasis of
      Shampoo's preconditioner, recomputed every ``soap_precondition_every`` steps;
      ``pytorch_optimizer.SOAP`` with no weight decay, the same learning-rate schedule).
    * ``fourier_features`` (count, 0: off) and ``fourier_sigma``; ``weight_factorisation``:
      the network options of :class:`pinn.network.GranularPINN`.
    * ``collocation_sampling``: "uniform" or "rad", residual-based adaptive draws
      refreshed every ``rad_every`` steps with exponent ``rad_k`` and uniform share
      ``rad_c`` (:mod:`pinn.sampling`).
    * ``residual_scaling``: "global" (paper: each equation's residual over one scale of
      the scene, :func:`pinn.residuals.residual_scales`), "local", each point's residual
      also over the size of its own equation's terms there (:func:`locally_scaled`), or
      "band", over that size's RMS in the point's z-band, one of ``residual_bands`` of
      equal height (:func:`locally_scaled` with ``bands``), or "temperature" and
      "kinetic", the energy residual alone over the network's own theta_s or eps_s
      sqrt(theta_s) at each point (:func:`energy_scaled`), or "rooted" and "unit", the
      residuals' values kept and their gradient that of the energy balance per
      sqrt(theta_s), or per eps_s sqrt(theta_s) and the momentum per eps_s
      (:func:`residuals_per_unit`).
    * ``causal_epsilon`` (0: off): each collocation point's residuals reweighted by how
      much of the step's squared residual lies upstream of it in z, the flow's marching
      direction (:func:`causally_weighted`), so that the entry is resolved before the
      development downstream of it counts in full.
    * ``walls``: the scene's wall conditions as residuals at both walls, every row of
      the grid each step (:func:`pinn.residuals.wall_residuals`, order-1 jets whatever
      the budget's engine), each added to the loss of the equation it closes as the mean
      of its squares. Beyond the paper, whose inverse problem has no boundary
      conditions; a user who knows the walls (no-slip, free-slip, Johnson-Jackson) has
      this much more than the probes.
    * ``data_warmup_rows``: the data warm-up fits, besides the probes, the probe rows
      interpolated linearly in z at every grid row between the lowest and the highest
      (a draw of ``batch_size`` of them each step, :class:`pinn.sampling.RowWarmup`), so
      that the physics starts from a field that already spans the gaps between the rows;
      for heights layouts only (a ValueError names any other).
    * ``data_discrepancy``: for probes that state their noise (``probes.nc``'s ``noise``),
      each data term's weight is lowered, every ``discrepancy_every`` physics steps, while
      the term fits the probes closer than that noise would let the true field fit them
      (:class:`pinn.weighting.DiscrepancyControl`, :func:`noise_floors`); noise-free probes
      keep the sigmoid weights bit for bit. ``discrepancy_band``: how many standard errors
      of each floor's own scatter (:func:`noise_floor_spreads`) a misfit may lie below or
      above it and hold its factor (0: the plain rule).
    * ``mirror_probes``: each probe averaged with its mirror twin before training
      (:meth:`TrainingProblem.with_mirrored_probes`).
    * ``residual_norm``: "square" (paper: each equation's mean squared residual) or
      "pseudo_huber", each residual r replaced by r sqrt(2 / (1 + sqrt(1 + (r / delta)^2)))
      so that its square is the pseudo-Huber loss 2 delta^2 (sqrt(1 + (r / delta)^2) - 1):
      quadratic below delta, linear above it, delta the median |r| of the equation over the
      step's points (no gradient through delta; :func:`robustly_normed`).
    * ``noise_weights``: for probes that state their noise, each probe's misfit in each
      data term weighted by the inverse of its own noise variance (generalised least
      squares, :meth:`TrainingProblem.with_noise_weights`), the true field's expected
      misfit per term unchanged; a ValueError for exact probes, which have no variance to
      weigh by, and beside ``data_warmup_rows``, whose interpolated rows have none either.
    """

    name: str
    learning_rate: float
    schedule: str = "constant"
    final_learning_rate: float | None = None
    batch_size: int | None = None
    warmup: int = 0
    weight: DynamicWeight = field(default_factory=DynamicWeight)
    polish_iterations: int = 0
    polish_history: int = 50
    data_warmup: int = 0
    temperature_output: str = "softplus"
    loss_balance: str = "sigmoid"
    balance_every: int = 250
    balance_alpha: float = 0.9
    mirror: bool = False
    mirror_form: str = "average"
    polish_dtype: str | None = None
    polish_resample: int = 0
    optimizer: str = "adam"
    soap_precondition_every: int = 10
    fourier_features: int = 0
    fourier_sigma: float = 1.0
    weight_factorisation: bool = False
    collocation_sampling: str = "uniform"
    rad_every: int = 500
    rad_k: float = 1.0
    rad_c: float = 1.0
    residual_scaling: str = "global"
    residual_bands: int = 16
    causal_epsilon: float = 0.0
    walls: bool = False
    data_discrepancy: bool = False
    discrepancy_every: int = 250
    discrepancy_band: float = 0.0
    data_warmup_rows: bool = False
    mirror_probes: bool = False
    noise_weights: bool = False
    residual_norm: str = "square"

    def learning_rate_at(self, step: int, total: int) -> float:
        if self.warmup and step < self.warmup:
            return self.learning_rate * (step + 1) / self.warmup
        if self.schedule == "constant":
            return self.learning_rate
        if self.schedule == "exponential":
            progress = min(step / max(total, 1), 1.0)
            return self.learning_rate * (self.final_learning_rate / self.learning_rate) ** progress
        raise ValueError(f"unknown learning-rate schedule {self.schedule!r}")


#: Preset fields added after runs were first recorded (see :meth:`Budget.settings`).
RECORDED_WHEN_SET = ("optimizer", "soap_precondition_every", "fourier_features", "fourier_sigma",
                     "weight_factorisation", "collocation_sampling", "rad_every", "rad_k", "rad_c",
                     "residual_scaling", "data_discrepancy", "discrepancy_every", "discrepancy_band",
                     "mirror_form", "residual_bands", "walls", "causal_epsilon", "data_warmup_rows",
                     "mirror_probes", "noise_weights", "residual_norm")

PRESETS = {
    # The paper: Adam at 1e-4, constant, every collocation point every step.
    "paper": Preset("paper", 1e-4),
    # The base of the ablation: a data warm-up with a log-temperature misfit, then Adam
    # from 3e-3 decaying geometrically to 3e-5 on random minibatches of 2048 cell
    # centres. First chosen on pipe.nc by full-field L2 (against the answer), then
    # re-chosen by held-out probes (results/studies/ablation_pipe.md, "values": pipe_coarse,
    # heights8, 9000 iterations, held-out splits 0 and 1, geometric mean of the held-out
    # L2 of u_x, u_z, eps_s, theta_s against 0.064 / 0.080 for these values): lr 1e-3
    # hurt on both splits (0.084 / 0.088); lr 1e-2 was mixed (0.035 / 0.092: better on
    # one split, worse on the other beyond the 10 % margin); 1024 or 4096 points (0.065 /
    # 0.080, 0.064) and a 2000-step warm-up (0.068 / 0.086) changed nothing beyond the
    # margin. lr 3e-2 helped over both splits (0.036 / 0.084, -23 %; +5 % on split 1),
    # less than the L-BFGS finish below (-46 %, better on each split), and its
    # combination with that finish was not measured before the committed runs began,
    # so it is not in the recipe yet: the next ablation's first row.
    "fast": Preset("fast", 3e-3, schedule="exponential", final_learning_rate=3e-5,
                   batch_size=2048, warmup=100, data_warmup=5000),
}
# ``balanced``: ``fast`` with the losses balanced by their gradient norms and an
# exactly mirror-symmetric network (kept only where the case is symmetric:
# pipeline.train_stage.mirror_asymmetry). It is *not* the budgets' recipe: on pipe.nc
# (80 x 560, heights8, the default 24000 steps) its held-out validation gave u_z
# 0.018, eps_s 0.13, theta_s 1.0 (Theta collapsed to ~0 from the first physics step,
# the energy weight rising to 2.7e7; full field 0.125 / 0.736 / 0.125), against
# 3.5e-3 / 2.8e-2 / 1.6e-2 for ``fast``, so the budgets stay on ``fast``. It was chosen
# first by held-out probe validation (validation.json: 1/8 of the heights8 probes held out, a second model
# trained on the rest), pipe_coarse, seed 0, 9000 iterations each
# (results/studies/ablation_pipe_coarse.md): the geometric mean of the held-out L2 of
# u_x, u_z, eps_s, theta_s went from 0.064 (fast) to 0.039 with gradient-norm
# balancing, 0.052 with the mirror and 0.018 with both; on a second held-out split
# (ablation_pipe_coarse_seed1.md) 0.080 -> 0.055 and 0.063. The same validation kept
# the log-temperature output off (0.070). The float64 L-BFGS finish measured 0.027
# alone once the line search that had kept every L-BFGS step at zero was fixed
# (POLISH_EVALUATIONS), after this recipe's runs had started: its combination with
# the two is not measured yet, so it stays off here. Those mirror figures are the
# points split's, which favours a mirror: most held-out probes' mirror twins were
# fitted, and a mirror-symmetric network predicts a probe by its twin's fit
# (pipeline.validation.holdout_mirror_pairs; the pairs split judges it fairly).
PRESETS["balanced"] = dataclasses.replace(PRESETS["fast"], name="balanced", loss_balance="gradient_norm",
                                          mirror=True)
# The budgets' recipe was ``fast+lbfgs64``: ``fast`` whose last 1000 iterations are the
# float64 L-BFGS finish on a collocation draw renewed every 250. Chosen by the same
# held-out validation over both splits (ablation_pipe.md, methods): lbfgs64 0.027 /
# 0.056 (-46 %, better on each split); SOAP 0.023 / 0.077 (-41 %); SOAP + lbfgs64
# 0.021 / 0.067 (-48 %, only 4 % beyond lbfgs64 alone, inside the margin, so SOAP was
# not added then); gradient-norm balancing + lbfgs64 0.019 / 0.041 (-61 %) is left out on
# the full-grid evidence above (gradient-norm weights collapsed Theta on pipe.nc, in
# that run's own held-out validation); Fourier features 0.055, weight factorisation
# 0.051 (split 0 only, -15 % and -21 %, each short of lbfgs64), RAD 0.073 (+14 %).
#: Each method of :class:`Preset` switched on alone over ``fast``, for the ablation
#: (``pipeline.ablation``); registered as presets ``fast+<method>``.
METHOD_VARIANTS = {
    "logtheta": {"temperature_output": "log"},
    # Over RECIPE (thetares), pipe, heights8, 32000 iterations, the height split
    # (ablation_pipe.md, gradlong): 0.0181 -> 0.0292 (+62 %, z = 0.11325 m held out, seed
    # 0), 0.0131 -> 0.0157 (+20 %, z = 0.08175 m, seed 1); held-out theta_s better on both
    # (0.023 -> 0.018, 0.027 -> 0.0096), u_z 2.7-5x worse on both. Not kept.
    "gradnorm": {"loss_balance": "gradient_norm"},
    # judged by the mirror-pairs split (--split pairs; the points split favours it), over
    # the budgets' recipes, pipe_coarse, 9000 iterations: noise-free split 0 0.0159 ->
    # 0.0143 (-10 %, at the margin); heights8 at 5 % noise, splits 0 and 1, held-out
    # above the noise 0.0503 -> 0.0313 (-38 %; z u_x -4.7, eps_s -3.2, u_z and theta_s
    # unresolved) (results/studies/ablation_pipe.md, mirrorpairs, noisemirrorpairs). Not
    # in the recipes: each step evaluates the network at (x, z) and (-x, z), so the
    # trainings took 2.2-2.5x the wall time, which the default budget's 24000 steps on
    # this 2-core machine cannot spend inside its 20 minutes.
    "mirror": {"mirror": True},
    # the same symmetry from one pass of the network over the folded input. Judged as
    # ``mirror`` (ablation_pipe.md, noisemirroreven), over the noisy recipe at 5 % noise,
    # by the pairs split: pipe_coarse, 9000 iterations, raw held-out -19 % over splits 0
    # and 1 (-24 %, -15 %; z u_x -4.4, eps_s -3.5), as the two-pass ``mirror`` did;
    # pipe, 24000 iterations, split 0: -2 %, u_x resolved worse (z +3.1), where ``mirror``
    # gave -10 %. Not in the recipes: the full grid does not bear it out.
    "mirroreven": {"mirror": True, "mirror_form": "even"},
    "lbfgs64": {"polish_iterations": 1000, "polish_dtype": "float64", "polish_resample": 250},
    "soap": {"optimizer": "soap"},
    "fourier": {"fourier_features": 16},
    "rwf": {"weight_factorisation": True},
    # residual-adaptive collocation draws. Over ``fast`` on pipe_coarse (heights8, the
    # points split) it hurt (+14 %, ablation_pipe.md). Over the noise-free recipe on the
    # full grid (ablation_pipe.md, thetarad: heights8, 24000 iterations, the height split,
    # z = 0.11325 m held out, seed 0) 0.0261 -> 0.0252 (-3 %, no clear change). From
    # heights2 (pipe, seed 0, 24000 iterations, over the recipe; no split sees between its
    # rows) its own training loss, read on the pipe grid (``python -m
    # pipeline.loss_reading``), fell tenfold (physics 1.3e-3 ->
    # 1.1e-4, data 9.0e-6 -> 2.3e-6; the entry, z < 0.01 m, 9.8e-2 -> 7.9e-3), but the
    # wall layer stayed cold (theta_s over z = 0.05-0.5 m, |x| > 0.055 m: 0.003 -> 0.019;
    # a field trained on eight heights: 0.24). Not in the recipe: one split, inside the
    # margin; a second split and pipe_glass before a recipe change.
    "rad": {"collocation_sampling": "rad"},
    # measured, not kept: on pipe.nc, heights8, 24000 iterations over fast+lbfgs64+soap,
    # the height split (z = 0.11325 m held out, seed 0) went 0.0271 -> 0.0333 (+23 %;
    # u_z 5.9e-3 -> 1.1e-2), while the developed-region z-momentum residual of that
    # validation model was still 17 % of its largest term. On heights2 (seed 0; its
    # held-out points cannot see between the heights, so shown only) the developed-region
    # residuals fell (z-momentum 71 % -> 59 %, energy 59 % -> 46 %) and the full field got
    # worse (u_z 0.29 -> 0.37, eps_s 0.34 -> 0.56)
    "localres": {"residual_scaling": "local"},
    # the same, over each z-band's RMS of the local sizes, not each point's own. Measured,
    # not kept (ablation_pipe.md, bandheight: pipe_coarse, heights8, 9000 iterations over
    # fast+lbfgs64+soap, the height split): z = 0.11325 m held out 0.0416 -> 0.0538 (+29 %,
    # every quantity worse), z = 0.42225 m 0.204 -> 0.219 (+7 %, no clear change); from
    # heights2 (twoheights, shown only: its held-out probes lie on the two rows) the full
    # field's u_z went 0.248 -> 0.391.
    "bandres": {"residual_scaling": "band"},
    # the energy residual over the network's own local temperature (energy_scaled).
    # Measured, not kept (ablation_pipe.md, thetaheight, thetatwo; pipe_coarse, 9000
    # iterations over fast+lbfgs64+soap): heights8, the height split, z = 0.11325 m held
    # out 0.0416 -> 0.0363 (-13 %, every quantity better), z = 0.42225 m 0.204 -> 0.198
    # (-3 %, inside the margin), -8 % over both, inside the 10 % margin. From heights2
    # (shown only) it does not warm the wall layer it was meant for: over z = 0.05-0.4 m
    # the first column's theta_s 0.005-0.055 (without it 0.016-0.093; reference
    # 0.17-0.31), and with the walls' conditions 0.002-0.019; full field u_z 0.248 ->
    # 0.266, eps_s 0.414 -> 0.394, theta_s 0.848 -> 0.865. On the full pipe grid (heights8,
    # 24000 iterations, the height split; ablation_pipe.md, thetafull) it helps on both
    # splits: z = 0.11325 m held out 0.0344 -> 0.0261 (-24 %; held-out u_x -22 %, eps_s
    # -14 %, theta_s -51 %, u_z +0 %), z = 0.42225 m 0.115 -> 0.0826 (-28 %; u_x -25 %,
    # u_z -14 %, eps_s -21 %, theta_s -48 %); its extra forward pass costs 2-3 % a step
    # (idle, one thread, 2048 points, compiled). On pipe_glass, a reference it was never
    # chosen on, the same height split (z = 0.11325 m held out; thetaglass) read 0.0206 ->
    # 0.0162 (-21 %, every quantity better). With 5 % probe noise, over the noisy recipe
    # (noisetheta, the same split, the probes' noise taken out) it read -9 % (seed 0, no
    # clear change) and +13 % (seed 2, mixed: u_z and theta_s resolved worse). Chosen for
    # the noise-free recipe only (``RECIPE`` below).
    "thetares": {"residual_scaling": "temperature"},
    # the energy residual over the network's own eps_s sqrt(theta_s) (energy_scaled).
    # Measured, not kept (ablation_pipe.md, kineticheight, kinetictwo; as thetares):
    # heights8, the height split, z = 0.11325 m held out 0.0416 -> 0.0415 (-0 %), z =
    # 0.42225 m 0.204 -> 0.204 (-0 %). From heights2 (shown only) the wall layer empties
    # further (eps_s 0.003-0.006 at z = 0.2 m over the first three columns, 0.013 without)
    # and stays cold (first column theta_s 0.006-0.065 over z = 0.05-0.4 m); full field
    # u_z 0.248 -> 0.246, eps_s 0.414 -> 0.411, theta_s 0.848 -> 0.858. Over the walls
    # too (kineticwalls, heights2 on pipe_coarse, 9000 iterations, the pairs split), where
    # no slip keeps the layer sheared: held-out 0.105 -> 0.142 (+35 %), the layer colder
    # still (first column theta_s 0.0037 at z = 0.2 m, 0.0055 without; the CFD 0.25).
    "kineticres": {"residual_scaling": "kinetic"},
    # the residuals' values kept, their gradient that of the energy balance per
    # sqrt(theta_s) (rootres), or per eps_s sqrt(theta_s) and the momentum balances per
    # eps_s (unitres) (residuals_per_unit): a sheared layer's cold root, and a
    # decelerating layer's empty one, no longer attract the descent. Measured, not kept
    # (ablation_pipe.md, rootwalls: heights2 on pipe_coarse over fast+lbfgs64+soap+walls,
    # 9000 iterations, the pairs split, shown only): held-out 0.105 -> 0.161 (+53 %) and
    # 0.190 (+81 %); the wall layer no warmer beyond z = 0.05 m (first column theta_s at
    # z = 0.2 m 0.0055 -> 0.0087 and 0.0093, the CFD 0.25) and emptier (eps_s 0.013 ->
    # 0.0089 and 0.0047, the CFD 0.02); full field u_z 0.191 -> 0.180 and 0.214, eps_s
    # 0.396 -> 0.391 and 0.411, theta_s 0.850 -> 0.843 and 0.823.
    "rootres": {"residual_scaling": "rooted"},
    "unitres": {"residual_scaling": "unit"},
    # the scene's wall conditions as residuals (beyond the paper: it has no boundary
    # conditions). Measured, not kept (ablation_pipe.md, wallsheight, as bandres): z =
    # 0.11325 m held out 0.0416 -> 0.0484 (+16 %), z = 0.42225 m 0.204 -> 0.204 (+0 %; u_z
    # 0.088 -> 0.053, the others worse); from heights2 (twoheights, shown only), over z =
    # 0.05-0.4 m, the wall layer stops slipping (first-column u_z 0.02-0.10 m/s, reference
    # 0.06-0.23) but stays cold (theta_s 0.004-0.03, reference 0.17-0.31), and the full
    # field moved u_z 0.248 -> 0.191, eps_s 0.414 -> 0.396, theta_s 0.848 -> 0.850. With
    # 5 % probe noise, over the noisy recipe on pipe (ablation_pipe.md, noisewalls: 32000
    # iterations, the height split, z = 0.11325 m held out, seed 0), where noisy probes
    # leave the wall layer slow between the rows, it hurt: 0.0694 -> 0.0796 (+15 %; z u_x
    # +8.3, u_z +1.5, eps_s +4.5, theta_s +3.7), and with z = 0.42225 m held out (seed 2,
    # the split across the slow gap) it was mixed: above the noise 0.0958 -> 0.103 (+7 %;
    # theta_s 0.087 -> 0.216, z +9.7, u_x better, z -230). From four heights (heights4) over
    # SPARSE_RECIPE on pipe (ablation_pipe.md, wallsfour: 32000 iterations, the height
    # split) it helped: z = 0.11325 m held out (seed 0) 0.337 -> 0.292 (-13 %; held-out u_z
    # 0.252 -> 0.048, eps_s 0.215 -> 0.416 and theta_s 0.629 -> 0.744 worse), z = 0.42225 m
    # (seed 2) 0.222 -> 0.120 (-46 %, every quantity better), -32 % over both; on
    # pipe_glass, where nothing was chosen (wallsglassfour, seed 0), 0.300 -> 0.304 (+2 %,
    # no clear change; u_z 0.133 -> 0.061, eps_s 0.365 -> 0.506, theta_s 0.465 -> 0.731).
    "walls": {"walls": True},
    # each probe averaged with its mirror twin at (-x, z) before training (u_x odd, the
    # others even; TrainingProblem.with_mirrored_probes): for probes of a scene symmetric
    # about x = 0, half the noise variance at no cost a step, where ``mirror`` makes the
    # network symmetric at 2.2-2.5x a step. Measured (ablation_pipe.md, noiseprobes: pipe,
    # heights8 at 5 % noise over the noisy recipe, 32000 iterations, the mirror-pairs
    # split, seed 0): raw held-out 0.0586 -> 0.0509 (-13 %; z u_x -1.1, u_z +1.0, eps_s
    # -2.3, theta_s -0.8; held-out eps_s 0.0715 -> 0.0504); split 1 (seed 1) 0.0506 ->
    # 0.0494 (-2 %, no quantity resolved: z u_x -1.3, u_z -0.2, eps_s -0.6, theta_s +0.3).
    # Over both -8 %, inside the margin: not in the noisy recipe.
    "mirrorprobes": {"mirror_probes": True},
    # each probe's misfit over its own noise variance (TrainingProblem.with_noise_weights):
    # with relative noise a probe of small value (the slow, dilute wall layer of u_z and
    # eps_s, the developed flow's u_x) measures it to a small absolute error, where the
    # plain mean square lets the fit miss it by as much as the fast core's noise. Its
    # floor (NOISE_WEIGHT_FLOOR) was set before any run. Measured, not kept
    # (ablation_pipe.md, noiseweights: pipe, heights8 at 5 % noise over the noisy recipe,
    # 32000 iterations, the height split): z = 0.11325 m held out (seed 0) raw 0.0694 ->
    # 0.063 (-9 %, inside the margin; z u_x -6.0, eps_s -2.2, theta_s -1.5), z = 0.42225 m
    # (seed 2) above the noise 0.0958 -> 0.200 (+108 %; u_x resolved better, z -104, but
    # u_z +7.0, eps_s +7.1 and theta_s +16.1 worse: held-out theta_s 0.087 -> 0.304);
    # raw over both +17 %, mixed.
    "noiseweights": {"noise_weights": True},
    # the residuals weighted by the share of the residual upstream of them in z
    # (causally_weighted), the outlet at exp(-3) of the inlet under an even residual:
    # a value set before any run, not chosen. Measured, not kept: from heights2 (pipe,
    # seed 0, 24000 iterations, over the recipe, read as ``rad`` above) the physics fell
    # (1.3e-3 -> 5.6e-5; the entry 9.8e-2 -> 2.6e-3) and the data misfit rose eightfold
    # (9.0e-6 -> 6.9e-5); the wall layer stayed cold (theta_s 0.003 -> 0.0035).
    "causal": {"causal_epsilon": 3.0},
    # each residual under the pseudo-Huber loss about its equation's median |r| over the
    # step's points (robustly_normed): the granular shock at the entry costs in proportion
    # to its residual, not its square, so the developed flow's small residuals are not
    # drowned by it. The median was set before any run, not chosen. Measured, not kept
    # (ablation_pipe.md, huberfour: pipe, heights4 over fast+lbfgs64+soap+walls, 32000
    # iterations, the height split): z = 0.11325 m held out (seed 0) 0.292 -> 0.481
    # (+65 %; held-out u_z 0.048 -> 0.15, theta_s 0.744 -> 0.955), z = 0.42225 m (seed 2)
    # 0.120 -> 0.141 (+18 %; theta_s 0.072 -> 0.052, u_z and eps_s worse), +40 % over both.
    "huberres": {"residual_norm": "pseudo_huber"},
    # the data warm-up also fits the probe rows interpolated linearly in z between them
    # (the row_starts diagnostic's start, inside the recipe's own schedule). Measured,
    # not kept: over the sparse layouts' recipe (fast+lbfgs64+soap) on pipe, heights4,
    # 24000 iterations, the height split (ablation_pipe.md, rowsfour, --held-out-only):
    # z = 0.11325 m held out (seed 0) 0.544 -> 0.368 (-32 %), z = 0.42225 m (seed 2)
    # 0.184 -> 0.478 (+160 %: held-out theta_s 0.119 -> 0.81, eps_s 0.108 -> 0.29), +33 %
    # over both. Between 0.11325 and 0.82725 m the linear start is far from the
    # development, and the physics does not undo it. Over the sparse recipe with the
    # walls (rowswalls, 32000 iterations, the same splits) neither: 0.292 -> 0.290 (-1 %)
    # and 0.120 -> 0.353 (+195 %; held-out eps_s 0.069 -> 0.259, theta_s 0.072 -> 0.533).
    "rowwarmup": {"data_warmup_rows": True},
    # for noisy probes: no data term fitted below the probes' own noise (Morozov).
    # Measured (ablation_pipe.md, heights8 at 5 % noise over fast+lbfgs64+soap, noisy
    # held-out probes): pipe, points splits 0 and 1, helps (-16 %; combined z u_x -5.7,
    # u_z -1.3, eps_s -3.5, theta_s -0.3); pipe_coarse, splits 0 and 1, mixed (theta_s
    # worse, z +3.6). Its theta_s factor fell to ~0.18 while the recipe's own theta_s
    # misfit already sat at 0.8-0.9 of its floor, inside the floor's own scatter.
    "discrepancy": {"data_discrepancy": True},
    # the same, holding a factor while its misfit lies within 2 standard errors of the
    # floor's own scatter: the ablation's NOISE_Z gate, set before any run of it.
    # Measured as above: pipe points splits 0 and 1 helps (-16 %; z -5.9 / -1.5 / -3.7 /
    # -0.4), pipe height split helps (-23 %; z -2.7 / -2.8 / -5.5 / +0.1), pipe_coarse
    # splits 0 and 1 help (z -5.9 / -4.5 / -4.6 / -3.8), pipe_glass (a reference none of this
    # was chosen on) split 0 helps (-14 %; z -3.3 / -2.0 / -2.7 / -1.3): no quantity worse
    # beyond two standard errors anywhere; pipe_glass split 1 helps too (raw -17 %; z
    # -1.1 / -3.5 / -3.7 / -2.6). The budgets' recipe for noisy probes (NOISY_RECIPE).
    "discrepancy2se": {"data_discrepancy": True, "discrepancy_band": 2.0},
}


#: One value of ``fast`` changed at a time (the learning rates keep their 100:1 decay),
#: for re-choosing the recipe's own values by held-out probes (``pipeline.ablation
#: --methods lr1e-3,...``). Not registered as presets: the ablation registers the ones
#: it runs.
SETTING_VARIANTS = {
    "lr1e-3": {"learning_rate": 1e-3, "final_learning_rate": 1e-5},
    "lr1e-2": {"learning_rate": 1e-2, "final_learning_rate": 1e-4},
    "lr3e-2": {"learning_rate": 3e-2, "final_learning_rate": 3e-4},
    "batch1024": {"batch_size": 1024},
    "batch4096": {"batch_size": 4096},
    "warmup2000": {"data_warmup": 2000},
    # the L-BFGS finish three times as long (with lbfgs64; the Adam phase is shorter by as much)
    "lbfgs3000": {"polish_iterations": 3000},
    # no L-BFGS finish (with lbfgs64 in the base: SOAP to the last step): for noisy probes,
    # which a float64 finish on a fixed collocation set may fit below their noise.
    # Measured, not kept (ablation_pipe.md, noisefinish: pipe, heights8 at 5 % noise over
    # NOISY_RECIPE, 32000 iterations, the height split): raw held-out 0.0694 -> 0.0705
    # (+2 %, z = 0.11325 m held out, seed 0; u_x and theta_s resolved worse, z +10.8 and
    # +4.7) and 0.147 -> 0.147 (z = 0.42225 m, seed 2; above the noise 0.0958 -> 0.0870,
    # u_z and eps_s resolved better, z -3.0 and -3.4, u_x worse, z +157), +1 % over both:
    # mixed: the noisy runs' held-out error does not come from the finish.
    "nofinish": {"polish_iterations": 0},
    # the data weight's sigmoid ending lower (paper: 0.7 -> 0.3), more weight on the
    # physics at the end: for noisy probes, which the data term would otherwise fit.
    # Measured, not kept (ablation_pipe_noise.md: heights8 at 5 % noise, seed 0, the
    # noisy held-out probes): 0.0643 -> 0.0694 (wmin0.1, +8 %) and 0.0763 (wmin0.03, +19 %)
    "wmin0.1": {"weight": DynamicWeight(w_min=0.1)},
    "wmin0.03": {"weight": DynamicWeight(w_min=0.03)},
}


def variant_preset(base: str, methods: tuple[str, ...]) -> Preset:
    """The preset ``base`` with the :data:`METHOD_VARIANTS` (or :data:`SETTING_VARIANTS`)
    named in ``methods`` switched on, named ``base+m1+m2``."""
    changes = {}
    for method in methods:
        changes.update(METHOD_VARIANTS.get(method) or SETTING_VARIANTS[method])
    return dataclasses.replace(PRESETS[base], name="+".join((base, *methods)), **changes)


PRESETS.update({f"fast+{method}": variant_preset("fast", (method,)) for method in METHOD_VARIANTS})
# The budgets' recipe since the full-grid ablation is ``fast+lbfgs64+soap``: the
# float64 L-BFGS finish above with SOAP instead of Adam before it. On pipe_coarse SOAP
# added to lbfgs64 was within the margin (above), but on the paper's 80 x 560 grid
# (ablation_pipe.md, "full" and "fullheight": scene pipe, heights8, seed 0, 24000
# iterations) the same held-out validation read 0.0158 -> 0.0041 (-74 %) with 1/8 of
# the probes held out and 0.0675 -> 0.0271 (-60 %) with one whole interior height
# (z = 0.11325 m) held out: the largest gain of any row on both splits, against lr
# 3e-2 (-26 % / -31 %) and a 3000-iteration L-BFGS finish (-18 %, height split).
PRESETS["fast+lbfgs64+soap"] = variant_preset("fast", ("lbfgs64", "soap"))
# Then with the energy residual over the network's own temperature (``thetares``,
# energy_scaled): on the 80 x 560 grid (ablation_pipe.md, "thetafull": heights8, 24000
# iterations, the height split) the held-out geomean read 0.0344 -> 0.0261 (-24 %,
# z = 0.11325 m held out, seed 0) and 0.115 -> 0.0826 (-28 %, z = 0.42225 m, seed 2),
# and on pipe_glass, where nothing was chosen ("thetaglass"), 0.0206 -> 0.0162 (-21 %).
# On pipe_coarse at 9000 iterations it was inside the margin (-13 % / -3 %, "thetaheight").
PRESETS["fast+lbfgs64+soap+thetares"] = variant_preset("fast", ("lbfgs64", "soap", "thetares"))
#: The recipe of the ``default`` and ``long`` budgets (see the comments above).
RECIPE = "fast+lbfgs64+soap+thetares"
# Their recipe for probes that state their noise (``pipeline run sample --noise``): the
# same with the banded discrepancy rule, chosen by noisy held-out probes at 5 % noise
# (the measurements at ``discrepancy2se`` above: it helped on all seven splits of pipe,
# pipe_coarse and pipe_glass, and no quantity was resolved worse anywhere). For
# noise-free probes the rule does nothing. ``thetares`` is not in it: over this recipe
# at 5 % noise (ablation_pipe.md, "noisetheta": pipe, 24000 iterations, the height
# split, the probes' own noise taken out) it read -9 % (z = 0.11325 m held out, seed 0:
# no clear change, u_x resolved better) and +13 % (z = 0.42225 m, seed 2: mixed, u_x
# better, u_z and theta_s resolved worse), so noisy probes keep it without.
PRESETS["fast+lbfgs64+soap+discrepancy2se"] = variant_preset("fast", ("lbfgs64", "soap", "discrepancy2se"))
NOISY_RECIPE = "fast+lbfgs64+soap+discrepancy2se"
# Their recipe for noise-free probes at fewer than SPARSE_HEIGHTS heights: the recipe
# without ``thetares``, which was chosen from eight heights and does not carry to four.
# On pipe, heights4, the height split (24000 iterations, one of the four heights held
# out, a quarter of the probes), ``thetares`` over fast+lbfgs64+soap read 0.388 -> 0.526
# (+36 %, z = 0.11325 m held out, seed 0: every held-out quantity worse), 0.479 -> 0.545
# (+14 %, the same height, seed 1, another host) and 0.184 -> 0.256 (+39 %, z = 0.42225
# m, seed 2: u_z 0.045 -> 0.149 and theta_s 0.119 -> 0.358 worse, eps_s 0.108 -> 0.072
# better) (ablation_pipe.md, "thetafour"): worse in each pair, though one training from
# four heights is not reproducible to better than ~40 % across hosts (seed 0's first
# row, 0.388, read 0.544 when trained again on another host). From six heights it helps
# (heights6, z = 0.11325 m, 0.0349 -> 0.0262, -25 %, "thetasix"), and from eight on
# both splits (above). Two heights have no interior height to hold out, so they take
# the rule of the sparser layout measured.
SPARSE_RECIPE = "fast+lbfgs64+soap"
#: Probe layouts at fewer distinct heights than this train with a budget's
#: ``sparse_preset`` (:meth:`Budget.for_probes`): the smallest count at which the
#: recipe's ``thetares`` was measured to help (six; at four it hurt on both splits).
SPARSE_HEIGHTS = 6


@dataclass(frozen=True)
class Budget:
    """A preset run for ``iterations`` steps; ``checkpoint_every`` steps between
    checkpoints, ``monitor_seconds`` of wall time between accuracy records; ``compile``:
    the loss through ``torch.compile`` (about 2x faster per step on this CPU, for a
    one-off 30-60 s); ``max_wall_s``: a guard that stops the run early (recorded as an
    event) when the machine is slower than the iteration count was sized for;
    ``noisy_preset``: the preset instead of ``preset`` for probes that state their noise
    (:meth:`for_probes`), None for the same preset on every probe set; ``sparse_preset``:
    likewise for noise-free probes at fewer than :data:`SPARSE_HEIGHTS` distinct heights."""

    name: str
    preset: str
    iterations: int
    checkpoint_every: int = 500
    monitor_seconds: float = 30.0
    log_every: int = 25
    compile: bool = False
    max_wall_s: float | None = None
    residuals: str = "jets"
    noisy_preset: str | None = None
    sparse_preset: str | None = None

    def for_probes(self, probe_noise: float, heights: int | None = None) -> "Budget":
        """The budget as it trains probes of relative noise ``probe_noise`` whose layout
        has ``heights`` distinct heights (None: not counted): with ``noisy_preset`` as its
        preset where the probes are noisy and it has one, else with ``sparse_preset``
        where they lie at fewer than :data:`SPARSE_HEIGHTS` heights and it has one, and
        with neither left either way (they have been applied)."""
        preset = self.preset
        if probe_noise > 0.0 and self.noisy_preset:
            preset = self.noisy_preset
        elif probe_noise == 0.0 and heights is not None and heights < SPARSE_HEIGHTS and self.sparse_preset:
            preset = self.sparse_preset
        return dataclasses.replace(self, preset=preset, noisy_preset=None, sparse_preset=None)

    def settings(self) -> dict:
        """Everything that determines the result, for provenance and up-to-date checks.
        The preset's fields of :data:`RECORDED_WHEN_SET` appear only when they differ from
        their defaults, so that the runs made before those methods existed keep their keys;
        likewise the budget's ``residuals`` engine when it is the jets, and its
        ``noisy_preset`` and ``sparse_preset`` when it has none (a run's budget is
        :meth:`for_probes` of it)."""
        preset = asdict(PRESETS[self.preset])
        defaults = {f.name: f.default for f in dataclasses.fields(Preset)}
        for name in RECORDED_WHEN_SET:
            if preset[name] == defaults[name]:
                del preset[name]
        budget = asdict(self)
        if budget["residuals"] == "jets":
            del budget["residuals"]
        for name in ("noisy_preset", "sparse_preset"):
            if budget[name] is None:
                del budget[name]
        return {"budget": budget, "preset": preset}


BUDGETS = {
    # A first look: the data warm-up and about a minute of physics (~3 min here).
    "quick": Budget("quick", "fast", iterations=7000, checkpoint_every=500, monitor_seconds=15.0, compile=True,
                    max_wall_s=240.0),
    # What `pipeline run all` uses: ~8-15 min at the 20-35 steps/s measured here
    # (the slower decay of 24000 steps beat 16000 at equal wall time), never more than
    # 17 min of training. The length against twice it (``long``), by held-out probes
    # (validation.json, scene pipe, heights8, this recipe; geometric mean of the held-out
    # L2 of u_x, u_z, eps_s, theta_s): points split, seed 0, 0.00408 -> 0.00333 (-18 %);
    # points split, seed 1, 0.00718 -> 0.00588 (-18 %); height split (z = 0.11325 m held
    # out), seed 0, 0.0271 -> 0.0251 (-7 %, inside the ablation's 10 % margin). u_x got
    # worse on both points splits (0.0143 -> 0.0154, 0.0206 -> 0.0230). Better on every
    # split, beyond the margin on two of three, at twice the training time. The default
    # stays at 24000 on cost: a study of 60 trainings (strategies x seeds x noise levels)
    # is about 7 h here at this budget and 14 h at ``long``, which stays the choice for
    # one accurate run (``--budget long``). Under this recipe (heights8, the height split,
    # z = 0.11325 m held out, seed 0, one host): 24000 iterations 0.0246, 32000 0.0202
    # (-18 %; held-out eps_s 0.0251 -> 0.0169, u_z unchanged at 0.0071; ablation_pipe.md,
    # "lengthshort", "lengthlong"); z = 0.08175 m held out, seed 1, the two side by side:
    # 0.0167 -> 0.0131 (-22 %; u_x 0.0331 -> 0.0195, eps_s 0.0201 -> 0.0151), -20 % over
    # both splits. At 5 % noise over NOISY_RECIPE, raw held-out: 0.0799 -> 0.0694 (-13 %,
    # z = 0.11325 m, seed 0) and 0.197 -> 0.147 (-25 %, z = 0.42225 m, seed 2), every
    # quantity better ("noiseshort", "noiselong"); random640, the points split, seed 0:
    # 0.00739 -> 0.0054 (-27 %, every quantity better; "randomshort", "randomlong");
    # heights4 over SPARSE_RECIPE, the height split, seed 0: 0.388 -> 0.337 (-13 %, u_z
    # worse; "fourshort", "fourlong"). Not adopted yet: it changes every committed run
    # (with their validations and the sparsity study's noisy rows, about 80 trainings),
    # and a step took 28.4 ms at two threads and 40.4 ms at one on the host that measured
    # seed 1 (`pipeline bench pinn`, idle), so 32000 steps need about 15 min there before
    # the L-BFGS finish: on a host 3x slower (132.6 ms at one thread) max_wall_s would
    # cut them short.
    "default": Budget("default", RECIPE, iterations=24000, checkpoint_every=1000, monitor_seconds=30.0,
                      compile=True, max_wall_s=1020.0, noisy_preset=NOISY_RECIPE, sparse_preset=SPARSE_RECIPE),
    "paper": Budget("paper", "paper", iterations=100000, checkpoint_every=1000, monitor_seconds=120.0,
                    compile=True),
    # Twice the default's steps: one more accurate run (the held-out reading above), and
    # the cost study's point for what more training buys.
    "long": Budget("long", RECIPE, iterations=48000, checkpoint_every=1000, monitor_seconds=60.0,
                   compile=True, max_wall_s=2400.0, noisy_preset=NOISY_RECIPE, sparse_preset=SPARSE_RECIPE),
}

#: The ways a budget can evaluate the physics residuals (``pipeline study cost``):
#: nested reverse-mode autograd (the reference implementation, eager), forward Taylor
#: jets eagerly, and the jets through torch.compile (what the budgets above use).
ENGINES = {
    "autograd": {"residuals": "autograd", "compile": False},
    "jets": {"residuals": "jets", "compile": False},
    "jets-compiled": {"residuals": "jets", "compile": True},
}
RESIDUAL_FUNCTIONS = {"jets": jet_residuals, "autograd": autograd_residuals}


def engine_budget(name: str, engine: str) -> str:
    """The name of budget ``name`` run with ``engine`` (:data:`ENGINES`): the budget
    itself when it already is that engine, else ``<name>@<engine>``, registered in
    :data:`BUDGETS` on first use."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r} (one of {', '.join(ENGINES)})")
    base = BUDGETS[name]
    if all(getattr(base, key) == value for key, value in ENGINES[engine].items()):
        return name
    variant = f"{name}@{engine}"
    BUDGETS.setdefault(variant, dataclasses.replace(base, name=variant, **ENGINES[engine]))
    return variant
# `pipeline run train --budget default+<method>`: the default budget with one method on
# (over ``fast``, whatever the probes' noise and layout)
BUDGETS.update({f"default+{method}": dataclasses.replace(BUDGETS["default"], name=f"default+{method}",
                                                         preset=f"fast+{method}", noisy_preset=None,
                                                         sparse_preset=None)
                for method in METHOD_VARIANTS})


#: The keyword arguments of :class:`GranularPINN` that a preset decides, and the preset
#: fields that hold them.
NETWORK_FIELDS = {"temperature": "temperature_output", "mirror": "mirror", "mirror_form": "mirror_form",
                  "fourier_features": "fourier_features", "fourier_sigma": "fourier_sigma",
                  "weight_factorisation": "weight_factorisation"}


def network_options(preset: Preset) -> dict:
    """Keyword arguments of :class:`GranularPINN` that the preset decides."""
    return {option: getattr(preset, name) for option, name in NETWORK_FIELDS.items()}


def recorded_network_options(record: dict) -> dict:
    """:func:`network_options` of a preset as a model.h5 records it (``settings_json``'s
    ``preset``, :meth:`Budget.settings`): a field the record lacks (left at its default,
    see :data:`RECORDED_WHEN_SET`, or from a run made before it existed) takes the
    :class:`Preset` default, so that an empty record is the paper's network."""
    defaults = {f.name: f.default for f in dataclasses.fields(Preset)}
    return {option: record.get(name, defaults[name]) for option, name in NETWORK_FIELDS.items()}


def build_model(scene: Scene, preset: Preset, probe_theta=None,
                generator: torch.Generator | None = None) -> GranularPINN:
    """The network for ``preset``; with the log-temperature output its a, b come from
    ``probe_theta`` (the training probes' theta_s, m2 s-2)."""
    model = GranularPINN.for_scene(scene, generator=generator, **network_options(preset))
    if preset.temperature_output == "log":
        if probe_theta is None:
            raise ValueError(f"preset {preset.name}: the log-temperature output needs the probe temperatures")
        model.set_log_temperature_statistics(probe_theta)
    return model


# -- the problem --------------------------------------------------------------------------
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
    #: Each probe's noise variance over R^2 t^2 (P,): 1/2 where it is the mean of a mirror
    #: pair (``with_mirrored_probes``); None: 1 for every probe.
    noise_variance_factor: torch.Tensor | None = None
    #: Each probe's factor on each data term's squared misfit (P, 4), in the order of
    #: DATA_TERMS (``with_noise_weights``); None: 1 for every probe.
    probe_weights: torch.Tensor | None = None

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
        weights = None if self.probe_weights is None else self.probe_weights.to(dtype)
        return dataclasses.replace(self, collocation=self.collocation.to(dtype),
                                   probe_points=self.probe_points.to(dtype),
                                   probe_values=self.probe_values.to(dtype), wall_points=walls,
                                   noise_variance_factor=self.noise_variance_factor, probe_weights=weights)

    def with_mirrored_probes(self, tolerance: float = 1e-9) -> "TrainingProblem":
        """The same problem with each probe that has a mirror twin (a probe at (-x, z),
        x != 0) replaced by the pair's mean, u_x taken as odd in x and u_z, eps_s,
        theta_s as even, for a scene symmetric about x = 0: the mean of two independent
        draws m = t (1 + R xi) has half the noise variance (``noise_variance_factor``).
        Probes without a twin, and those on x = 0, are left as they are."""
        points = self.probe_points.detach().double().cpu().numpy()
        values = self.probe_values.detach().double().cpu().numpy()
        keys = [(round(x / tolerance), round(z / tolerance)) for x, z in points]
        index = {key: i for i, key in enumerate(keys)}
        parity = np.array(MIRROR_PARITY)
        mirrored, factor = values.copy(), np.ones(len(points))
        for i, (kx, kz) in enumerate(keys):
            j = index.get((-kx, kz))
            if j is not None and j != i:
                mirrored[i] = 0.5 * (values[i] + parity * values[j])
                factor[i] = 0.5
        like = self.probe_values
        return dataclasses.replace(self, probe_values=torch.as_tensor(mirrored, dtype=like.dtype, device=like.device),
                                   noise_variance_factor=torch.as_tensor(factor, dtype=torch.float64,
                                                                         device=like.device))

    def with_noise_weights(self, floor: float = NOISE_WEIGHT_FLOOR) -> "TrainingProblem":
        """The same problem with each probe's misfit in each data term weighted by the
        inverse of that probe's noise variance, generalised least squares for probes that
        state their relative noise R: var(m) = R^2 t^2 (times ``noise_variance_factor``),
        estimated from m^2, so a probe of small value counts as the small absolute error it
        has. The variance is floored at ``floor`` times the term's RMS probe value, squared,
        and each term's factors are scaled so that the true field's expected misfit
        (:func:`noise_floors`) is what it was: only how that misfit is shared among the
        probes changes. A term whose probes are all zero keeps factor 1."""
        if self.probe_noise <= 0.0:
            raise ValueError("noise weights need probes that state their noise (pipeline run sample --noise R); "
                             "these are exact")
        plain = dataclasses.replace(self, probe_weights=None)
        _, parts = _floor_parts(plain)
        values = self.probe_values.detach().double()
        variance = values ** 2
        if self.noise_variance_factor is not None:
            variance = variance * self.noise_variance_factor.to(values.device)[:, None]
        floors = floor ** 2 * (values ** 2).mean(dim=0)
        base = _term_weights(plain)
        columns = []
        for k, name in enumerate(DATA_TERMS):
            part = parts[name]
            if float(floors[k]) == 0.0:
                columns.append(torch.ones_like(part))
                continue
            factor = 1.0 / ((variance[:, k] + floors[k]) * base[:, k])
            columns.append(factor * part.sum() / (factor * part).sum())
        weights = torch.stack(columns, dim=1).to(self.probe_values.dtype)
        return dataclasses.replace(self, probe_weights=weights)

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
    """The number of distinct heights of probes at heights ``z`` (:meth:`Budget.for_probes`)."""
    return int(np.unique(np.asarray(torch.as_tensor(z).detach().cpu().double())).size)


def physics_losses(model: GranularPINN, points: torch.Tensor, scene: Scene,
                   residuals_of=jet_residuals) -> dict[str, torch.Tensor]:
    """Mean squared dimensionless residuals at ``points``; ``residuals_of`` is
    :func:`pinn.residuals.jet_residuals` (training) or ``autograd_residuals`` (reference)."""
    residuals = residuals_of(model, points, scene)
    scales = residual_scales(scene)
    return {f"loss_{eq}": ((residuals[eq] / scales[eq]) ** 2).mean() for eq in EQUATIONS}


#: The floor of the local scale of :func:`locally_scaled`, as a fraction of the RMS of
#: the local scales over the step's collocation points.
LOCAL_SCALE_FLOOR = 0.1


def relative_weight(size: torch.Tensor) -> torch.Tensor:
    """w_i = mean_j(sigma_j^2) / sigma_i^2 with sigma_i = size_i + LOCAL_SCALE_FLOOR
    rms_j(size_j): the weight of :func:`locally_scaled` and :func:`energy_scaled`."""
    sigma = size + LOCAL_SCALE_FLOOR * size.pow(2).mean().sqrt()
    return sigma.pow(2).mean() / sigma.pow(2)


def locally_scaled(residuals_of, bands: int | None = None):
    """``residuals_of`` with each point's residual reweighted by the size of its own
    equation's terms there (``residual_scaling = "local"``).

    Why: with one scale per equation (the paper's rho u0^n / L), the entry region, where
    the flow develops and every term is large, holds 92-97 % of each equation's squared
    residual (measured on the committed heights8 run, z < 0.15 m, 18 % of the domain);
    the developed flow's terms are 8-16x smaller, so the PINN there satisfies z-momentum
    and energy only to 18 % and 25 % of their largest term (the CFD reference: 5 % and 6 %,
    ``pipeline check --residual``), and from two probe heights (``heights2``) to 78 % and
    59 %. Here the residual r_i at point i is multiplied by sqrt(w_i),

        w_i = mean_j(sigma_j^2) / sigma_i^2,  sigma_i = s_i / S + LOCAL_SCALE_FLOOR rms_j(s_j / S),

    s_i the largest |term| of the equation at point i (:func:`pinn.residuals.steady_residuals`
    with ``terms=True``), S the equation's global scale; no gradient flows through w. A
    residual that is the same fraction of its local terms everywhere then costs what it
    costs under the global scale, so the balance with the data term is kept while every
    region's relative residual counts alike. The floor keeps points where every term
    vanishes (u_x on the axis) from taking the weight.

    With ``bands`` (``residual_scaling = "band"``), s_i / S is replaced by its RMS over the
    step's points in i's z-band, one of ``bands`` of equal height over the channel: each
    band's residual counts relative to its own terms, as above, while within a band the
    wall and the core keep their global proportion (pointwise scaling also lifts the
    points where every term is small, the axis and the cold core)."""

    def scaled(model, points, scene, *, terms: bool = False):
        if terms:
            raise ValueError("locally scaled residuals have no separate terms")
        balance = residuals_of(model, points, scene, terms=True)
        scales = residual_scales(scene)
        out = {}
        for equation, parts in balance.items():
            values = list(parts.values())
            residual = sum(values[1:], values[0])
            with torch.no_grad():
                size = torch.stack([value.abs() for value in values]).amax(dim=0) / scales[equation]
                if bands:
                    size = band_rms(size, points[:, 1] / scene.geometry.height, bands)
            out[equation] = residual * relative_weight(size).sqrt()
        return out

    return scaled


#: What each energy-residual scaling of :func:`energy_scaled` divides by, from the
#: network's own fields at the point.
ENERGY_SIZES = {
    "temperature": lambda fields: fields.theta_s,
    "kinetic": lambda fields: fields.eps_s.clamp(min=0.0) * fields.theta_s.clamp(min=0.0).sqrt(),
}


def energy_scaled(residuals_of, size: str = "temperature"):
    """``residuals_of`` with each point's energy residual reweighted by a size of the
    network's own fields there; the other equations unchanged. ``size`` "temperature"
    (``residual_scaling = "temperature"``) divides by theta_s, "kinetic"
    (``residual_scaling = "kinetic"``) by eps_s sqrt(theta_s).

    Why: every term of the energy balance carries a power of Theta (production through
    mu_s ~ sqrt(Theta), dissipation ~ Theta^1.5, conduction through k_s ~ sqrt(Theta)), so a
    region the network holds cold leaves a small residual at the global scale rho u0^3 / L
    whatever its balance. From two probe heights (``heights2``) the PINN's wall layer
    stays cold (theta_s 0.004-0.009 against the reference's 0.18-0.38, over z = 0.05-0.4 m,
    with the walls' conditions on), so no solids migrate to the axis. Divided by Theta, the
    balance reads per unit of temperature: the shear production, ~ |grad u|^2 / sqrt(Theta),
    grows where the layer is cold. The layer is nearly empty too (eps_s 0.008-0.013 at z =
    0.2 m against the reference's 0.02, where the network's own energy residual is its
    unbalanced production, 1e-4-1e-3 of the global scale): divided by eps_s sqrt(Theta),
    the scale of the kinetic viscosity's share per unit of solids, the production of an
    empty, cold, sheared layer no longer vanishes with it. The energy residual r_i is
    multiplied by sqrt(w_i),

        w_i = mean_j(sigma_j^2) / sigma_i^2,  sigma_i = s_i + LOCAL_SCALE_FLOOR rms_j(s_j),

    s_i the size at point i, no gradient through w (the normalisation of
    :func:`locally_scaled`: a residual in proportion to the size costs what it costs under
    the global scale). One more forward pass of the network a step, without a graph.
    Measured: neither size warms that layer (:data:`METHOD_VARIANTS`, thetares and
    kineticres)."""
    size_of = ENERGY_SIZES[size]

    def factors(model, points):
        with torch.no_grad():
            return {"energy": relative_weight(size_of(model(points))).sqrt()}

    return with_factors(residuals_of, factors, "energy-scaled")


def with_factors(residuals_of, factors_of, kind: str):
    """``residuals_of`` with each residual that ``factors_of(model, points)`` names
    multiplied by its factor there, the others unchanged: the frame of
    :func:`energy_scaled` and :func:`residuals_per_unit`. ``kind`` names them in the
    error for ``terms=True``, which they cannot give."""

    def factored(model, points, scene, *, terms: bool = False):
        if terms:
            raise ValueError(f"{kind} residuals have no separate terms")
        residuals = dict(residuals_of(model, points, scene))
        for equation, factor in factors_of(model, points).items():
            residuals[equation] = residuals[equation] * factor
        return residuals

    return factored


def held_ratio(size: torch.Tensor) -> torch.Tensor:
    """size_held / size, size_held = size without its gradient: exactly 1 in value,
    d/dsize = -1 / size. r times it squares to r^2 in value, with the gradient of
    size_held^2 (r / size)^2 (:func:`residuals_per_unit`)."""
    size = size.clamp(min=torch.finfo(size.dtype).tiny)
    return size.detach() / size


#: What each equation's residual is divided by in its gradient under
#: :func:`residuals_per_unit`, per ``residual_scaling``, from the network's own fields.
PER_UNIT_SIZES = {
    "rooted": {"energy": lambda fields: fields.theta_s.sqrt()},
    "unit": {"energy": lambda fields: fields.eps_s * fields.theta_s.sqrt(),
             "momentum_x": lambda fields: fields.eps_s, "momentum_z": lambda fields: fields.eps_s},
}


def residuals_per_unit(residuals_of, scaling: str = "rooted"):
    """``residuals_of`` with each residual r named in ``PER_UNIT_SIZES[scaling]`` replaced
    by r :func:`held_ratio` (size), the size taken from the network's own fields at the
    point, the other equations unchanged (``residual_scaling`` "rooted": the energy
    residual per sqrt(theta_s); "unit": the energy residual per eps_s sqrt(theta_s) and
    the momentum residuals per eps_s). Every residual, so the loss, keeps its value; the
    loss's gradient in the network's fields is that of the balance per unit of the size,
    the same equation wherever the size is positive.

    Why: every term of the energy balance carries a power of Theta: the shear production
    a sqrt(Theta), the dissipation b Theta^1.5 (a ~ mu_s's kinetic share times the shear
    rate squared, b ~ eps_s^2 g0). So Theta = 0 is a root of the steady balance wherever
    the flow is sheared, one a transient run never stays on (production outgrows
    dissipation there), and where the layer holds few solids (b small) the root a / b lies
    far off: the descent of r^2 = (a sqrt(Theta) - b Theta^1.5)^2 then leads down to the
    cold root. From two probe heights (heights2, with the walls' no slip) the PINN's wall
    layer goes that way right behind the inlet row: at z = 0.03 m its first column reads
    production 3015 against conduction 943 and dissipation 70 (W m-3; the CFD 4192, 3043,
    1307), theta_s 0.12 falling to 0.026 m2 s-2 by z = 0.05 m (the CFD 0.41, 0.38).
    Divided by sqrt(Theta), the balance a - b Theta has the one root a / b, and its descent
    leads there from below. A cold layer is inviscid, though, and an inviscid layer that
    decelerates balances its momentum only when empty (eps_s rho u . grad u = 0 at eps_s =
    0): with the energy alone rooted ("rooted") heights2's layer came out a little warmer
    and emptier (README, "PINN methods"). Per unit of solids ("unit") the momentum
    residual of a decelerating layer no longer vanishes as it empties, nor the energy
    residual as it empties or cools. Held at each point's own value, the division changes
    no weight (unlike :func:`energy_scaled`, which divides values and leaves the
    direction). One more forward pass of the network a step, with its graph. The gradient
    is no loss's own: the L-BFGS finish's line search weighs the plain loss's values
    against it. Measured: neither warms that layer (:data:`METHOD_VARIANTS`, rootres and
    unitres)."""
    sizes = PER_UNIT_SIZES[scaling]

    def factors(model, points):
        fields = model(points)
        return {equation: held_ratio(size_of(fields)) for equation, size_of in sizes.items()}

    return with_factors(residuals_of, factors, "per-unit")


def causal_weight(z: torch.Tensor, squares: torch.Tensor, epsilon: float) -> torch.Tensor:
    """w_i = exp(-epsilon U_i) / mean_j exp(-epsilon U_j), U_i = sum_{j upstream of i} s_j /
    sum_j s_j: the share of the summed squared residual ``squares`` that lies at points of
    smaller ``z`` than i's (ties: in the order of a stable sort). The weight of
    :func:`causally_weighted`."""
    order = torch.argsort(z, stable=True)
    ordered = squares[order]
    share = torch.empty_like(squares)
    share[order] = (torch.cumsum(ordered, 0) - ordered) / ordered.sum().clamp(min=torch.finfo(squares.dtype).tiny)
    weight = torch.exp(-epsilon * share)
    return weight / weight.mean()


def causally_weighted(residuals_of, epsilon: float):
    """``residuals_of`` with every residual at point i multiplied by sqrt(w_i) of
    :func:`causal_weight`, s_i the sum over the equations of (r / S)^2 there (S the
    global scales), no gradient through w (``causal_epsilon``).

    Why: from two probe heights (``heights2``, seed 0, the ``fast+lbfgs64+soap`` recipe)
    the PINN satisfies its own loss ten times worse than a field trained on eight heights
    does (physics 3.0e-4 against 2.6e-5 on the pipe grid, data 6.8e-6 against 4.3e-6,
    both read against the heights2 probes by :mod:`pipeline.loss_reading`): the hot,
    retarded wall layer is the lower minimum and training does not find it. Its residual
    sits at the entry (z < 0.01 m: 1.8e-2 against the other's 1.2e-3), where the wall
    layer's temperature falls from the inlet row's 0.5 to 0.03 m2 s-2 by z = 0.05 m and
    the layer then speeds up to 1.5 m/s (the reference: hot, slowing to 0.07 m/s). A
    failure to carry the entry's solution downstream (Daw et al. 2023), for which Wang,
    Sankaran and Perdikaris (2024) weight each time slab by the residual before it; here
    the marching direction is z. The weights are normalised to mean 1, so the physics
    keeps its balance with the data; with the residual spread evenly in z the outlet
    weighs exp(-epsilon) of the inlet. Measured: it lowers that loss's physics but not its
    data misfit, and the layer stays cold (:data:`METHOD_VARIANTS`, causal)."""

    def weighted(model, points, scene, *, terms: bool = False):
        if terms:
            raise ValueError("causally weighted residuals have no separate terms")
        residuals = residuals_of(model, points, scene)
        scales = residual_scales(scene)
        with torch.no_grad():
            squares = sum((residuals[equation] / scales[equation]) ** 2 for equation in EQUATIONS)
            root = causal_weight(points[:, 1], squares, epsilon).sqrt()
        return {equation: residual * root for equation, residual in residuals.items()}

    return weighted


def pseudo_huber_factor(residual: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """sqrt(2 / (1 + sqrt(1 + (r / delta)^2))): r times it squares to the pseudo-Huber
    loss 2 delta^2 (sqrt(1 + (r / delta)^2) - 1), 1 at r = 0 and smooth through it."""
    return (2.0 / (1.0 + (1.0 + (residual / delta) ** 2).sqrt())).sqrt()


#: delta's floor, as a fraction of the equation's global scale (a residual that
#: vanishes at most points, u_x's on the axis, would otherwise have delta 0).
PSEUDO_HUBER_FLOOR = 1e-12


def robustly_normed(residuals_of):
    """``residuals_of`` with every equation's residual r at each point replaced by
    r :func:`pseudo_huber_factor` (r, delta), delta the median |r| of that equation over
    the step's points, no gradient through delta (``residual_norm = "pseudo_huber"``):
    the mean square of the result is the pseudo-Huber loss about delta, with the
    gradient of that loss (the factor itself is differentiated).

    Why: the cold inlet stream meets the no-slip walls in an oblique granular shock from
    each inlet corner (README, the CFD reference), which a smooth network can only smear.
    The residual of a smeared jump grows as its width shrinks, and under the mean square
    the entry holds most of each equation's loss, so that the developed flow's residuals,
    100 to 1000 times smaller, hardly count (``pipeline check --residual`` of the committed
    heights2 field: z-momentum and energy met to 78 % and 59 % of their largest terms there).
    Linear above delta, a residual's cost grows as its size, as the L1 norm natural to
    conservation laws with shocks would have it; quadratic below, as the mean square.
    Measured: from four heights it makes the held-out probes worse (:data:`METHOD_VARIANTS`,
    huberres)."""

    def normed(model, points, scene, *, terms: bool = False):
        if terms:
            raise ValueError("robustly normed residuals have no separate terms")
        residuals = residuals_of(model, points, scene)
        scales = residual_scales(scene)
        out = {}
        for equation, residual in residuals.items():
            with torch.no_grad():
                delta = residual.abs().median().clamp(min=PSEUDO_HUBER_FLOOR * scales[equation])
            out[equation] = residual * pseudo_huber_factor(residual, delta)
        return out

    return normed


def band_rms(values: torch.Tensor, height_fraction: torch.Tensor, bands: int) -> torch.Tensor:
    """At each point, the RMS of ``values`` over the points in its band: the band of
    ``height_fraction`` (z / H, in [0, 1]) among ``bands`` of equal height."""
    band = (height_fraction * bands).long().clamp(0, bands - 1)
    squares = torch.zeros(bands, dtype=values.dtype, device=values.device).index_add_(0, band, values.pow(2))
    counts = torch.zeros(bands, dtype=values.dtype, device=values.device).index_add_(0, band, torch.ones_like(values))
    return (squares / counts.clamp(min=1.0)).sqrt()[band]


def data_losses(model: GranularPINN, problem: TrainingProblem) -> dict[str, torch.Tensor]:
    """The four parts of L_data (means over probes) and their sum."""
    u0 = problem.scene.inlet.u_z
    fields = model(problem.probe_points)
    data = problem.probe_values
    squares = {
        "loss_data_u_x": ((fields.u_x - data[:, 0]) / u0) ** 2,
        "loss_data_u_z": ((fields.u_z - data[:, 1]) / u0) ** 2,
        "loss_data_eps_s": (fields.eps_s - data[:, 2]) ** 2,
        "loss_data_theta_s": problem.temperature_weight * ((fields.theta_s - data[:, 3]) / u0 ** 2) ** 2,
    }
    if problem.probe_weights is not None:
        squares = {name: problem.probe_weights[:, k] * squares[name] for k, name in enumerate(DATA_TERMS)}
    parts = {name: square.mean() for name, square in squares.items()}
    parts["loss_data"] = parts["loss_data_u_x"] + parts["loss_data_u_z"] + parts["loss_data_eps_s"] \
        + parts["loss_data_theta_s"]
    return parts


def _term_weights(problem: TrainingProblem) -> torch.Tensor:
    """Each probe's weight (P, 4) on each data term's squared misfit in :func:`data_losses`,
    in float64: 1 / u0^2 for the velocities, 1 for eps_s, lambda_Th / u0^4 for theta_s,
    each times ``probe_weights`` where the problem has them."""
    u0 = problem.scene.inlet.u_z
    theta = problem.temperature_weight.detach().double() / u0 ** 4
    weights = torch.stack([torch.full_like(theta, 1.0 / u0 ** 2), torch.full_like(theta, 1.0 / u0 ** 2),
                           torch.ones_like(theta), theta], dim=1)
    if problem.probe_weights is not None:
        weights = weights * problem.probe_weights.detach().double().to(weights.device)
    return weights


def _floor_parts(problem: TrainingProblem) -> tuple[float, dict[str, torch.Tensor]]:
    """R^2 / (1 + R^2) and, per data term, each probe's m^2 with the term's own weight
    (:func:`_term_weights`); for a probe that is the mean of a mirror pair
    (``noise_variance_factor`` f, 1/2; TrainingProblem.with_mirrored_probes) its m^2 times
    v / (1 + v) over R^2 / (1 + R^2), v = f R^2, so that the share times the part is the
    probe's own expected (t - m)^2."""
    noise = problem.probe_noise
    values = problem.probe_values.detach().double()
    weights = _term_weights(problem)
    share = noise ** 2 / (1.0 + noise ** 2)
    parts = {name: weights[:, k] * values[:, k] ** 2 for k, name in enumerate(DATA_TERMS)}
    if problem.noise_variance_factor is not None and share > 0.0:
        variance = noise ** 2 * problem.noise_variance_factor.to(values.device)
        relative = variance / (1.0 + variance) / share
        parts = {name: relative * part for name, part in parts.items()}
    return share, parts


def noise_floors(problem: TrainingProblem) -> dict[str, float]:
    """Each data term of :func:`data_losses` as the true field would read it against the
    probes, in expectation over their noise: with m = t (1 + R xi), (t - m)^2 = R^2 t^2 xi^2,
    and t^2 is estimated by m^2 / (1 + R^2). Per term, with the term's own weights:
    R^2 / (1 + R^2) mean(m^2) / u0^2 for the velocities, R^2 / (1 + R^2) mean(m^2) for
    eps_s, and R^2 / (1 + R^2) mean(lambda_Th m^2) / u0^4 for theta_s (lambda_Th = u0^2 / m:
    R^2 / (1 + R^2) mean(m) / u0^2). All zero for exact probes."""
    share, parts = _floor_parts(problem)
    return {name: float(share * part.mean()) for name, part in parts.items()}


def noise_floor_spreads(problem: TrainingProblem) -> dict[str, float]:
    """The relative standard deviation, over noise draws, of what the true field reads
    against the probes (the scatter about :func:`noise_floors`): the term is
    mean_i(c_i xi_i^2) with c_i its probe's share, and var(xi^2) = 2 for the sampler's
    Gaussian xi, so sqrt(2 sum c_i^2) / sum c_i. A term carried by a few probes (the hot
    wall probes of theta_s) scatters more. Zero where a term's probes are all zero."""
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


class SigmoidWeighting:
    """The paper's weights: ``loss`` = (1 - w_data) sum(L_phys) + w_data L_data with
    w_data from :class:`DynamicWeight` (eq. 31)."""

    def __init__(self, schedule: DynamicWeight):
        self.schedule = schedule

    def weigh(self, terms: dict, step: int, total: int, points=None) -> tuple[dict, float]:
        w_data = self.schedule.data_weight(step, total)
        return weighted_total(terms, w_data), w_data

    def log_entries(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class BalancedWeighting:
    """``loss`` = sum_i lambda_i L_i over the four equations and the four data terms, the
    lambda_i from :class:`pinn.weighting.GradientNormBalance`, re-estimated at the first
    Adam step of the physics and every ``every`` steps after it, from the step's own
    collocation ``points`` (the L-BFGS polish passes none and keeps them). The gradients
    of the single terms come from an eager evaluation of the loss: a compiled backward
    with donated buffers cannot be run once per term (it refuses ``retain_graph``), so an
    update costs one eager forward pass and eight backward passes. Recorded as ``lambda_<term>`` in
    the history's log, and as w_data the data terms' share of the weights."""

    def __init__(self, balance: GradientNormBalance, model: GranularPINN, problem: "TrainingProblem",
                 start: int):
        self.balance, self.model, self.problem, self.start = balance, model, problem, start

    def weigh(self, terms: dict, step: int, total: int, points=None) -> tuple[dict, float]:
        if points is not None and self.balance.due(step, self.start):
            self.balance.update(loss_terms(self.model, self.problem, points), self.model.parameters())
        return {**terms, "loss": self.balance.total(terms)}, self.balance.data_share()

    def log_entries(self) -> dict[str, float]:
        weights = self.balance.weights or {}
        return {f"lambda_{name.removeprefix('loss_')}": weights.get(name, math.nan) for name in self.balance.names}

    def state_dict(self) -> dict:
        return self.balance.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.balance.load_state_dict(state)


class DiscrepancyWeighting(SigmoidWeighting):
    """The paper's sigmoid w_data, with each data term scaled by its factor of
    :class:`pinn.weighting.DiscrepancyControl`: ``loss`` = (1 - w_data) sum(L_phys) +
    w_data sum_i factor_i L_data_i. The factors follow the Adam steps' data terms (the
    L-BFGS polish passes no points and keeps them, so that its objective stays fixed).
    Recorded as ``discrepancy_<field>`` in the history's log."""

    def __init__(self, schedule: DynamicWeight, control: DiscrepancyControl):
        super().__init__(schedule)
        self.control = control

    def weigh(self, terms: dict, step: int, total: int, points=None) -> tuple[dict, float]:
        if points is not None:
            self.control.observe(terms)
        w_data = self.schedule.data_weight(step, total)
        physics = sum(terms[name] for name in PHYSICS_TERMS)
        return {**terms, "loss": (1.0 - w_data) * physics + w_data * self.control.total(terms)}, w_data

    def log_entries(self) -> dict[str, float]:
        return {f"discrepancy_{name.removeprefix('loss_data_')}": factor
                for name, factor in self.control.factors.items()}

    def state_dict(self) -> dict:
        return self.control.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.control.load_state_dict(state)


def make_weighting(preset: Preset, model: GranularPINN, problem: "TrainingProblem", total: int):
    """The loss weighting the preset names (``loss_balance``) for a run of ``total`` steps."""
    if preset.data_discrepancy and preset.loss_balance != "sigmoid":
        raise ValueError(f"preset {preset.name}: the discrepancy control scales the sigmoid weighting's data "
                         f"terms; it does not combine with loss_balance={preset.loss_balance!r}")
    if preset.loss_balance == "sigmoid":
        if preset.data_discrepancy and problem.probe_noise > 0.0:
            bands = {name: preset.discrepancy_band * spread for name, spread in noise_floor_spreads(problem).items()}
            return DiscrepancyWeighting(preset.weight, DiscrepancyControl(noise_floors(problem),
                                                                          every=preset.discrepancy_every,
                                                                          bands=bands))
        return SigmoidWeighting(preset.weight)
    if preset.loss_balance == "gradient_norm":
        if total - min(preset.polish_iterations, total) <= preset.data_warmup:
            raise ValueError(f"preset {preset.name}: the gradient-norm balance needs at least one Adam step "
                             f"of the physics before the L-BFGS polish to estimate its weights")
        balance = GradientNormBalance(PHYSICS_TERMS + DATA_TERMS, preset.balance_every, preset.balance_alpha)
        return BalancedWeighting(balance, model, problem, start=preset.data_warmup)
    raise ValueError(f"unknown loss balance {preset.loss_balance!r}")


def total_loss(model: GranularPINN, problem: TrainingProblem, points: torch.Tensor,
               w_data: float, residuals_of=jet_residuals) -> dict[str, torch.Tensor]:
    """Every loss term and ``loss`` = w_phy sum(L_phys) + w_data L_data."""
    return weighted_total(loss_terms(model, problem, points, residuals_of), w_data)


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
            import sys

            print(f"pinn: torch.compile failed ({type(error).__name__}: {str(error).splitlines()[0][:200]}); "
                  f"training eagerly", file=sys.stderr)
            chosen["function"] = eager
            result = eager(points)
        return result

    return call


@torch.no_grad()
def predict(model: GranularPINN, points: torch.Tensor, batch: int = 16384) -> dict[str, np.ndarray]:
    """Values of the four fields at ``points`` (N, 2), as float64 numpy arrays."""
    points = points.to(next(model.parameters()).dtype)  # float64 weights during a float64 polish
    chunks = [model(points[start:start + batch]) for start in range(0, points.shape[0], batch)]
    return {name: torch.cat([getattr(c, name) for c in chunks]).double().cpu().numpy()
            for name in Fields._fields}


# -- the loop -----------------------------------------------------------------------------
@dataclass
class TrainingResult:
    """What a finished (or stopped) run returns; ``state`` is the final checkpoint state."""

    state: dict
    iterations: int
    wall_s: float


def new_history() -> dict[str, list]:
    """Empty history: per-log-step loss terms, per-monitor accuracy, events."""
    return {
        "log": {key: [] for key in ("step", "wall_s", "learning_rate", "w_data", *LOSS_TERMS)},
        "monitor": {"step": [], "wall_s": []},
        "events": {"step": [], "restored_to": [], "learning_rate_factor": [], "reason": []},
    }


def make_optimizer(model: GranularPINN, preset: Preset) -> torch.optim.Optimizer:
    if preset.optimizer == "adam":
        return torch.optim.Adam(model.parameters(), lr=preset.learning_rate)
    if preset.optimizer == "soap":
        from pytorch_optimizer import SOAP

        return SOAP(model.parameters(), lr=preset.learning_rate, weight_decay=0.0,
                    precondition_frequency=preset.soap_precondition_every)
    raise ValueError(f"unknown optimizer {preset.optimizer!r} (preset {preset.name}): adam or soap")


def _snapshot(model, optimizer, generator, step, lr_factor) -> dict:
    return {
        "model": copy.deepcopy(model.state_dict()),
        "optimizer": copy.deepcopy(optimizer.state_dict()),
        "generator": generator.get_state().clone(),
        "step": step,
        "lr_factor": lr_factor,
    }


def warmup_terms(model: GranularPINN, problem: TrainingProblem) -> dict[str, torch.Tensor]:
    """The data warm-up (see :class:`Preset`): the paper's data terms for the record, the
    physics terms zero, and ``loss`` = the velocity and fraction terms plus
    mean (ln Th - ln Th')^2."""
    terms = data_losses(model, problem)
    zero = torch.zeros((), dtype=problem.probe_values.dtype, device=problem.probe_values.device)
    theta = model(problem.probe_points).theta_s
    log_misfit = ((torch.log(theta) - torch.log(problem.probe_values[:, 3].clamp(min=TEMPERATURE_WEIGHT_FLOOR)))
                  ** 2).mean()
    loss = terms["loss_data_u_x"] + terms["loss_data_u_z"] + terms["loss_data_eps_s"] + log_misfit
    return {**{name: zero for name in PHYSICS_TERMS}, **terms, "loss": loss}


#: Loss evaluations one L-BFGS iteration may spend, its line search included. torch's
#: default (max_iter * 5 // 4 = 1 for one iteration per call) leaves the strong-Wolfe
#: search no trial beyond the first: whenever the unit step fails the Armijo test it
#: returns t = 0 and the weights never move (measured on pipe_coarse from the fast
#: preset's end point: 20 iterations, 0 displacement). 25 is torch's own max_ls.
POLISH_EVALUATIONS = 26


def _make_polisher(model: GranularPINN, preset: Preset) -> torch.optim.LBFGS:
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
    if not bool(torch.isfinite(terms["loss"])) or not _all_finite(model.parameters()):
        return None
    return terms, evaluated["w_data"]


class Polish:
    """The L-BFGS finish of the last ``preset.polish_iterations`` steps (see :class:`Preset`):
    its collocation draw, its optimiser and its precision.

    With ``polish_dtype`` "float64" the network is promoted when the polish begins and the
    loss is evaluated on a float64 copy of the problem (compiled anew when the budget
    compiles): L-BFGS's curvature pairs and its line search lose their meaning where
    float32 round-off is the size of the loss decrease they measure. The weights stay
    float64 from then on (:func:`predict` evaluates in the weights' precision).
    """

    def __init__(self, model: GranularPINN, problem: TrainingProblem, preset: Preset, start: int,
                 compute_terms, compile_enabled: bool, residuals_of=jet_residuals):
        self.model, self.preset, self.start = model, preset, start
        self.dtype = getattr(torch, preset.polish_dtype) if preset.polish_dtype else None
        self.problem, self.compute_terms = problem, compute_terms
        self.compile_enabled, self.residuals_of = compile_enabled, residuals_of
        self.optimizer, self.index = None, None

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
        self.optimizer = _make_polisher(self.model, self.preset)

    def step(self, weigh):
        points = self.problem.collocation[self.index.to(self.problem.collocation.device)]
        return _polish_step(self.model, self.optimizer, self.compute_terms, points, weigh)

    def stop(self) -> None:
        self.optimizer = None

    def state_dict(self) -> dict:
        if self.optimizer is None:
            return {}
        return {"polish_optimizer": self.optimizer.state_dict(), "polish_index": self.index}

    def load_state_dict(self, state: dict) -> None:
        self.promote()
        self.index = state["polish_index"]
        self.optimizer = _make_polisher(self.model, self.preset)
        self.optimizer.load_state_dict(state["polish_optimizer"])


def _all_finite(tensors) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors if t is not None)


class ProgressLines:
    """Training progress as a plain line on stderr every ``interval`` seconds (for a
    log file, where a tqdm bar shows only at the end): step, loss, w_data, steps/s
    over the last interval (the data warm-up runs several times faster than the
    physics phase, so a rate since the start would promise too early an end), ETA."""

    def __init__(self, label: str, total: int, start_step: int, interval: float = 30.0,
                 clock: Callable[[], float] = time.perf_counter):
        self.label, self.total, self.interval, self.clock = label, total, interval, clock
        self.last = clock()
        self.last_step = start_step

    def maybe(self, step: int, log: dict, w_data: float) -> None:
        now = self.clock()
        if now - self.last < self.interval:
            return
        rate = (step - self.last_step) / max(now - self.last, 1e-9)
        self.last, self.last_step = now, step
        remaining = (self.total - step) / rate if rate > 0 else float("nan")
        loss = log["loss"][-1] if log.get("loss") else float("nan")
        print(f"{self.label}: step {step} / {self.total}, loss {loss:.3e}, w_data {w_data:.3f}, "
              f"{rate:.1f} steps/s, ETA {remaining / 60:.1f} min", file=sys.stderr, flush=True)


#: The pace a run's end is projected from: each window of ``PACE_WINDOW_S`` seconds of
#: wall time gives one projection, and ``PACE_WINDOWS`` in a row must fall past the
#: budget's wall-time limit before the run says it will be cut short (one window may
#: hold the physics phase's one-off torch.compile, 10-20 s).
PACE_WINDOW_S = 30.0
PACE_WINDOWS = 2


class PaceWatch:
    """Says once, as soon as the pace shows it, that the budget's wall-time guard will
    stop a run before its last step, so that a machine (or a residual engine) slower
    than the budget was sized for is seen in the first minutes, not at the end. The
    projection is the remaining steps at the last window's pace (the data warm-up runs
    several times faster than the physics phase, so it never projects too late an end)."""

    def __init__(self, limit: float | None, total: int, start_step: int, wall: Callable[[], float]):
        self.limit, self.total, self.wall = limit, total, wall
        self.mark_wall, self.mark_step = wall(), start_step
        self.over = 0
        self.said = limit is None

    def check(self, step: int) -> str | None:
        """The warning, the first time the pace projects past the limit; else None."""
        if self.said:
            return None
        now = self.wall()
        if now - self.mark_wall < PACE_WINDOW_S or step <= self.mark_step:
            return None
        seconds_per_step = (now - self.mark_wall) / (step - self.mark_step)
        self.mark_wall, self.mark_step = now, step
        projected = now + (self.total - step) * seconds_per_step
        self.over = self.over + 1 if projected > self.limit else 0
        if self.over < PACE_WINDOWS:
            return None
        self.said = True
        reach = step + int(max(self.limit - now, 0.0) / seconds_per_step)
        return (f"at {1e3 * seconds_per_step:.1f} ms a step (the last {PACE_WINDOW_S:g} s) its {self.total} steps "
                f"need about {projected:.0f} s: the wall-time limit of {self.limit:g} s will stop it near step "
                f"{reach}, short of its budget: a step takes longer here than the budget was sized for "
                f"(`pipeline bench pinn` times one; $GRANULAR_PINN_WALL_GUARD_S sets another limit)")


def train(
    model: GranularPINN,
    problem: TrainingProblem,
    budget: Budget,
    *,
    seed: int = 0,
    state: dict | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    monitor: Callable[[GranularPINN], dict[str, float]] | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    snapshot_every: int = 100,
    max_failures: int = 8,
    label: str | None = None,
) -> TrainingResult:
    """Train ``model`` on ``problem`` for ``budget.iterations`` steps of the budget's
    preset for these probes (:meth:`Budget.for_probes`).

    ``state``: a state from an earlier ``checkpoint`` call to resume from.
    ``checkpoint(state)``: called every ``budget.checkpoint_every`` steps and at the end.
    ``monitor(model) -> {name: value}``: called about every ``budget.monitor_seconds``
    of wall time and at the end; its numbers go into ``history['monitor']``.
    ``stop_after``: stop (with a checkpoint) after this many steps in total, as an
    interruption would; the rest of the schedule is unchanged.
    ``label``: what the run's warnings name (its directory; the budget's name if None).
    """
    budget = budget.for_probes(problem.probe_noise, probe_heights(problem.probe_points[:, 1]))
    preset = PRESETS[budget.preset]
    total = budget.iterations
    optimizer = make_optimizer(model, preset)
    generator = torch.Generator(device="cpu").manual_seed(seed)
    n_collocation = problem.collocation.shape[0]
    batch = preset.batch_size if preset.batch_size and preset.batch_size < n_collocation else None

    if preset.walls:
        problem = problem.with_walls()
    if preset.mirror_probes:
        problem = problem.with_mirrored_probes()
    if preset.noise_weights:
        if preset.data_warmup_rows:
            raise ValueError(f"preset {preset.name}: noise_weights and data_warmup_rows do not combine (the "
                             f"interpolated rows have no noise variance to weigh by)")
        problem = problem.with_noise_weights()
    residuals_of = RESIDUAL_FUNCTIONS[budget.residuals]
    if preset.residual_scaling == "local":
        residuals_of = locally_scaled(residuals_of)
    elif preset.residual_scaling == "band":
        residuals_of = locally_scaled(residuals_of, bands=preset.residual_bands)
    elif preset.residual_scaling in ENERGY_SIZES:
        residuals_of = energy_scaled(residuals_of, preset.residual_scaling)
    elif preset.residual_scaling in PER_UNIT_SIZES:
        residuals_of = residuals_per_unit(residuals_of, preset.residual_scaling)
    elif preset.residual_scaling != "global":
        raise ValueError(f"unknown residual scaling {preset.residual_scaling!r}")
    if preset.causal_epsilon:
        residuals_of = causally_weighted(residuals_of, preset.causal_epsilon)
    if preset.residual_norm == "pseudo_huber":
        residuals_of = robustly_normed(residuals_of)
    elif preset.residual_norm != "square":
        raise ValueError(f"unknown residual norm {preset.residual_norm!r}")
    compute_terms = compiled_loss_terms(model, problem, budget.compile, residuals_of)
    polish_start = total - min(preset.polish_iterations, total)
    polish = Polish(model, problem, preset, polish_start, compute_terms, budget.compile, residuals_of)
    weighting = make_weighting(preset, model, problem, total)
    sampler = CollocationSampler(preset, model, problem, batch)
    warmup_rows = RowWarmup(problem, batch) if preset.data_warmup_rows and preset.data_warmup else None
    step, lr_factor, wall_offset = 0, 1.0, 0.0
    history = new_history()
    if state is not None:
        if "polish_optimizer" in state:
            polish.promote()  # before the weights, so that float64 ones are not rounded
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        step, lr_factor = int(state["step"]), float(state["lr_factor"])
        wall_offset = float(state["wall_s"])
        history = copy.deepcopy(state["history"])
        if "weighting" in state:
            weighting.load_state_dict(state["weighting"])
        if "sampler" in state:
            sampler.load_state_dict(state["sampler"])
        if "polish_optimizer" in state:
            polish.load_state_dict(state)

    started = time.perf_counter()

    def wall() -> float:
        return wall_offset + time.perf_counter() - started

    def full_state() -> dict:
        return {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(),
            "step": step,
            "lr_factor": lr_factor,
            "wall_s": wall(),
            "history": history,
            "seed": seed,
            "budget": budget.name,
            "preset": preset.name,
            "iterations": total,
            **polish.state_dict(),
            **({"weighting": weighting.state_dict()} if weighting.state_dict() else {}),
            **({"sampler": sampler.state_dict()} if sampler.state_dict() else {}),
        }

    def record_monitor() -> None:
        if monitor is None:
            return
        was_training = model.training
        model.eval()
        numbers = monitor(model)
        model.train(was_training)
        history["monitor"]["step"].append(step)
        history["monitor"]["wall_s"].append(wall())
        for key, number in numbers.items():
            history["monitor"].setdefault(key, []).append(float(number))

    end = total if stop_after is None else min(total, stop_after)
    snapshot = _snapshot(model, optimizer, generator, step, lr_factor)
    failures = 0
    last_monitor = time.perf_counter()
    if monitor is not None and not history["monitor"]["step"]:
        record_monitor()
        last_monitor = time.perf_counter()

    bar = lines = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total, initial=step, desc=f"train {budget.name}", unit="it", dynamic_ncols=True,
                   mininterval=1.0)
    elif progress:
        # a log file (nohup, a batch job): a plain line every 30 s instead of a bar
        lines = ProgressLines(f"train {budget.name}", total, step)
    pace = PaceWatch(budget.max_wall_s, total, step, wall)

    def after_step(terms: dict, w_data: float, learning_rate: float) -> bool:
        """Log, monitor, checkpoint; True when the wall-time guard says stop."""
        nonlocal last_monitor
        if step % budget.log_every == 0 or step == end:
            log = history["log"]
            log["step"].append(step)
            log["wall_s"].append(wall())
            log["learning_rate"].append(learning_rate)
            log["w_data"].append(w_data)
            for key in LOSS_TERMS:
                log[key].append(float(terms[key].detach()))
            for key, number in {**weighting.log_entries(), **sampler.log_entries()}.items():
                log.setdefault(key, []).append(float(number))
            if bar is not None:
                bar.set_postfix({
                    "loss": f"{log['loss'][-1]:.3e}",
                    "mass": f"{log['loss_mass'][-1]:.2e}",
                    "mom": f"{log['loss_momentum_x'][-1] + log['loss_momentum_z'][-1]:.2e}",
                    "energy": f"{log['loss_energy'][-1]:.2e}",
                    "data": f"{log['loss_data'][-1]:.2e}",
                    "w_data": f"{w_data:.3f}",
                }, refresh=False)
        if bar is not None:
            bar.update(1)
        if lines is not None:
            lines.maybe(step, history["log"], w_data)
        warning = pace.check(step)
        if warning is not None:
            # a warning, not progress: said with progress off too (a study's workers)
            message = f"train {label or budget.name}: warning: {warning}"
            if bar is not None:
                bar.write(message)
            else:
                print(message, file=sys.stderr, flush=True)
        if monitor is not None and time.perf_counter() - last_monitor >= budget.monitor_seconds:
            record_monitor()
            last_monitor = time.perf_counter()
        if checkpoint is not None and step % budget.checkpoint_every == 0 and step < end:
            checkpoint(full_state())
        if budget.max_wall_s is not None and wall() > budget.max_wall_s and step < end:
            record_event(step, step, f"wall-time limit {budget.max_wall_s:g} s reached")
            if bar is not None:
                bar.write(f"wall-time limit {budget.max_wall_s:g} s reached at step {step} of {total}")
            return True
        return False

    def record_event(at: int, restored_to: int, reason: str) -> None:
        history["events"]["step"].append(at)
        history["events"]["restored_to"].append(restored_to)
        history["events"]["learning_rate_factor"].append(lr_factor)
        history["events"]["reason"].append(reason)

    try:
        while step < end:
            if step >= polish_start:
                polish.prepare(step, generator, batch or n_collocation)
                polished = polish.step(lambda found: weighting.weigh(found, step, total))
                if polished is None:
                    model.load_state_dict(snapshot["model"])
                    record_event(step, snapshot["step"], "non-finite loss in the L-BFGS polish: polish stopped")
                    if bar is not None:
                        bar.write(f"non-finite loss in the L-BFGS polish at step {step}: restored step "
                                  f"{snapshot['step']} and stopped")
                    step = snapshot["step"]
                    polish.stop()
                    break
                terms, w_data = polished
                step += 1
                if step % snapshot_every == 0:
                    snapshot = _snapshot(model, optimizer, generator, step, lr_factor)
                if after_step(terms, w_data, 1.0):
                    break
                continue

            learning_rate = preset.learning_rate_at(step, total) * lr_factor
            for group in optimizer.param_groups:
                group["lr"] = learning_rate
            optimizer.zero_grad(set_to_none=True)
            if step < preset.data_warmup:
                w_data = 1.0
                terms = warmup_terms(model, problem if warmup_rows is None else warmup_rows.draw(generator))
            else:
                points = sampler.draw(step, generator)
                terms, w_data = weighting.weigh(compute_terms(points), step, total, points=points)
            loss = terms["loss"]
            finite = bool(torch.isfinite(loss))
            if finite:
                loss.backward()
                finite = _all_finite(p.grad for p in model.parameters())
            if not finite:
                failures += 1
                if failures > max_failures:
                    raise SolverFailure(
                        f"PINN training ({budget.name}): loss or gradient non-finite {failures} times "
                        f"in a row at step {step} even at learning-rate factor {lr_factor:g}")
                model.load_state_dict(snapshot["model"])
                optimizer.load_state_dict(snapshot["optimizer"])
                generator.set_state(snapshot["generator"])
                lr_factor = snapshot["lr_factor"] * 0.5 ** failures
                record_event(step, snapshot["step"], "non-finite loss or gradient")
                step = snapshot["step"]
                if bar is not None:
                    bar.n = step
                    bar.write(f"non-finite loss: restored step {step}, learning-rate factor {lr_factor:g}")
                continue
            optimizer.step()
            step += 1
            if failures and step > snapshot["step"] + snapshot_every:
                failures = 0
            if step % snapshot_every == 0:
                snapshot = _snapshot(model, optimizer, generator, step, lr_factor)
            if after_step(terms, w_data, learning_rate):
                break
    finally:
        if bar is not None:
            bar.close()

    if monitor is not None and (not history["monitor"]["step"] or history["monitor"]["step"][-1] != step):
        record_monitor()
    final = full_state()
    if checkpoint is not None:
        checkpoint(final)
    return TrainingResult(final, step, final["wall_s"])
