"""Steady residuals of the solids-phase KTGF equations (SPEC section 1, paper eqs. 20-23).

With every time derivative dropped, the residuals at a point are

    e_m   = div(eps rho u)
    e_u   = div(eps rho u u) + grad p_s - div(tau_s) [- eps rho g]
    e_Th  = 3/2 div(eps rho u Th) - (-p_s I + tau_s) : grad u - div(k_s grad Th) + gamma_s

    tau_s = mu_s (grad u + grad u^T) + (lambda_s - 2/3 mu_s)(div u) I

with the sign of the stress divergence as SPEC section 1 corrects the paper's eq. 21-22.
Only the terms the scene's :class:`cfd.scene.Effects` switch on are built: gravity,
the collisional pressure (inside :func:`cfd.closures.solids_pressure`), the bulk
viscosity, the conduction flux, the collisional dissipation and, for dense scenes,
the frictional stress (the plastic pressure p_f and Schaeffer's viscosity mu_f of the
local strain rate, added to the momentum equations as the CFD solver adds them:
-grad p_f + div tau_f, tau_f = mu_f (grad u + grad u^T - 2/3 (div u) I); it does no
work on the granular energy, :func:`cfd.closures.frictional_viscosity`). Units are SI:
kg m-3 s-1 (mass), N m-3 (momentum), W m-3 (energy).

The equations are written once, in :func:`steady_residuals`, over a *calculus*: an
object that says how to take ``grad`` of a quantity. Three calculi serve three uses:

* :data:`JET_CALCULUS` -- forward-mode jets from the network (:mod:`pinn.jets`), the
  training path;
* :class:`AutogradCalculus` -- nested reverse-mode autograd with ``create_graph``, the
  usual PINN way, kept as the reference the jets are tested against;
* :func:`finite_difference_fields` -- jets built by finite differences from a gridded
  field, so the same residual can be evaluated on the CFD reference (the consistency
  check between the two stages).

The closures come from :mod:`cfd.closures`, evaluated on whatever type the calculus
hands them; they are never differentiated by hand.

The paper's problem has no boundary conditions. :func:`wall_residuals` writes the
scene's wall conditions (``[walls]``, the same ones the CFD solver applies at x = +-W/2)
as residuals at wall points, for a preset that asks for them (``walls``,
:class:`pinn.recipes.Preset`): impermeability u_x = 0; for the axial velocity no slip
(u_z = 0), free slip (zero shear, mu du_z/dn = 0) or the Johnson-Jackson partial slip
(mu du_z/dn + C u_z = 0, :func:`cfd.closures.wall_slip_coefficient`); for the granular
energy the adiabatic wall (k dTh/dn = 0) or the Johnson-Jackson flux (k dTh/dn = C u_z^2
- D_w, :func:`cfd.closures.wall_dissipation`), n the outward normal. Each is divided
by its scale (u0, rho u0^2, rho u0^3), so that it reads as a fraction of the inflow's.
"""

from __future__ import annotations

import numpy as np
import torch

from cfd import closures
from cfd.scene import Scene
from pinn import jets
from pinn.jets import Jet
from pinn.network import Fields, GranularPINN

EQUATIONS = ("mass", "momentum_x", "momentum_z", "energy")


class JetCalculus:
    """Derivatives read off jets: ``grad`` lowers the order by one."""

    @staticmethod
    def grad(f):
        return f.dx, f.dz

    @staticmethod
    def value(f):
        return jets.value(f)

    @staticmethod
    def first_order(f):
        return f.truncate(1) if isinstance(f, Jet) else f


JET_CALCULUS = JetCalculus()


class AutogradCalculus:
    """Derivatives by reverse-mode autograd with respect to ``points`` (N, 2), keeping
    the graph (``create_graph=True``) so that derivatives of derivatives and the
    training gradient both exist. Valid because each output depends only on its own
    point, so the gradient of the sum is the pointwise gradient."""

    def __init__(self, points: torch.Tensor):
        if not points.requires_grad:
            raise ValueError("AutogradCalculus needs points with requires_grad=True")
        self.points = points

    def grad(self, f: torch.Tensor):
        if not f.requires_grad:
            zeros = torch.zeros_like(f)
            return zeros, zeros
        (gradient,) = torch.autograd.grad(f, self.points, grad_outputs=torch.ones_like(f),
                                          create_graph=True, allow_unused=True)
        if gradient is None:
            zeros = torch.zeros_like(f)
            return zeros, zeros
        return gradient[:, 0], gradient[:, 1]

    @staticmethod
    def value(f):
        return f

    @staticmethod
    def first_order(f):
        return f


def steady_residuals(fields: Fields, scene: Scene, calculus, *, terms: bool = False) -> dict:
    """The four steady residuals (module docstring) at the points of ``fields``.

    ``fields`` holds u_x, u_z, theta_s with second derivatives and eps_s with at least
    first derivatives, in the calculus's type. Returns ``{equation: residual}``; with
    ``terms=True`` it returns ``{equation: {term: value}}`` whose values sum to the
    residual, for judging a residual against the size of its terms.
    """
    material, effects = scene.material, scene.effects
    rho = material.particle_density
    grad, value, first = calculus.grad, calculus.value, calculus.first_order

    dux_dx, dux_dz = grad(fields.u_x)
    duz_dx, duz_dz = grad(fields.u_z)
    dth_dx, dth_dz = grad(fields.theta_s)
    u_x, u_z = first(fields.u_x), first(fields.u_z)
    eps, theta = first(fields.eps_s), first(fields.theta_s)

    def ddx(f):
        return grad(f)[0]

    def ddz(f):
        return grad(f)[1]

    mass_flux_x = eps * u_x * rho
    mass_flux_z = eps * u_z * rho

    pressure = closures.solids_pressure(eps, theta, material, effects)
    mu = closures.shear_viscosity(eps, theta, material)
    div_u = dux_dx + duz_dz

    def stress(viscosity, bulk=None):
        """(tau_xx, tau_zz, tau_xz) of a viscosity [and a bulk viscosity]."""
        isotropic = viscosity * div_u * (-2.0 / 3.0)
        if bulk is not None:
            isotropic = isotropic + bulk * div_u
        return (viscosity * dux_dx * 2.0 + isotropic, viscosity * duz_dz * 2.0 + isotropic,
                viscosity * (dux_dz + duz_dx))

    bulk = closures.bulk_viscosity(eps, theta, material) if effects.bulk_viscosity else None
    tau_xx, tau_zz, tau_xz = stress(mu, bulk)
    dp_dx, dp_dz = grad(pressure)

    momentum_x = {
        "convection": ddx(mass_flux_x * u_x) + ddz(mass_flux_z * u_x),
        "pressure": dp_dx,
        "stress": -(ddx(tau_xx) + ddz(tau_xz)),
    }
    momentum_z = {
        "convection": ddx(mass_flux_x * u_z) + ddz(mass_flux_z * u_z),
        "pressure": dp_dz,
        "stress": -(ddx(tau_xz) + ddz(tau_zz)),
    }
    if effects.frictional_stress:
        friction = scene.friction
        invariant = closures.strain_rate_invariant(dux_dx, dux_dz, duz_dx, duz_dz)
        f_xx, f_zz, f_xz = stress(closures.frictional_viscosity(eps, invariant, friction, material))
        df_dx, df_dz = grad(closures.frictional_pressure(eps, friction, material))
        momentum_x["friction"] = df_dx - (ddx(f_xx) + ddz(f_xz))
        momentum_z["friction"] = df_dz - (ddx(f_xz) + ddz(f_zz))
    if effects.has_gravity:
        g_x, g_z = effects.gravity
        weight = value(eps) * rho
        momentum_x["gravity"] = -(weight * g_x)
        momentum_z["gravity"] = -(weight * g_z)

    p, txx, tzz, txz = value(pressure), value(tau_xx), value(tau_zz), value(tau_xz)
    production = (txx - p) * value(dux_dx) + txz * (value(dux_dz) + value(duz_dx)) \
        + (tzz - p) * value(duz_dz)
    energy = {
        "convection": (ddx(mass_flux_x * theta) + ddz(mass_flux_z * theta)) * 1.5,
        "production": -production,
    }
    if effects.conduction:
        k_s = closures.conductivity(eps, theta, material)
        energy["conduction"] = -(ddx(k_s * dth_dx) + ddz(k_s * dth_dz))
    if effects.dissipation:
        energy["dissipation"] = value(closures.dissipation(eps, theta, material))

    balance = {
        "mass": {"flux_x": ddx(mass_flux_x), "flux_z": ddz(mass_flux_z)},
        "momentum_x": momentum_x,
        "momentum_z": momentum_z,
        "energy": energy,
    }
    if terms:
        return balance
    return {equation: _sum(parts.values()) for equation, parts in balance.items()}


def _sum(values):
    values = list(values)
    total = values[0]
    for item in values[1:]:
        total = total + item
    return total


def residual_scales(scene: Scene) -> dict[str, float]:
    """Characteristic scale of each residual (SPEC section 4, paper table 2):
    rho u0 / L, rho u0^2 / L, rho u0^2 / L, rho u0^3 / L, with u0 the inlet axial
    velocity, L the channel width and rho the particle density."""
    rho = scene.material.particle_density
    u0 = scene.inlet.u_z
    length = scene.geometry.width
    return {
        "mass": rho * u0 / length,
        "momentum_x": rho * u0 ** 2 / length,
        "momentum_z": rho * u0 ** 2 / length,
        "energy": rho * u0 ** 3 / length,
    }


def wall_residuals(fields: Fields, normal: torch.Tensor, scene: Scene, calculus) -> dict:
    """The scene's wall conditions (module docstring) at wall points whose outward
    normal is ``normal`` (N,) times x, dimensionless, keyed by the equation each one
    closes: ``momentum_x`` (u_x = 0), ``momentum_z`` (the axial velocity's condition) and,
    with conduction on, ``energy``. ``fields`` needs first derivatives only."""
    material, effects, walls = scene.material, scene.effects, scene.walls
    rho, u0 = material.particle_density, scene.inlet.u_z
    grad, value = calculus.grad, calculus.value
    dux_dx, dux_dz = grad(fields.u_x)
    duz_dx, duz_dz = grad(fields.u_z)
    dth_dx, _ = grad(fields.theta_s)
    u_x, u_z, eps, theta = (value(field) for field in fields)
    out = {"momentum_x": u_x / u0}
    slip = 0.0  # the Johnson-Jackson coefficient C; zero for no-slip and free-slip walls
    if walls.velocity == "no-slip":
        out["momentum_z"] = u_z / u0
    else:
        mu = closures.shear_viscosity(eps, theta, material)
        if effects.frictional_stress:
            invariant = closures.strain_rate_invariant(dux_dx, dux_dz, duz_dx, duz_dz)
            mu = mu + closures.frictional_viscosity(eps, invariant, scene.friction, material)
        if walls.velocity == "johnson-jackson":
            slip = closures.wall_slip_coefficient(eps, theta, material, walls.specularity)
        out["momentum_z"] = (mu * normal * duz_dx + slip * u_z) / (rho * u0 ** 2)
    if effects.conduction:
        flux = closures.conductivity(eps, theta, material) * normal * dth_dx
        if walls.theta == "johnson-jackson":
            flux = flux - (slip * u_z * u_z - closures.wall_dissipation(eps, theta, material))
        out["energy"] = flux / (rho * u0 ** 3)
    return out


def wall_points(scene: Scene) -> np.ndarray:
    """(2 nz, 2) points on both walls (x = -W/2, then +W/2) at the grid's row centres."""
    z = scene.z_centres
    half = 0.5 * scene.geometry.width
    return np.concatenate([np.stack([np.full_like(z, side * half), z], axis=1) for side in (-1.0, 1.0)])


# -- the three ways to get the derivatives -----------------------------------------------
def jet_residuals(model: GranularPINN, points: torch.Tensor, scene: Scene, *, terms: bool = False):
    """Residuals at ``points`` (N, 2) with forward jets through the network."""
    return steady_residuals(model.forward_jets(points), scene, JET_CALCULUS, terms=terms)


def _tracked(points: torch.Tensor) -> torch.Tensor:
    """``points`` as a leaf that autograd differentiates with respect to."""
    return points if points.requires_grad else points.detach().clone().requires_grad_(True)


def autograd_residuals(model: GranularPINN, points: torch.Tensor, scene: Scene, *, terms: bool = False):
    """The same residuals with nested reverse-mode autograd: the reference."""
    points = _tracked(points)
    return steady_residuals(model(points), scene, AutogradCalculus(points), terms=terms)


def jet_wall_residuals(model: GranularPINN, points: torch.Tensor, scene: Scene) -> dict:
    """:func:`wall_residuals` at wall ``points`` (N, 2) with order-1 jets."""
    return wall_residuals(model.forward_jets(points, order=1), torch.sign(points[:, 0]), scene, JET_CALCULUS)


def autograd_wall_residuals(model: GranularPINN, points: torch.Tensor, scene: Scene) -> dict:
    """The same with reverse-mode autograd: the reference."""
    points = _tracked(points)
    return wall_residuals(model(points), torch.sign(points[:, 0]).detach(), scene, AutogradCalculus(points))


#: Axes whose steps agree to this relative tolerance count as uniform and get the
#: fourth-order differences of :func:`axis_derivatives`.
UNIFORM_STEP_RTOL = 1e-6


def axis_derivatives(values: np.ndarray, coordinate: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """(first, second) derivative of ``values`` along ``axis``, whose points are
    ``coordinate``.

    On a uniform axis of five points or more: fourth-order central differences
    (five points) wherever two neighbours lie on each side; next to the edges the
    second-order central ones (the compact three-point stencil for the second
    derivative); at the edges one-sided second order. On any other axis, numpy's
    ``gradient`` (second order, ``edge_order=2``) and, for the second derivative, the
    gradient of the gradient. Fourth order matters on a CFD grid: the second-order
    differences of a 160 x 1120 field sampled every other cell (so on 80 x 560
    spacing) read 10.6 % in the developed region's x-momentum against 3.8 % on the
    field's own grid, so on the paper's grid they measured mostly themselves; the
    fourth-order ones read 2.4 % and 2.25 % (``pipeline check --residual``, README)."""
    first = np.gradient(values, coordinate, axis=axis, edge_order=2)
    steps = np.diff(coordinate)
    if coordinate.size < 5 or not np.allclose(steps, steps[0], rtol=UNIFORM_STEP_RTOL, atol=0.0):
        return first, np.gradient(first, coordinate, axis=axis, edge_order=2)
    h = float(np.mean(steps))
    f = np.moveaxis(values, axis, 0)
    second = np.empty_like(f)
    second[1:-1] = (f[2:] - 2.0 * f[1:-1] + f[:-2]) / h ** 2
    second[0] = (2.0 * f[0] - 5.0 * f[1] + 4.0 * f[2] - f[3]) / h ** 2
    second[-1] = (2.0 * f[-1] - 5.0 * f[-2] + 4.0 * f[-3] - f[-4]) / h ** 2
    second[2:-2] = (-f[4:] + 16.0 * f[3:-1] - 30.0 * f[2:-2] + 16.0 * f[1:-3] - f[:-4]) / (12.0 * h ** 2)
    np.moveaxis(first, axis, 0)[2:-2] = (-f[4:] + 8.0 * f[3:-1] - 8.0 * f[1:-3] + f[:-4]) / (12.0 * h)
    return first, np.moveaxis(second, 0, axis)


def finite_difference_fields(x: np.ndarray, z: np.ndarray, fields: dict[str, np.ndarray],
                             dtype: torch.dtype = torch.float64) -> Fields:
    """Order-2 jets of gridded fields (arrays of shape (len(z), len(x))) by finite
    differences along each axis (:func:`axis_derivatives`: fourth order inside a
    uniform grid); the mixed derivative is d/dz of d/dx. The jets are flattened
    row-major, so point ``j * len(x) + i`` is ``(x[i], z[j])``."""
    x, z = np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64)

    def jet_of(values: np.ndarray) -> Jet:
        values = np.asarray(values, dtype=np.float64)
        f_x, f_xx = axis_derivatives(values, x, axis=1)
        f_z, f_zz = axis_derivatives(values, z, axis=0)
        f_xz = axis_derivatives(f_x, z, axis=0)[0]
        stacked = np.stack([values, f_x, f_z, f_xx, f_xz, f_zz]).reshape(6, -1)
        return Jet(torch.as_tensor(stacked, dtype=dtype))

    return Fields(*(jet_of(fields[name]) for name in Fields._fields))


def finite_difference_residuals(x: np.ndarray, z: np.ndarray, fields: dict[str, np.ndarray],
                                scene: Scene, *, terms: bool = False):
    """Residuals of a gridded field (e.g. the CFD reference) as arrays of shape
    (len(z), len(x)); see :func:`finite_difference_fields`."""
    result = steady_residuals(finite_difference_fields(x, z, fields), scene, JET_CALCULUS, terms=terms)
    shape = (len(z), len(x))

    def to_grid(item):
        if isinstance(item, dict):
            return {key: to_grid(part) for key, part in item.items()}
        return jets.value(item).reshape(shape).numpy()

    return to_grid(result)
