"""Truncated Taylor arithmetic in two variables: forward-mode first and second derivatives.

A :class:`Jet` carries a field ``f(x, z)`` at a batch of points together with its
derivatives, ``K`` tensors of one batch shape:

    order 2 (K = 6):  (f, f_x, f_z, f_xx, f_xz, f_zz)
    order 1 (K = 3):  (f, f_x, f_z)

Every operation applies the chain or product rule truncated at the jet's order, so a
function written in plain arithmetic (``+ - * / **``, ``clip``) -- the KTGF closures of
:mod:`cfd.closures` among them -- evaluated on jets returns its value *and* its exact
derivatives without any differentiation by hand and without nested reverse-mode
autograd. This is forward-mode automatic differentiation (Griewank & Walther,
"Evaluating Derivatives", 2nd ed., SIAM 2008, ch. 13, Taylor propagation), here in two
variables to second order:

    (a b)_x    = a_x b + a b_x
    (a b)_xz   = a_xz b + a_x b_z + a_z b_x + a b_xz
    (g o a)_x  = g'(a) a_x
    (g o a)_xz = g'(a) a_xz + g''(a) a_x a_z

An operand that is not a :class:`Jet` (a Python number or a tensor) is a constant in
(x, z). Mixing orders truncates to the lower one. :attr:`Jet.dx` and :attr:`Jet.dz`
lower the order by one: the x-derivative of an order-2 jet is an order-1 jet of
``f_x``, and the derivative of an order-1 jet is a plain tensor, so equations that
differentiate a flux (``d(mu u_x,x)/dx``) read as written.

A linear layer multiplies every component by the weight matrix; the bias enters the
value only. Everything here is ordinary torch, so reverse-mode
autograd (for the training gradient with respect to the network weights) and
``torch.compile`` both pass through it.

:func:`linear`, :func:`tanh`, :func:`sigmoid`, :func:`softplus`, :func:`exp` and
:func:`clip` also accept plain tensors, so one network definition serves value-only and jet evaluation.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

#: Number of components of a jet of each order.
COMPONENTS = {1: 3, 2: 6}
_ORDER_OF = {k: order for order, k in COMPONENTS.items()}


class Jet:
    """A field and its derivatives in (x, z) up to ``order`` (1 or 2).

    ``parts`` is a tuple of 3 or 6 tensors of one batch shape, in the layout of the
    module docstring. (Separate tensors rather than one stacked array, because
    reverse-mode autograd through slices of a stacked array allocates a full-size zero
    gradient per slice, and that dominated the training step.)
    """

    __slots__ = ("parts",)
    # Make numpy and torch defer to Jet's reflected operators (``2.0 * jet``, ``tensor * jet``).
    __array_priority__ = 1000

    def __init__(self, parts):
        parts = tuple(parts.unbind(0)) if isinstance(parts, torch.Tensor) else tuple(parts)
        if len(parts) not in (3, 6):
            raise ValueError(f"a jet has 3 (order 1) or 6 (order 2) components, got {len(parts)}")
        self.parts = parts

    # -- construction and inspection -------------------------------------------------
    @classmethod
    def constant(cls, value: torch.Tensor, order: int = 2) -> "Jet":
        """A jet with zero derivatives."""
        zeros = torch.zeros_like(value)
        return cls((value,) + (zeros,) * (COMPONENTS[order] - 1))

    @property
    def data(self) -> torch.Tensor:
        """The components stacked on a new leading axis, shape (K, *batch)."""
        return torch.stack(self.parts)

    @property
    def order(self) -> int:
        return _ORDER_OF[len(self.parts)]

    @property
    def value(self) -> torch.Tensor:
        return self.parts[0]

    @property
    def shape(self) -> torch.Size:
        """Shape of the batch (the value's shape)."""
        return self.parts[0].shape

    @property
    def dtype(self) -> torch.dtype:
        return self.parts[0].dtype

    def truncate(self, order: int) -> "Jet":
        """Drop derivatives above ``order``."""
        if order >= self.order:
            return self
        return Jet(self.parts[: COMPONENTS[order]])

    @property
    def dx(self):
        """d/dx, one order lower: the order-1 jet ``(f_x, f_xx, f_xz)`` or the tensor ``f_x``."""
        p = self.parts
        if len(p) == 6:
            return Jet((p[1], p[3], p[4]))
        return p[1]

    @property
    def dz(self):
        """d/dz, one order lower: the order-1 jet ``(f_z, f_xz, f_zz)`` or the tensor ``f_z``."""
        p = self.parts
        if len(p) == 6:
            return Jet((p[2], p[4], p[5]))
        return p[2]

    def __getitem__(self, index) -> "Jet":
        """Index the batch, not the components."""
        return Jet(tuple(part[index] for part in self.parts))

    def __repr__(self) -> str:
        return f"Jet(order={self.order}, shape={tuple(self.shape)}, dtype={self.dtype})"

    # -- the chain rule --------------------------------------------------------------
    def apply(self, f: torch.Tensor, f1: torch.Tensor, f2: torch.Tensor | None) -> "Jet":
        """``g(self)`` from ``g``, ``g'`` and ``g''`` evaluated at the value
        (``f2`` may be None for an order-1 jet)."""
        p = self.parts
        if len(p) == 3:
            return Jet((f, f1 * p[1], f1 * p[2]))
        _, a_x, a_z, a_xx, a_xz, a_zz = p
        f2_x = f2 * a_x
        return Jet((
            f,
            f1 * a_x,
            f1 * a_z,
            f1 * a_xx + f2_x * a_x,
            f1 * a_xz + f2_x * a_z,
            f1 * a_zz + f2 * a_z * a_z,
        ))

    # -- arithmetic ------------------------------------------------------------------
    def _aligned(self, other: "Jet") -> tuple[tuple, tuple]:
        n = min(len(self.parts), len(other.parts))
        return self.parts[:n], other.parts[:n]

    def __add__(self, other) -> "Jet":
        if isinstance(other, Jet):
            a, b = self._aligned(other)
            return Jet(tuple(x + y for x, y in zip(a, b)))
        return Jet((self.parts[0] + other,) + self.parts[1:])

    __radd__ = __add__

    def __neg__(self) -> "Jet":
        return Jet(tuple(-part for part in self.parts))

    def __sub__(self, other) -> "Jet":
        if isinstance(other, Jet):
            a, b = self._aligned(other)
            return Jet(tuple(x - y for x, y in zip(a, b)))
        return Jet((self.parts[0] - other,) + self.parts[1:])

    def __rsub__(self, other) -> "Jet":
        return Jet((other - self.parts[0],) + tuple(-part for part in self.parts[1:]))

    def __mul__(self, other) -> "Jet":
        if not isinstance(other, Jet):
            return Jet(tuple(part * other for part in self.parts))
        a, b = self._aligned(other)
        value = a[0] * b[0]
        d_x = a[1] * b[0] + a[0] * b[1]
        d_z = a[2] * b[0] + a[0] * b[2]
        if len(a) == 3:
            return Jet((value, d_x, d_z))
        # a_ij b + a_i b_j + a_j b_i + a b_ij for ij = xx, xz, zz
        d_xx = a[3] * b[0] + a[0] * b[3] + 2.0 * a[1] * b[1]
        d_xz = a[4] * b[0] + a[0] * b[4] + a[1] * b[2] + a[2] * b[1]
        d_zz = a[5] * b[0] + a[0] * b[5] + 2.0 * a[2] * b[2]
        return Jet((value, d_x, d_z, d_xx, d_xz, d_zz))

    __rmul__ = __mul__

    def reciprocal(self) -> "Jet":
        """1 / f: g' = -1/f^2, g'' = 2/f^3."""
        inverse = 1.0 / self.value
        inverse_squared = inverse * inverse
        f2 = 2.0 * inverse_squared * inverse if self.order == 2 else None
        return self.apply(inverse, -inverse_squared, f2)

    def __truediv__(self, other) -> "Jet":
        if isinstance(other, Jet):
            return self * other.reciprocal()
        return Jet(tuple(part / other for part in self.parts))

    def __rtruediv__(self, other) -> "Jet":
        return self.reciprocal() * other

    def __pow__(self, exponent) -> "Jet":
        """f ** p for a constant real p: g' = p f^(p-1), g'' = p (p-1) f^(p-2)."""
        if isinstance(exponent, Jet):
            raise TypeError("a jet raised to a jet is not supported; the closures need constant exponents")
        p = float(exponent)
        if p == 2.0:
            return self * self
        v = self.value
        f = v ** p
        f1 = p * v ** (p - 1.0)
        f2 = p * (p - 1.0) * v ** (p - 2.0) if self.order == 2 else None
        return self.apply(f, f1, f2)

    def clip(self, lo: float | None = None, hi: float | None = None) -> "Jet":
        """Clamp the value into [lo, hi]; derivatives vanish where the clamp is active.

        The same convention as ``torch.clamp``'s gradient (it passes where
        ``lo <= f <= hi``), so jets and autograd agree at the bounds too.
        """
        v = self.value
        inside = torch.ones_like(v, dtype=torch.bool)
        if lo is not None:
            inside = inside & (v >= lo)
        if hi is not None:
            inside = inside & (v <= hi)
        mask = inside.to(v.dtype)
        return Jet((v.clamp(lo, hi),) + tuple(part * mask for part in self.parts[1:]))

    clamp = clip


# -- elementary functions, on jets and on plain tensors alike --------------------------
def _unary(
    x,
    plain: Callable[[torch.Tensor], torch.Tensor],
    derivatives: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
):
    if not isinstance(x, Jet):
        return plain(x)
    f, f1, f2 = derivatives(x.value)
    return x.apply(f, f1, f2)


def _tanh_derivatives(a):
    t = torch.tanh(a)
    t1 = 1.0 - t * t
    return t, t1, -2.0 * t * t1


def _sigmoid_derivatives(a):
    s = torch.sigmoid(a)
    s1 = s * (1.0 - s)
    return s, s1, s1 * (1.0 - 2.0 * s)


def _softplus_derivatives(a):
    s = torch.sigmoid(a)
    return F.softplus(a), s, s * (1.0 - s)


def _exp_derivatives(a):
    e = torch.exp(a)
    return e, e, e


def tanh(x):
    """tanh; g' = 1 - tanh^2, g'' = -2 tanh (1 - tanh^2)."""
    return _unary(x, torch.tanh, _tanh_derivatives)


def sigmoid(x):
    """1 / (1 + exp(-a)); g' = s (1 - s), g'' = s (1 - s)(1 - 2 s)."""
    return _unary(x, torch.sigmoid, _sigmoid_derivatives)


def softplus(x):
    """ln(1 + exp(a)); g' = sigmoid(a), g'' = sigmoid(a)(1 - sigmoid(a))."""
    return _unary(x, F.softplus, _softplus_derivatives)


def exp(x):
    """exp(a); g' = g'' = exp(a)."""
    return _unary(x, torch.exp, _exp_derivatives)


def _sin_derivatives(a):
    sine, cosine = torch.sin(a), torch.cos(a)
    return sine, cosine, -sine


def _cos_derivatives(a):
    sine, cosine = torch.sin(a), torch.cos(a)
    return cosine, -sine, -cosine


def sin(x):
    """sin(a); g' = cos(a), g'' = -sin(a)."""
    return _unary(x, torch.sin, _sin_derivatives)


def cos(x):
    """cos(a); g' = -sin(a), g'' = -cos(a)."""
    return _unary(x, torch.cos, _cos_derivatives)


def concatenate(items, dim: int = -1):
    """``torch.cat`` of tensors, or of jets component by component (all jets, or none)."""
    items = list(items)
    if not any(isinstance(item, Jet) for item in items):
        return torch.cat(items, dim)
    return Jet(tuple(torch.cat(parts, dim) for parts in zip(*(item.parts for item in items))))


def clip(x, lo: float | None = None, hi: float | None = None):
    """Clamp a tensor or a jet (see :meth:`Jet.clip`)."""
    if isinstance(x, Jet):
        return x.clip(lo, hi)
    return x.clamp(lo, hi)


def linear(x, weight: torch.Tensor, bias: torch.Tensor | None):
    """``x W^T + b``. On a jet every component is multiplied by W; b enters the value only."""
    if not isinstance(x, Jet):
        return F.linear(x, weight, bias)
    transposed = weight.t()
    value = F.linear(x.parts[0], weight, bias)
    return Jet((value,) + tuple(torch.matmul(part, transposed) for part in x.parts[1:]))


def value(x) -> torch.Tensor:
    """The value of a jet, or the tensor itself."""
    return x.value if isinstance(x, Jet) else x


def coordinate_jets(points: torch.Tensor, scale: torch.Tensor, offset: torch.Tensor, order: int = 2) -> Jet:
    """The jet (order 2, or 1) of the affine input map ``s = scale * (x, z) + offset``.

    ``points`` is (N, 2) in metres; the jet has batch shape (N, 2): ``ds_0/dx = scale_0``,
    ``ds_1/dz = scale_1``, all second derivatives zero. Derivatives carried from here on
    are with respect to the physical (x, z), in m^-1 and m^-2.
    """
    if order not in COMPONENTS:
        raise ValueError(f"jet order {order!r}: 1 or 2")
    scaled = points * scale + offset
    unit_x = torch.zeros_like(scaled)
    unit_x[:, 0] = scale[0]
    unit_z = torch.zeros_like(scaled)
    unit_z[:, 1] = scale[1]
    if order == 1:
        return Jet((scaled, unit_x, unit_z))
    zeros = torch.zeros_like(scaled)
    return Jet((scaled, unit_x, unit_z, zeros, zeros, zeros))
