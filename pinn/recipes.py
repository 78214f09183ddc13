"""Training recipes as data: presets (how to optimise) and budgets (how long).

A :class:`Preset` is an optimisation recipe: learning-rate schedule, collocation
minibatch, the data warm-up, the L-BFGS finish and the methods it switches on. A
:class:`Budget` is a preset run for a number of iterations. The budgets' recipes and
how each was chosen (by held-out probes, never by the full reference) are in
docs/methods.md; the measurements themselves in results/studies/ablation_pipe.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class DynamicWeight:
    """The paper's sigmoid schedule of the data weight (eq. 31, Li et al. 2022)::

        w_data(k) = w_min + (w_max - w_min) / (1 + exp(beta (k/K - c))),   w_phy = 1 - w_data

    with k the iteration and K the run's total."""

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
    every step, the paper's full batch). ``data_warmup``: the first iterations fit the
    probes alone, with the temperature misfit taken as (ln Th - ln Th')^2, so that the
    physics starts from fields that already pass through the data (the paper's
    lambda_Th term leaves the hot wall probes' gradient vanishing; docs/methods.md#fast).
    ``polish_iterations``: the last iterations are an L-BFGS finish
    (:mod:`pinn.finish`) with ``polish_history`` pairs, in ``polish_dtype`` (None: the
    training's), on a collocation draw renewed every ``polish_resample`` iterations (0:
    one draw); ``polish_method`` "lbfgs", or "gauss_newton" for Levenberg-Marquardt steps
    on the loss's residual vector (:mod:`pinn.gauss_newton`; not in a recipe yet).

    Methods, each off by default:

    * ``optimizer``: "adam" (paper) or "soap" (Vyas et al. 2024, ``pytorch_optimizer.SOAP``,
      preconditioner recomputed every ``soap_precondition_every`` steps).
    * ``loss_balance``: "sigmoid" (paper eq. 31, ``weight``) or "gradient_norm"
      (:mod:`pinn.weighting`, every ``balance_every`` steps, moving average ``balance_alpha``).
    * ``residual_scaling``: "global" (paper) or "temperature", the energy residual over
      the network's own theta_s (:func:`pinn.losses.energy_scaled`).
    * ``data_discrepancy``: for probes that state their noise, each data term's weight
      lowered while it fits closer than the noise allows, checked every
      ``discrepancy_every`` steps, within ``discrepancy_band`` standard errors
      (:class:`pinn.weighting.DiscrepancyControl`).
    * ``walls``: the scene's wall conditions as residuals (:func:`pinn.residuals.wall_residuals`).
    * ``mirror``: exact symmetry about x = 0, ``mirror_form`` "average" or "even"
      (:class:`pinn.network.GranularPINN`).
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
    loss_balance: str = "sigmoid"
    balance_every: int = 250
    balance_alpha: float = 0.9
    mirror: bool = False
    mirror_form: str = "average"
    polish_dtype: str | None = None
    polish_resample: int = 0
    polish_method: str = "lbfgs"
    optimizer: str = "adam"
    soap_precondition_every: int = 10
    residual_scaling: str = "global"
    walls: bool = False
    data_discrepancy: bool = False
    discrepancy_every: int = 250
    discrepancy_band: float = 0.0

    def learning_rate_at(self, step: int, total: int) -> float:
        if self.warmup and step < self.warmup:
            return self.learning_rate * (step + 1) / self.warmup
        if self.schedule == "constant":
            return self.learning_rate
        if self.schedule == "exponential":
            progress = min(step / max(total, 1), 1.0)
            return self.learning_rate * (self.final_learning_rate / self.learning_rate) ** progress
        raise ValueError(f"unknown learning-rate schedule {self.schedule!r}")


#: Preset fields added after runs were first recorded: :meth:`Budget.settings` records
#: them only when they differ from their defaults, so that older runs keep their keys.
RECORDED_WHEN_SET = ("optimizer", "soap_precondition_every", "residual_scaling", "data_discrepancy",
                     "discrepancy_every", "discrepancy_band", "mirror_form", "walls", "polish_method")
#: Entries every run's record has carried since the first runs and that no longer vary:
#: the network's softplus temperature output (the log form was measured and deleted,
#: docs/methods.md#logtheta). Recorded so that the committed runs keep their keys.
FIXED_PRESET_RECORD = {"temperature_output": "softplus"}

PRESETS = {
    # The paper: Adam at 1e-4, constant, every collocation point every step.
    "paper": Preset("paper", 1e-4),
    # The ablation's base (docs/methods.md#fast): a data warm-up, then Adam from 3e-3
    # decaying to 3e-5 on minibatches of 2048 cell centres.
    "fast": Preset("fast", 3e-3, schedule="exponential", final_learning_rate=3e-5,
                   batch_size=2048, warmup=100, data_warmup=5000),
}

#: The methods a user may switch on over ``fast`` (``--budget default+<method>``), each
#: measured alone and in the recipes (docs/methods.md has every verdict, including the
#: methods measured and deleted).
METHOD_VARIANTS = {
    "gradnorm": {"loss_balance": "gradient_norm"},
    "mirror": {"mirror": True},
    "lbfgs64": {"polish_iterations": 1000, "polish_dtype": "float64", "polish_resample": 250},
    "soap": {"optimizer": "soap"},
    "thetares": {"residual_scaling": "temperature"},
    "walls": {"walls": True},
    "discrepancy2se": {"data_discrepancy": True, "discrepancy_band": 2.0},
}


def variant_preset(base: str, methods: tuple[str, ...], extra: dict | None = None) -> Preset:
    """The preset ``base`` with the :data:`METHOD_VARIANTS` named in ``methods`` switched
    on (and the field values of ``extra``, for names no variant has), named
    ``base+m1+m2``."""
    changes = {}
    for method in methods:
        if method not in METHOD_VARIANTS and not (extra and method in extra):
            raise ValueError(f"unknown PINN method {method!r} (known: {', '.join(METHOD_VARIANTS)})")
        changes.update(METHOD_VARIANTS.get(method) or extra[method])
    return dataclasses.replace(PRESETS[base], name="+".join((base, *methods)), **changes)


PRESETS.update({f"fast+{method}": variant_preset("fast", (method,)) for method in METHOD_VARIANTS})
#: The ``default`` and ``long`` budgets' recipe (docs/methods.md#recipes): the float64
#: L-BFGS finish after SOAP, the energy residual per unit of temperature.
RECIPE = "fast+lbfgs64+soap+thetares"
#: Their recipe for probes that state their noise: the banded discrepancy rule instead
#: of thetares (docs/methods.md#discrepancy2se).
NOISY_RECIPE = "fast+lbfgs64+soap+discrepancy2se"
#: Their recipe for noise-free probes at fewer than SPARSE_HEIGHTS heights: thetares
#: hurt from four heights (docs/methods.md#thetares).
SPARSE_RECIPE = "fast+lbfgs64+soap"
#: Probe layouts at fewer distinct heights than this train with ``sparse_preset``.
SPARSE_HEIGHTS = 6
for _recipe in (RECIPE, NOISY_RECIPE, SPARSE_RECIPE):
    PRESETS[_recipe] = variant_preset("fast", tuple(_recipe.split("+")[1:]))


@dataclass(frozen=True)
class Budget:
    """A preset run for ``iterations`` steps; ``checkpoint_every`` steps between
    checkpoints, ``monitor_seconds`` of wall time between accuracy records; ``compile``:
    the loss through ``torch.compile``; ``residuals``: the residual engine
    (:data:`ENGINES`); ``noisy_preset``: the preset for probes that state their noise,
    ``sparse_preset`` for noise-free probes at fewer than :data:`SPARSE_HEIGHTS`
    distinct heights (None: ``preset`` for every probe set). A budget is its steps: it
    trains every one of them on any machine; a time cap is the user's explicit choice
    (``--max-minutes``), recorded apart from the budget."""

    name: str
    preset: str
    iterations: int
    checkpoint_every: int = 500
    monitor_seconds: float = 30.0
    log_every: int = 25
    compile: bool = False
    residuals: str = "jets"
    noisy_preset: str | None = None
    sparse_preset: str | None = None

    def for_probes(self, probe_noise: float, heights: int | None = None) -> "Budget":
        """The budget as it trains probes of relative noise ``probe_noise`` whose layout
        has ``heights`` distinct heights (None: not counted), with the preset that fits
        them and neither alternative left."""
        preset = self.preset
        if probe_noise > 0.0 and self.noisy_preset:
            preset = self.noisy_preset
        elif probe_noise == 0.0 and heights is not None and heights < SPARSE_HEIGHTS and self.sparse_preset:
            preset = self.sparse_preset
        return dataclasses.replace(self, preset=preset, noisy_preset=None, sparse_preset=None)

    def settings(self) -> dict:
        """Everything that determines the result, for provenance and up-to-date checks.
        The preset's fields of :data:`RECORDED_WHEN_SET` appear only when they differ from
        their defaults; the budget's ``residuals`` only when not the jets, and its
        ``noisy_preset`` and ``sparse_preset`` only when set, so that older runs keep
        their keys."""
        defaults = {f.name: f.default for f in dataclasses.fields(Preset)}
        preset = asdict(PRESETS[self.preset])
        for name in RECORDED_WHEN_SET:
            if preset[name] == defaults[name]:
                del preset[name]
        preset.update(FIXED_PRESET_RECORD)
        budget = asdict(self)
        if budget["residuals"] == "jets":
            del budget["residuals"]
        for name in ("noisy_preset", "sparse_preset"):
            if budget[name] is None:
                del budget[name]
        budget.update(FIXED_BUDGET_RECORD.get(self.name.split("@")[0].split("+")[0], {}))
        return {"budget": budget, "preset": preset}


#: The wall-time guards the budgets carried until a budget became its steps alone
#: (issue 55). They stop nothing now; recorded so that the committed runs, which
#: trained every step with the guard lifted, keep their keys until they are remade.
FIXED_BUDGET_RECORD = {"quick": {"max_wall_s": 240.0}, "default": {"max_wall_s": 1020.0},
                       "long": {"max_wall_s": 2400.0}, "paper": {"max_wall_s": None}}

BUDGETS = {
    # A first look: the data warm-up and about a minute of physics.
    "quick": Budget("quick", "fast", iterations=7000, checkpoint_every=500, monitor_seconds=15.0, compile=True),
    # What `pipeline run all` uses; its length was chosen on six held-out splits
    # (docs/methods.md#budget-length).
    "default": Budget("default", RECIPE, iterations=24000, checkpoint_every=1000, monitor_seconds=30.0,
                      compile=True, noisy_preset=NOISY_RECIPE, sparse_preset=SPARSE_RECIPE),
    "paper": Budget("paper", "paper", iterations=100000, checkpoint_every=1000, monitor_seconds=120.0,
                    compile=True),
    # Twice the default's steps: one more accurate run, and the cost study's point for
    # what more training buys.
    "long": Budget("long", RECIPE, iterations=48000, checkpoint_every=1000, monitor_seconds=60.0,
                   compile=True, noisy_preset=NOISY_RECIPE, sparse_preset=SPARSE_RECIPE),
}
# `pipeline run train --budget default+<method>`: the default budget with one method on
# (over ``fast``, whatever the probes' noise and layout)
BUDGETS.update({f"default+{method}": dataclasses.replace(BUDGETS["default"], name=f"default+{method}",
                                                         preset=f"fast+{method}", noisy_preset=None,
                                                         sparse_preset=None)
                for method in METHOD_VARIANTS})

#: The ways a budget can evaluate the physics residuals (``pipeline study cost``):
#: nested reverse-mode autograd (the reference implementation, eager), forward Taylor
#: jets eagerly, and the jets through torch.compile (what the budgets above use).
ENGINES = {
    "autograd": {"residuals": "autograd", "compile": False},
    "jets": {"residuals": "jets", "compile": False},
    "jets-compiled": {"residuals": "jets", "compile": True},
}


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
