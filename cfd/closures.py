"""Kinetic-theory (KTGF) closures of Lun et al. (1984): the one source of truth.

Paper (Wan, Zhao & Wang, "Physics-informed neural network for inverse modeling of
granular flows") eqs. 5-14, as SPEC section 1 fixes them. Every function is a pure
function of the solid volume fraction ``eps_s`` (1), the granular temperature
``theta_s`` (m2 s-2) and a :class:`cfd.scene.Material`, written in plain arithmetic
(``x ** 0.5`` rather than a library ``sqrt``) so that one definition serves numpy
arrays, FiPy variables, torch tensors and the PINN's Taylor jets alike. The CFD
solver, the PINN residual, the derived-field post-processing and the tests all call
these functions; none of them writes a closure again.

The only non-arithmetic steps are :func:`packing_guard`, which keeps ``eps_s`` inside
[0, eps_max) before g0 is formed, so that g0 stays finite at and beyond packing, and
:func:`positive_part`, the onset of friction.

Beyond the paper: the frictional stress of dense regions (:func:`frictional_pressure`,
:func:`frictional_viscosity`, used where ``effects.frictional_stress`` is on) and the
Johnson-Jackson wall closures (:func:`wall_slip_coefficient`, :func:`wall_dissipation`).
"""

from __future__ import annotations

import math

from cfd.scene import Effects, Friction, Material

PI = math.pi

#: Largest eps_s / eps_max that g0 sees; g0 at this ratio is about 3e6.
PACKING_RATIO_LIMIT = 1.0 - 1.0e-6


def packing_guard(eps_s, eps_max: float):
    """Clamp ``eps_s`` into [0, eps_max * PACKING_RATIO_LIMIT] so that g0 is finite.

    A clamp, not a smooth change of the closure: inside the admissible range the value
    (and every derivative) passes through untouched. Works on numpy arrays, torch
    tensors, FiPy variables, jets (anything with ``clip`` or ``clamp``) and floats.
    """
    upper = eps_max * PACKING_RATIO_LIMIT
    if hasattr(eps_s, "clamp"):  # torch tensors
        return eps_s.clamp(0.0, upper)
    if hasattr(eps_s, "clip"):  # numpy arrays, jets
        return eps_s.clip(0.0, upper)
    if type(eps_s).__module__.startswith("fipy"):
        from fipy.tools import numerix

        return numerix.minimum(numerix.maximum(eps_s, 0.0), upper)
    return min(max(eps_s, 0.0), upper)


def positive_part(value):
    """max(value, 0) on every type the closures accept (see :func:`packing_guard`)."""
    if hasattr(value, "clamp"):
        return value.clamp(0.0, None)
    if hasattr(value, "clip"):
        return value.clip(0.0, None)
    if type(value).__module__.startswith("fipy"):
        from fipy.tools import numerix

        return numerix.maximum(value, 0.0)
    return max(value, 0.0)


def radial_distribution(eps_s, material: Material):
    """g0 = [1 - (eps_s / eps_max)^(1/3)]^-1 (paper eq. 13), guarded at packing."""
    ratio = packing_guard(eps_s, material.eps_max) / material.eps_max
    return 1.0 / (1.0 - ratio ** (1.0 / 3.0))


def kinetic_pressure(eps_s, theta_s, material: Material):
    """p_kin = eps_s rho_s Theta_s (paper eq. 6), Pa."""
    return eps_s * material.particle_density * theta_s


def collisional_pressure(eps_s, theta_s, material: Material):
    """p_col = 2 rho_s (1 + e) eps_s^2 g0 Theta_s (paper eq. 7), Pa."""
    e = material.restitution
    g0 = radial_distribution(eps_s, material)
    return 2.0 * material.particle_density * (1.0 + e) * eps_s * eps_s * g0 * theta_s


def solids_pressure(eps_s, theta_s, material: Material, effects: Effects):
    """p_s = p_kin + p_col (paper eq. 5); p_col only where the scene switches it on."""
    pressure = kinetic_pressure(eps_s, theta_s, material)
    if effects.collisional_stress:
        pressure = pressure + collisional_pressure(eps_s, theta_s, material)
    return pressure


def shear_viscosity(eps_s, theta_s, material: Material):
    """mu_s (paper eq. 8), Pa s:

    mu_s = 4/5 eps^2 rho d g0 (1+e) sqrt(Th/pi)
           + 10 rho d sqrt(pi Th) / (96 (1+e) g0) [1 + 4/5 (1+e) eps g0]^2
    """
    e = material.restitution
    rho, d = material.particle_density, material.particle_diameter
    g0 = radial_distribution(eps_s, material)
    collisional = 0.8 * eps_s * eps_s * rho * d * g0 * (1.0 + e) * (theta_s / PI) ** 0.5
    enhancement = 1.0 + 0.8 * (1.0 + e) * eps_s * g0
    kinetic = 10.0 * rho * d * (PI * theta_s) ** 0.5 / (96.0 * (1.0 + e) * g0) * enhancement * enhancement
    return collisional + kinetic


def bulk_viscosity(eps_s, theta_s, material: Material):
    """lambda_s = 4/3 eps^2 rho d g0 (1+e) sqrt(Th/pi) (paper eq. 9), Pa s."""
    e = material.restitution
    g0 = radial_distribution(eps_s, material)
    return (4.0 / 3.0) * eps_s * eps_s * material.particle_density * material.particle_diameter \
        * g0 * (1.0 + e) * (theta_s / PI) ** 0.5


def conductivity(eps_s, theta_s, material: Material):
    """k_s (paper eq. 11), kg m-1 s-1:

    k_s = 150 rho d sqrt(Th pi) / (384 (1+e) g0) [1 + 6/5 eps g0 (1+e)]^2
          + 2 rho d eps^2 g0 (1+e) sqrt(Th/pi)
    """
    e = material.restitution
    rho, d = material.particle_density, material.particle_diameter
    g0 = radial_distribution(eps_s, material)
    enhancement = 1.0 + 1.2 * eps_s * g0 * (1.0 + e)
    dilute = 150.0 * rho * d * (theta_s * PI) ** 0.5 / (384.0 * (1.0 + e) * g0) * enhancement * enhancement
    dense = 2.0 * rho * d * eps_s * eps_s * g0 * (1.0 + e) * (theta_s / PI) ** 0.5
    return dilute + dense


def dissipation(eps_s, theta_s, material: Material):
    """gamma_s = 12 (1 - e^2) g0 / (d sqrt(pi)) rho eps^2 Theta^(3/2) (paper eq. 12), W m-3."""
    e = material.restitution
    g0 = radial_distribution(eps_s, material)
    return 12.0 * (1.0 - e * e) * g0 / (material.particle_diameter * PI ** 0.5) \
        * material.particle_density * eps_s * eps_s * theta_s * theta_s ** 0.5


# -- frictional stress (dense regions) ----------------------------------------------------
#: Johnson, Jackson and Pollack (1990) plastic pressure: Fr (eps - eps_min)^N / (eps_max - eps)^P.
JOHNSON_JACKSON_FR = 0.05  # Pa
JOHNSON_JACKSON_N = 2.0
JOHNSON_JACKSON_P = 5.0
#: Schaeffer-model plastic pressure of MFIX (1e25 dyn cm-2) and OpenFOAM: A (eps - eps_min)^10.
SCHAEFFER_COEFFICIENT = 1.0e24  # Pa
SCHAEFFER_EXPONENT = 10.0
#: Strain-rate floor (s-1) under the square root of Schaeffer's viscosity, so that its
#: derivatives stay finite where the flow does not shear; far below any shear here.
STRAIN_RATE_FLOOR = 1.0e-6


def frictional_pressure(eps_s, friction: Friction, material: Material):
    """The plastic pressure p_f (Pa), zero below ``friction.eps_min``.

    "johnson-jackson" (Johnson, Jackson and Pollack 1990, J. Fluid Mech. 210, 501; the
    form and constants of Ocone, Sundaresan and Jackson 1993 and of OpenFOAM's
    ``JohnsonJackson`` model): p_f = Fr (eps - eps_min)^2 / (eps_max - eps)^5 with
    Fr = 0.05 Pa; it diverges at packing, so a solid-fraction correction that sees its
    slope holds eps_s below eps_max. "schaeffer" (the plastic pressure that MFIX's and
    OpenFOAM's Schaeffer models use): p_f = 1e24 Pa (eps - eps_min)^10, with eps_min at
    the packed fraction. eps_s is guarded below packing as for g0.
    """
    eps = packing_guard(eps_s, material.eps_max)
    excess = positive_part(eps - friction.eps_min)
    if friction.model == "johnson-jackson":
        return JOHNSON_JACKSON_FR * excess ** JOHNSON_JACKSON_N / (material.eps_max - eps) ** JOHNSON_JACKSON_P
    if friction.model == "schaeffer":
        return SCHAEFFER_COEFFICIENT * excess ** SCHAEFFER_EXPONENT
    raise ValueError(f"unknown friction model {friction.model!r}")


def strain_rate_invariant(dux_dx, dux_dz, duz_dx, duz_dz):
    """I_2D, the second invariant of the deviatoric strain rate (s-2) of a planar flow
    (D_yy = 0), as in Schaeffer's viscosity:

    I_2D = 1/6 [(D_xx - D_zz)^2 + D_xx^2 + D_zz^2] + D_xz^2,  D_xz = (du_x/dz + du_z/dx) / 2
    """
    shear = 0.5 * (dux_dz + duz_dx)
    difference = dux_dx - duz_dz
    return (difference * difference + dux_dx * dux_dx + duz_dz * duz_dz) * (1.0 / 6.0) + shear * shear


def frictional_viscosity(eps_s, strain_invariant, friction: Friction, material: Material):
    """Schaeffer's (1987, J. Differ. Equations 66, 19) frictional viscosity, Pa s:

    mu_f = p_f sin(phi) / (2 sqrt(I_2D)),

    with a ceiling at ``friction.viscosity_max`` taken smoothly (mu_f = p_f sin(phi) /
    (2 sqrt(I_2D) + p_f sin(phi) / mu_max), as MFIX and OpenFOAM cap it), so that an
    unsheared dense region gets a large but finite viscosity. The frictional stress
    enters the momentum equations only: as in OpenFOAM's kinetic-theory model, its
    work is not a source of granular temperature.
    """
    sin_phi = math.sin(math.radians(friction.angle))
    yield_stress = frictional_pressure(eps_s, friction, material) * sin_phi
    shear_rate = (strain_invariant + STRAIN_RATE_FLOOR * STRAIN_RATE_FLOOR) ** 0.5
    return yield_stress / (shear_rate * 2.0 + yield_stress * (1.0 / friction.viscosity_max))


# -- Johnson-Jackson walls -------------------------------------------------------------------
def wall_slip_coefficient(eps_s, theta_s, material: Material, specularity: float):
    """C (kg m-2 s-1) of the Johnson and Jackson (1987, J. Fluid Mech. 176, 67) partial
    slip: the wall shear stress is -C u_slip and the slip heats the granular energy at
    C u_slip^2 (W m-2), with

    C = pi sqrt(3) phi' rho eps g0 sqrt(Theta) / (6 eps_max),  phi' the specularity.
    """
    g0 = radial_distribution(eps_s, material)
    return PI * 3.0 ** 0.5 * specularity * material.particle_density * eps_s * g0 * theta_s ** 0.5 \
        / (6.0 * material.eps_max)


def wall_dissipation(eps_s, theta_s, material: Material):
    """D_w (W m-2), the granular energy lost in inelastic wall collisions (Johnson and
    Jackson 1987), with e_w = ``material.wall_restitution``:

    D_w = sqrt(3) pi rho eps g0 (1 - e_w^2) Theta^(3/2) / (4 eps_max)
    """
    e_w = material.wall_restitution
    g0 = radial_distribution(eps_s, material)
    return 3.0 ** 0.5 * PI * material.particle_density * eps_s * g0 * (1.0 - e_w * e_w) \
        * theta_s * theta_s ** 0.5 / (4.0 * material.eps_max)


#: Derived fields, in the order files and scores list them, with their closure.
DERIVED_FIELDS = {
    "mu_s": shear_viscosity,
    "lambda_s": bulk_viscosity,
    "k_s": conductivity,
    "gamma_s": dissipation,
    "p_kin": kinetic_pressure,
    "p_col": collisional_pressure,
}


def derived_fields(eps_s, theta_s, material: Material) -> dict:
    """Every derived quantity of SPEC section 4 from (eps_s, theta_s): mu_s, lambda_s,
    k_s, gamma_s, p_kin, p_col and g0."""
    fields = {name: closure(eps_s, theta_s, material) for name, closure in DERIVED_FIELDS.items()}
    fields["g0"] = radial_distribution(eps_s, material)
    return fields
