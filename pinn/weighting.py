"""Loss weights that balance the terms by the size of their gradients.

Wang, Teng & Perdikaris, "Understanding and mitigating gradient flow pathologies in
physics-informed neural networks", SIAM J. Sci. Comput. 43 (2021) A3055, section 2.5:
a term whose gradient with respect to the network weights is small is drowned by the
others and never fitted, so each term is weighted in inverse proportion to the norm
of its own gradient. The form used here, one weight per term::

    lambda_hat_i = sum_j |grad_theta L_j| / |grad_theta L_i|
    lambda_i    <- alpha lambda_i + (1 - alpha) lambda_hat_i          (alpha ~ 0.9)
    Loss         = sum_i lambda_i L_i

so that after an update every weighted term pushes the weights equally hard
(|lambda_hat_i grad L_i| = sum_j |grad L_j| for every i). The weights are numbers, not
tensors of the graph: no gradient flows through them. They are re-estimated every
``every`` steps (each term's gradient costs one backward pass), and the
first estimate replaces the starting weights outright instead of being averaged with
them, because a short run cannot spend ten updates forgetting an arbitrary start.
"""

from __future__ import annotations

import math

import torch

from pinn.losses import DATA_TERMS, PHYSICS_TERMS, loss_terms, noise_floor_spreads, noise_floors, weighted_total


class GradientNormBalance:
    """Per-term weights by gradient norms (module docstring) over the loss terms ``names``."""

    def __init__(self, names: tuple[str, ...], every: int = 250, alpha: float = 0.9):
        if every < 1:
            raise ValueError(f"gradient-norm balance: update interval must be >= 1 step, got {every}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"gradient-norm balance: moving-average factor must be in [0, 1), got {alpha}")
        self.names, self.every, self.alpha = tuple(names), int(every), float(alpha)
        self.weights: dict[str, float] | None = None

    @staticmethod
    def gradient_norms(terms: dict[str, torch.Tensor], names, parameters) -> dict[str, float]:
        """|grad_theta L_i| (Euclidean norm over every parameter) of each named term."""
        parameters = [p for p in parameters if p.requires_grad]
        norms = {}
        for name in names:
            grads = torch.autograd.grad(terms[name], parameters, retain_graph=True, allow_unused=True)
            squared = sum(float((g.detach().double() ** 2).sum()) for g in grads if g is not None)
            norms[name] = math.sqrt(squared)
        return norms

    @staticmethod
    def balanced_weights(norms: dict[str, float]) -> dict[str, float]:
        """lambda_hat_i = sum_j |g_j| / |g_i|; a term with a zero or non-finite gradient
        norm gets None (it keeps its previous weight)."""
        total = sum(n for n in norms.values() if math.isfinite(n))
        return {name: (total / n if n > 0.0 and math.isfinite(n) else None) for name, n in norms.items()}

    def update(self, terms: dict[str, torch.Tensor], parameters) -> dict[str, float]:
        """Re-estimate the weights from the gradients of ``terms``; returns them."""
        fresh = self.balanced_weights(self.gradient_norms(terms, self.names, parameters))
        if self.weights is None:
            self.weights = {name: (value if value is not None else 1.0) for name, value in fresh.items()}
        else:
            self.weights = {name: (self.alpha * old + (1.0 - self.alpha) * fresh[name]
                                   if fresh[name] is not None else old)
                            for name, old in self.weights.items()}
        return dict(self.weights)

    def due(self, step: int, start: int) -> bool:
        """True at the first balanced step and every ``every`` steps after it."""
        return self.weights is None or (step - start) % self.every == 0

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """sum_i lambda_i L_i with the current weights (constants)."""
        return sum(self.weights[name] * terms[name] for name in self.names)

    def data_share(self) -> float:
        """Share of the data terms in the sum of the weights (the analogue of w_data)."""
        data = sum(w for name, w in self.weights.items() if name.startswith("loss_data"))
        return data / sum(self.weights.values())

    def state_dict(self) -> dict:
        return {"weights": dict(self.weights) if self.weights is not None else {}}

    def load_state_dict(self, state: dict) -> None:
        weights = state.get("weights") or {}
        self.weights = {name: float(weights[name]) for name in self.names} if weights else None


class DiscrepancyControl:
    """Per-term data weights that keep each data term from fitting the probes closer than
    their own noise allows: Morozov's discrepancy principle (Morozov, "On the solution of
    functional equations by the method of regularization", Soviet Math. Dokl. 7 (1966)
    414), the classical rule for the weight of a noisy misfit against a regulariser,
    here against the physics.

    At the true field a data term reads, in expectation, its noise ``floors[name]`` (the
    misfit that the probes' stated noise alone gives, :func:`pinn.losses.noise_floors`). A term
    below its floor is fitting noise, so its factor falls; it never rises above 1, the
    recipe's own weight, so noise-free or well-fitted terms keep the recipe. Every
    ``every`` steps each factor is multiplied by (L / floor)^``power`` from a moving
    average of the term (factor ``alpha``), held in [``smallest``, 1]. ``power`` 0.5
    corrects half the logarithmic gap per update, so that the misfit, which answers the
    weight with a lag of many steps, is approached rather than overshot. The factors are
    numbers, not tensors of the graph.

    ``bands[name]`` b (relative, default 0) widens the floor to [floor (1 - b), floor
    (1 + b)]: a misfit inside it holds the factor, one outside is moved towards the
    nearer edge. The floor is itself a mean over noisy probes, with a relative scatter
    (:func:`pinn.losses.noise_floor_spreads`) within which a misfit below the floor is
    no evidence of fitting noise; b = 0 is the plain rule, step for step."""

    def __init__(self, floors: dict[str, float], every: int = 250, alpha: float = 0.9, power: float = 0.5,
                 smallest: float = 1e-3, bands: dict[str, float] | None = None):
        if every < 1:
            raise ValueError(f"discrepancy control: update interval must be >= 1 step, got {every}")
        bad = {name: value for name, value in floors.items() if not (math.isfinite(value) and value >= 0.0)}
        if bad:
            raise ValueError(f"discrepancy control: noise floors must be finite and >= 0, got {bad}")
        bands = dict(bands or {})
        bad = {name: value for name, value in bands.items()
               if name not in floors or not (math.isfinite(value) and value >= 0.0)}
        if bad:
            raise ValueError(f"discrepancy control: bands must be finite, >= 0 and name a floor, got {bad}")
        self.floors = dict(floors)
        self.bands = {name: float(bands.get(name, 0.0)) for name in floors}
        self.every, self.alpha, self.power, self.smallest = int(every), float(alpha), float(power), float(smallest)
        self.factors = {name: 1.0 for name in floors}
        self.average: dict[str, float] = {}
        self.seen = 0

    def observe(self, terms: dict[str, torch.Tensor]) -> None:
        """Fold one step's data terms into the moving average; every ``every`` observed
        steps, update the factors of the terms with a positive floor."""
        for name in self.floors:
            value = float(terms[name].detach())
            if math.isfinite(value):
                old = self.average.get(name)
                self.average[name] = value if old is None else self.alpha * old + (1.0 - self.alpha) * value
        self.seen += 1
        if self.seen % self.every:
            return
        for name, floor in self.floors.items():
            misfit = self.average.get(name)
            if floor > 0.0 and misfit is not None and misfit > 0.0:
                low, high = floor * (1.0 - self.bands[name]), floor * (1.0 + self.bands[name])
                if misfit < low:
                    factor = self.factors[name] * (misfit / low) ** self.power
                elif misfit > high:
                    factor = self.factors[name] * (misfit / high) ** self.power
                else:
                    continue
                self.factors[name] = min(1.0, max(self.smallest, factor))

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """sum_i factor_i L_i over the data terms."""
        return sum(self.factors[name] * terms[name] for name in self.floors)

    def state_dict(self) -> dict:
        return {"factors": dict(self.factors), "average": dict(self.average), "seen": self.seen}

    def load_state_dict(self, state: dict) -> None:
        self.factors.update({name: float(value) for name, value in state.get("factors", {}).items()})
        self.average = {name: float(value) for name, value in state.get("average", {}).items()}
        self.seen = int(state.get("seen", 0))


# -- the weightings a preset names (``loss_balance``), each with ``weigh``, ``log_entries``
# -- and a state for checkpoints
class SigmoidWeighting:
    """The paper's weights: ``loss`` = (1 - w_data) sum(L_phys) + w_data L_data with
    w_data from :class:`pinn.recipes.DynamicWeight` (eq. 31)."""

    def __init__(self, schedule):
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
    lambda_i from :class:`GradientNormBalance`, re-estimated at the first Adam step of the
    physics and every ``every`` steps after it, from the step's own collocation
    ``points`` (the L-BFGS finish passes none and keeps them). The single terms'
    gradients come from an eager evaluation (a compiled backward with donated buffers
    refuses ``retain_graph``). Recorded as ``lambda_<term>`` in the history's log, and
    as w_data the data terms' share of the weights."""

    def __init__(self, balance: GradientNormBalance, model, problem, start: int):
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
    :class:`DiscrepancyControl`: ``loss`` = (1 - w_data) sum(L_phys) + w_data sum_i
    factor_i L_data_i. The factors follow the Adam steps' data terms (the L-BFGS finish
    passes no points and keeps them, so that its objective stays fixed). Recorded as
    ``discrepancy_<field>`` in the history's log."""

    def __init__(self, schedule, control: DiscrepancyControl):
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


def make_weighting(preset, model, problem, total: int):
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
