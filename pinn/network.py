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

One option, off by default (the paper's network, bit for bit):

* ``mirror=True``: exact symmetry about the channel axis x = 0. The network ``N`` is
  evaluated at (x, z) and (-x, z) and the pre-activations combined as
  ``a_0 = (N_0(x) - N_0(-x)) / 2`` (u_x odd) and ``a_k = (N_k(x) + N_k(-x)) / 2``
  (u_z, eps_s, theta_s even), before the point-wise output maps. That costs two network
  passes a point. ``mirror_form="even"`` gets the same symmetry from one pass: the
  network sees the folded input ``(2 s_x^2 - 1, s_z)`` instead of ``(s_x, s_z)``, so
  every output is even in x, and ``a_0 = s_x N_0`` is odd. These are all the smooth
  symmetric fields (a smooth even function of x is a smooth function of x^2, Whitney
  1943, and an odd one is x times one), and the fold is smooth at the axis, where
  |x| would put a kink in every derivative. The folded input spans [-1, 1] like the
  others, and is stretched twofold at the walls (d/ds_x = 4 s_x), where the fields'
  layers are, and flat at the axis (d/ds_x = 0), which the network so sees coarsest.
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
#: How ``mirror`` makes the network symmetric: the average of two passes, or one pass
#: of the folded input (module docstring).
MIRROR_FORMS = ("average", "even")
#: Parity of the four outputs under x -> -x: u_x odd, u_z, eps_s, theta_s even.
MIRROR_PARITY = (-1.0, 1.0, 1.0, 1.0)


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
        mirror: bool = False,
        mirror_form: str = "average",
    ):
        super().__init__()
        self.eps_max = float(eps_max)
        self.mirror = bool(mirror)
        if mirror_form not in MIRROR_FORMS:
            raise ValueError(f"mirror form {mirror_form!r}: expected one of {MIRROR_FORMS}")
        self.mirror_form = mirror_form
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
        """Output-layer pre-activations ``a`` at ``points`` ((N, 2) in m, or a coordinate jet);
        with ``mirror``, the symmetrised combination or the folded pass of the module
        docstring."""
        if isinstance(points, jets.Jet):
            hidden = points
        else:
            hidden = points * self.input_scale + self.input_offset
        if not self.mirror:
            return self._network(hidden)
        if self.mirror_form == "even":
            return self._folded(hidden)
        return self._symmetrised(hidden)

    def _folded(self, scaled):
        """One network pass over the folded inputs (2 s_x^2 - 1, s_z), with u_x's
        pre-activation s_x N_0 (jets: the fold and the product carry their own
        derivatives)."""
        s_x, s_z = scaled[..., 0:1], scaled[..., 1:2]
        a = self._network(jets.concatenate([2.0 * (s_x * s_x) - 1.0, s_z]))
        return jets.concatenate([s_x * a[..., 0:1], a[..., 1:]])

    def _symmetrised(self, scaled):
        """One network pass over the scaled inputs and their mirror images (s_x -> -s_x,
        and in a jet ds_x/dx -> -ds_x/dx), split and combined with :data:`MIRROR_PARITY`."""
        flip = torch.tensor([-1.0, 1.0], dtype=jets.value(scaled).dtype, device=jets.value(scaled).device)
        count = jets.value(scaled).shape[0]
        if isinstance(scaled, jets.Jet):
            both = jets.Jet(tuple(torch.cat([part, part * flip]) for part in scaled.parts))
        else:
            both = torch.cat([scaled, scaled * flip])
        a = self._network(both)
        parity = torch.tensor(MIRROR_PARITY, dtype=flip.dtype, device=flip.device)
        return (a[:count] + a[count:] * parity) * 0.5

    def _network(self, hidden):
        """The MLP on scaled inputs (tensor or jet)."""
        for layer in self.layers[:-1]:
            hidden = jets.tanh(jets.linear(hidden, layer.weight, layer.bias))
        return jets.linear(hidden, self.layers[-1].weight, self.layers[-1].bias)

    def activate(self, a) -> Fields:
        """Output activations of SPEC section 4 on pre-activations ``a`` (..., 4)."""
        eps_s = self.eps_max * jets.sigmoid(bounded_fraction_preactivation(a[..., 2]))
        theta_s = jets.softplus(temperature_preactivation_floor(a[..., 3]))
        return Fields(a[..., 0], a[..., 1], eps_s, theta_s)

    def forward(self, points: torch.Tensor) -> Fields:
        """Values of the four fields at ``points`` (N, 2), metres."""
        return self.activate(self.preactivations(points))

    def forward_jets(self, points: torch.Tensor, order: int = 2) -> Fields:
        """Jets of ``order`` (value and derivatives in physical x, z: first and second, or
        first only) at ``points``."""
        coordinates = jets.coordinate_jets(points, self.input_scale.to(points.dtype),
                                           self.input_offset.to(points.dtype), order)
        return self.activate(self.preactivations(coordinates))
