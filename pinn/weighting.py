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
    misfit that the probes' stated noise alone gives, :func:`pinn.training.noise_floors`). A term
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
    (:func:`pinn.training.noise_floor_spreads`) within which a misfit below the floor is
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
