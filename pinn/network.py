"""The PINN of paper section 3 as SPEC section 4 fixes it.

Architecture (paper eqs. 15-17): inputs ``(x, z)``; 5 hidden layers of 60 tanh units;
four outputs

    u_x = a_0,   u_z = a_1                          (m s-1, linear)
    eps_s = eps_max * sigmoid(a_2)                   (1)
    theta_s = softplus(a_3) = ln(1 + exp(a_3))       (m2 s-2)

Xavier (Glorot) normal weights, zero biases except -0.1 on the eps_s output
(eps_max * sigmoid(-0.1) ~ 0.30, the paper's prior at the middle of the range).

Input scaling (this module is the one place it happens): the network sees

    s_x = x / (W / 2)          in [-1, 1] across the channel,
    s_z = 2 z / H - 1          in [-1, 1] along it,

with W and H the scene's width and height. The outputs are in SI units, unscaled, as
the paper has them. Derivatives are taken with respect to the physical (x, z) (the
jets of :func:`pinn.jets.coordinate_jets` carry the factors 2/W and 2/H), so the
residuals see SI units throughout.

Output guards (:func:`bounded_fraction_preactivation`, :func:`temperature_preactivation_floor`):
the pre-activations are clamped so that ``0 < eps_s < eps_max`` and ``theta_s > 0``
hold in float32 and float64 for any input, and the closures' derivatives stay finite.
Inside the clamp range (|a_2| <= 15, a_3 >= -30) the functions are exactly the paper's.

The same :meth:`GranularPINN.forward` serves plain tensors (values only) and
:class:`pinn.jets.Jet` inputs (values and derivatives up to second order).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from cfd.scene import Scene
from pinn import jets

HIDDEN_LAYERS = 5
HIDDEN_WIDTH = 60
#: Output bias of the eps_s pre-activation (SPEC section 4).
FRACTION_OUTPUT_BIAS = -0.1
#: |a| beyond which sigmoid(a) rounds to 1 in float32 (it does from about 16.6).
FRACTION_PREACTIVATION_LIMIT = 15.0
#: softplus(-30) ~ 9.4e-14 m2 s-2: positive, and theta^-1/2 stays far from overflow.
TEMPERATURE_PREACTIVATION_FLOOR = -30.0


class Fields(NamedTuple):
    """The four unknowns at a batch of points: tensors or jets."""

    u_x: object
    u_z: object
    eps_s: object
    theta_s: object


def bounded_fraction_preactivation(a):
    """Clamp the eps_s pre-activation to [-15, 15], because beyond it sigmoid rounds to
    exactly 0 or 1 in float32, and eps_s = 0 or eps_max would make g0 and the closures'
    derivatives singular. The clamp's gradient is zero, never NaN."""
    return jets.clip(a, -FRACTION_PREACTIVATION_LIMIT, FRACTION_PREACTIVATION_LIMIT)


def temperature_preactivation_floor(a):
    """Clamp the theta_s pre-activation from below at -30, because softplus underflows to
    exactly 0 below about -88 in float32 and theta_s^(-1/2) in the closures' derivatives
    would then be infinite."""
    return jets.clip(a, TEMPERATURE_PREACTIVATION_FLOOR, None)


class GranularPINN(nn.Module):
    """MLP (x, z) -> (u_x, u_z, eps_s, theta_s) of SPEC section 4; see the module docstring."""

    def __init__(
        self,
        width: float,
        height: float,
        eps_max: float = 0.63,
        hidden_layers: int = HIDDEN_LAYERS,
        hidden_width: int = HIDDEN_WIDTH,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.eps_max = float(eps_max)
        self.register_buffer("input_scale", torch.tensor([2.0 / width, 2.0 / height]))
        self.register_buffer("input_offset", torch.tensor([0.0, -1.0]))
        sizes = [2] + [hidden_width] * hidden_layers + [4]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.reset_parameters(generator)

    @classmethod
    def for_scene(cls, scene: Scene, generator: torch.Generator | None = None, **kwargs) -> "GranularPINN":
        return cls(scene.geometry.width, scene.geometry.height, scene.material.eps_max,
                   generator=generator, **kwargs)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Xavier-normal weights, zero biases, -0.1 on the eps_s output bias."""
        with torch.no_grad():
            for layer in self.layers:
                fan_in, fan_out = layer.in_features, layer.out_features
                std = (2.0 / (fan_in + fan_out)) ** 0.5
                layer.weight.copy_(torch.randn(layer.weight.shape, generator=generator) * std)
                layer.bias.zero_()
            self.layers[-1].bias[2] = FRACTION_OUTPUT_BIAS

    def preactivations(self, points):
        """Output-layer pre-activations ``a`` at ``points`` ((N, 2) in m, or a coordinate jet)."""
        if isinstance(points, jets.Jet):
            hidden = points
        else:
            hidden = points * self.input_scale + self.input_offset
        for layer in self.layers[:-1]:
            hidden = jets.tanh(jets.linear(hidden, layer.weight, layer.bias))
        last = self.layers[-1]
        return jets.linear(hidden, last.weight, last.bias)

    def activate(self, a) -> Fields:
        """Output activations of SPEC section 4 on pre-activations ``a`` (..., 4)."""
        eps_s = self.eps_max * jets.sigmoid(bounded_fraction_preactivation(a[..., 2]))
        theta_s = jets.softplus(temperature_preactivation_floor(a[..., 3]))
        return Fields(a[..., 0], a[..., 1], eps_s, theta_s)

    def forward(self, points: torch.Tensor) -> Fields:
        """Values of the four fields at ``points`` (N, 2), metres."""
        return self.activate(self.preactivations(points))

    def forward_jets(self, points: torch.Tensor) -> Fields:
        """Order-2 jets (value, first and second derivatives in physical x, z) at ``points``."""
        coordinates = jets.coordinate_jets(points, self.input_scale.to(points.dtype),
                                           self.input_offset.to(points.dtype))
        return self.activate(self.preactivations(coordinates))
