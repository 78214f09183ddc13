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
