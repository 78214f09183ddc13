"""Transient finite-volume solver of the solids-only KTGF model (SPEC sections 1-2),
on a FiPy mesh with FiPy's terms or an equivalent direct assembly.

Equations (SPEC section 1, paper eqs. 1-4 with the corrected signs), SI units,
unknowns eps_s (1), u = (u_x, u_z) (m s-1), Theta_s (m2 s-2):

    d(eps rho)/dt + div(eps rho u) = 0
    d(eps rho u)/dt + div(eps rho u u) = -grad p_s + div(tau_s) [+ eps rho g]
    3/2 [d(eps rho Th)/dt + div(eps rho u Th)] = (-p_s I + tau_s):grad u
                                                 + div(k_s grad Th) - gamma_s

with tau_s = mu_s (grad u + grad u^T) + (lambda_s - 2/3 mu_s)(div u) I and every
closure taken from :mod:`cfd.closures`. Only the terms the scene's
:class:`cfd.scene.Effects` switch on are assembled; :func:`assembled_terms` lists them.

Discretisation. Finite volumes on a FiPy ``Grid2D`` (cell-centred, collocated),
implicit (backward Euler) in time. Convection of every unknown (eps_s in the mass
equation, both momenta, Theta_s) follows ``scene.solver.convection``: first-order
upwind, or a bounded second-order MUSCL face value with a TVD limiter
(:data:`cfd.faces.CONVECTION_SCHEMES`), applied as a deferred correction that the
sweeps converge (:mod:`cfd.linear`); the mass fluxes that carry momentum and energy
use the same eps_s face values. Each sweep solves
four linear equations of one form (:mod:`cfd.linear`): either built once as FiPy
terms whose coefficient variables are reset every sweep (``backend="fipy"``), or the
same five-point matrices assembled in numpy and solved by SuperLU, reusing the LU
factors as a BiCGSTAB preconditioner while they stay good (``backend="direct"``, the
default: FiPy's Python-level assembly cost about twice the solve). The two agree to
round-off. Per step the sweeps are a segregated, SIMPLE-like solids-fraction
correction:

1. momentum x and z, implicit in u (transient, upwind convection in the
   mass-consistent form ``div(F u) - u div F``, the viscous normal stress), with the
   solids-pressure gradient and the cross-stress terms from the latest iterate;
2. the mass equation solved implicitly for eps_s with the velocity that a change of
   eps_s would bring through the pressure gradient (u' = -(V/a_P) dp/deps grad eps'):
   this adds ``-div(D grad(eps - eps*))``, D = rho eps (V/a_P) dp_s/deps, which
   vanishes at convergence but makes the stiff solids pressure act implicitly on
   eps_s (the MFIX solids-fraction correction); dp_s/deps is the adiabatic slope
   (Theta compressed with eps), which let the step grow about 20 % further; with
   ``scene.solver.correction = "simplec"`` the correction's V/a_P is SIMPLEC's
   V/(a_P - sum a_nb), for frictional beds. Face velocities use Rhie-Chow
   interpolation (always with V/a_P), so the collocated grid does not decouple;
3. the granular energy, implicit in Theta (transient, convection, conduction; the
   expansion work and the Newton-linearised dissipation minus viscous heating as
   implicit sinks, see :func:`linearise_energy_sources`), so that Theta stays
   positive by construction.

The step is accepted when the sweep-to-sweep change of every unknown falls below
``scene.solver.tolerance``; the step size grows while that happens in few sweeps and
is halved, and the step retried, when it does not or when a guard trips. The first
step is ``scene.solver.dt_initial`` as given (the file records it as
``dt_first_attempt_s``, and every rejection in ``steps_rejected``): the solver never
replaces a requested step silently. A run that cannot go on raises
:class:`cfd.errors.SolverFailure`, or :class:`cfd.errors.PhysicalJam` when the scene's
physics explains the stop (:func:`climb_limit`).

Beyond the paper, where a scene asks for them: the frictional stress of dense regions
(``effects.frictional_stress``: the plastic pressure p_f joins p_s in the momentum
equations, so its steep slope dp_f/deps enters the solids-fraction correction of step 2
and holds eps_s below packing implicitly; Schaeffer's viscosity mu_f of the latest
iterate's strain rate joins mu_s in tau_s; neither does work on Theta), and
Johnson-Jackson walls (the partial-slip stress as an implicit wall sink of the u_z
equation, the wall's slip heating and collisional loss in the Theta equation).

Boundaries (SPEC section 2): the inlet (z = 0) fixes eps_s, u and Theta; the walls
(x = +-W/2) are no-slip (or free-slip, or Johnson-Jackson partial slip) and adiabatic
(or Johnson-Jackson); the outlet (z = H) is a free
outflow: every unknown has zero normal gradient there and the convective flux leaves
with the cell value, and the open outlet carries no frictional pressure
(:meth:`KTGFSolver.outlet_pressure`). FiPy's convection terms see zero coefficients on
every exterior face; the inflow and the outflow are added here explicitly, so that
nothing depends on how FiPy treats unconstrained exterior faces (it gives them no flux
at all).

The solver writes no files: it is handed a ``checkpoint`` callable (given the
:class:`SolverState` every ``scene.solver.checkpoint_seconds`` of wall time) and a
``progress`` callable (given a dict per step).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from cfd import closures
from cfd import faces as fc
from cfd.errors import PhysicalJam, SolverFailure
from cfd.guards import (EPS_RATIO_CEILING, THETA_FLOOR, VELOCITY_TRIP_FACTOR, StepTrip,  # noqa: F401
                        clip_solid_fraction, climb_limit, floor_granular_temperature, guard_finite,
                        guard_packing, guard_velocity, linearise_energy_sources)
from cfd.linear import DirectBackend, Dirichlet, Equation, FipyBackend, single_threaded_blas
from cfd.scene import Scene

#: Bumped whenever a change alters the numbers a run produces.
SOLVER_VERSION = "3"
#: Likewise for the scenes with frictional stress, whose numbers alone changed when the
#: open outlet stopped carrying the frictional pressure (:meth:`KTGFSolver.outlet_pressure`),
#: so that the other scenes' references stay up to date.
FRICTIONAL_SOLVER_VERSION = "4"


def solver_version(scene: Scene) -> str:
    """The version of the numbers this solver produces for ``scene``."""
    return FRICTIONAL_SOLVER_VERSION if scene.effects.frictional_stress else SOLVER_VERSION

PRIMARY = ("eps_s", "u_x", "u_z", "theta_s")

#: Steps that converge within this many sweeps let dt grow by DT_GROWTH.
EASY_SWEEPS = 3
DT_GROWTH = 1.25
DT_CUT = 0.5
#: Sweeps always done per step, so that a step's convergence is measured, not assumed.
MIN_SWEEPS = 2
#: From this sweep on, two growing changes in a row abort the step, when the change is
#: also above DIVERGENCE_FACTOR times the tolerance: just above it, a change that
#: wavers (1.12e-4 -> 1.15e-4 at a tolerance of 1e-4, on the dense and the
#: gravity stability cases) is a sweep iteration settling, not diverging.
DIVERGENCE_SWEEPS = 3
DIVERGENCE_FACTOR = 10.0
#: After a rejected step, dt stays below this fraction of the rejected dt until
#: CEILING_RELEASE_STEPS steps have converged at the ceiling; then the ceiling grows.
CEILING_FRACTION = 0.8
CEILING_RELEASE_STEPS = 20
CEILING_GROWTH = 1.1


@dataclass
class SolverState:
    """Everything needed to continue a run exactly (what a checkpoint holds).

    Arrays have shape (nz, nx). ``sums``/``squares`` hold the dt-weighted sums of each
    unknown (and its square) over the averaging window, ``weight`` their total dt.
    """

    t: float
    dt: float
    step: int
    fields: dict[str, np.ndarray]
    weight: float = 0.0
    samples: int = 0
    sums: dict[str, np.ndarray] = field(default_factory=dict)
    squares: dict[str, np.ndarray] = field(default_factory=dict)
    outflow_sum: float = 0.0
    counters: dict[str, float] = field(default_factory=dict)

    def copy(self) -> "SolverState":
        return dataclasses.replace(
            self,
            fields={k: v.copy() for k, v in self.fields.items()},
            sums={k: v.copy() for k, v in self.sums.items()},
            squares={k: v.copy() for k, v in self.squares.items()},
            counters=dict(self.counters),
        )


COUNTER_NAMES = (
    "steps_rejected", "sweeps_total", "dt_min_used", "dt_max_used", "wall_s",
    "clip_eps_low", "clip_eps_high", "clip_theta_low",
)


@dataclass(frozen=True)
class SolverResult:
    """The time average over the window, its temporal standard deviation, the last
    instantaneous state and the run's statistics."""

    mean: dict[str, np.ndarray]
    std: dict[str, np.ndarray]
    samples: int
    state: SolverState
    terms: tuple[str, ...]
    mass_in: float
    mass_out_final: float
    mass_out_mean: float


def initial_state(scene: Scene) -> SolverState:
    """The channel filled with the inlet state (plug flow) at t = 0."""
    shape = (scene.grid.nz, scene.grid.nx)
    inlet = scene.inlet
    fields = {
        "eps_s": np.full(shape, inlet.eps_s),
        "u_x": np.full(shape, inlet.u_x),
        "u_z": np.full(shape, inlet.u_z),
        "theta_s": np.full(shape, inlet.theta_s),
    }
    counters = {name: 0.0 for name in COUNTER_NAMES}
    counters["dt_min_used"] = np.inf
    counters["dt_ceiling"] = np.inf
    counters["ceiling_steps"] = 0
    return SolverState(t=0.0, dt=scene.solver.dt_initial, step=0, fields=fields, counters=counters)


def assembled_terms(scene: Scene) -> tuple[str, ...]:
    """The terms the solver assembles for this scene's effects, in a fixed order."""
    effects = scene.effects
    terms = ["mass: transient", "mass: convection",
             "momentum: transient", "momentum: convection", "momentum: kinetic pressure"]
    if effects.collisional_stress:
        terms.append("momentum: collisional pressure")
    if effects.frictional_stress:
        terms.append(f"momentum: frictional stress ({scene.friction.model} pressure, Schaeffer viscosity)")
    terms.append("momentum: shear stress")
    if effects.bulk_viscosity:
        terms.append("momentum: bulk viscosity")
    if effects.has_gravity:
        terms.append("momentum: gravity")
    if scene.walls.velocity == "johnson-jackson":
        terms.append(f"momentum: Johnson-Jackson wall slip (specularity {scene.walls.specularity:g})")
    terms += ["energy: transient", "energy: convection", "energy: pressure work", "energy: viscous heating"]
    if effects.conduction:
        terms.append("energy: conduction")
    if effects.dissipation:
        terms.append("energy: dissipation")
    if scene.walls.theta == "johnson-jackson":
        terms.append("energy: Johnson-Jackson wall flux")
    return tuple(terms)


# --------------------------------------------------------------------------- solver

class KTGFSolver:
    """The equations of one scene, built once; :meth:`advance` takes one step.

    ``backend``: "direct" (numpy assembly of the five-point matrices, SuperLU) or
    "fipy" (the same equations as FiPy terms, solved by FiPy); the two agree to
    round-off (tests/test_solver_backends.py).
    """

    def __init__(self, scene: Scene, backend: str = "direct"):
        from fipy import Grid2D

        self.scene = scene
        self.terms = assembled_terms(scene)
        self.convection = scene.solver.convection
        nx, nz = scene.grid.nx, scene.grid.nz
        self.nx, self.nz, self.dx, self.dz = nx, nz, scene.dx, scene.dz
        self.rho = scene.material.particle_density
        self.mesh = Grid2D(dx=self.dx, dy=self.dz, nx=nx, ny=nz) + ((-0.5 * scene.geometry.width,), (0.0,))
        inlet = scene.inlet
        no_slip = scene.walls.velocity == "no-slip"
        self.slip_walls = scene.walls.velocity == "johnson-jackson"
        self.wall_energy_flux = scene.walls.theta == "johnson-jackson"
        dirichlet = {
            "u_x": Dirichlet(inlet=inlet.u_x, walls=0.0),
            "u_z": Dirichlet(inlet=inlet.u_z, walls=0.0 if no_slip else None),
            "eps_s": Dirichlet(),
            "theta_s": Dirichlet(inlet=inlet.theta_s),
        }
        if backend == "direct":
            self.backend = DirectBackend(nx, nz, self.dx, self.dz, dirichlet, convection=self.convection,
                                         tolerance=scene.solver.linear_tolerance)
        elif backend == "fipy":
            self.backend = FipyBackend(self.mesh, nx, nz, dirichlet, PRIMARY,
                                       conduction={"theta_s": scene.effects.conduction},
                                       convection=self.convection)
        else:
            raise ValueError(f"unknown backend {backend!r} (direct or fipy)")
        speed = max(abs(inlet.u_z), abs(inlet.u_x))
        # velocities are measured against the inlet speed (u_x is zero at the start)
        self._scale_floor = {"eps_s": 1e-30, "u_x": speed, "u_z": speed, "theta_s": 1e-30}
        self.last_outlet_flux = float("nan")

    def _solve(self, name: str, equation: Equation, guess: np.ndarray) -> np.ndarray:
        values = self.backend.solve(name, equation, guess)
        guard_finite(name, values)
        return values

    def kinetic_collisional_pressure(self, eps_s, theta_s):
        """p_kin [+ p_col]: the pressure of the kinetic theory, which does work on Theta."""
        return closures.solids_pressure(eps_s, theta_s, self.scene.material, self.scene.effects)

    def pressure(self, eps_s, theta_s):
        """The pressure the momentum equations see: kinetic-collisional [+ frictional]."""
        pressure = self.kinetic_collisional_pressure(eps_s, theta_s)
        if self.scene.effects.frictional_stress:
            pressure = pressure + closures.frictional_pressure(eps_s, self.scene.friction, self.scene.material)
        return pressure

    def outlet_pressure(self, p, eps_s, theta_s):
        """The pressure on the outlet faces of ``p`` (:meth:`pressure` of ``eps_s``,
        ``theta_s``): the outlet cells' kinetic-collisional pressure. The outlet is
        open, so the frictional pressure p_f, a stress of enduring contacts, is not
        carried across it: the solids leave into no packing. Held at its cell value
        (zero gradient, as the other stresses), p_f would keep a dense column pressed
        at the outlet, and the walls' Coulomb friction would multiply it towards the
        inlet (the Janssen effect of a closed silo: exp(2 sin(phi) L / (W/2)), ~1e5 over
        the stability channel), packing the whole bed. Without frictional stress this
        is the zero-gradient outlet value."""
        if not self.scene.effects.frictional_stress:
            return p[-1]
        return self.kinetic_collisional_pressure(eps_s[-1], theta_s[-1])

    def pressure_gradient(self, p, p_outlet):
        """Gauss cell gradient of ``p``, with ``p_outlet`` on the outlet faces."""
        p_z = fc.z_face_average(p)
        p_z[-1] = p_outlet
        return fc.gradient(fc.x_face_average(p), p_z, self.dx, self.dz)

    def frictional_viscosity(self, eps_s, dux_dx, dux_dz, duz_dx, duz_dz):
        """Schaeffer's mu_f of the current iterate's strain rate (zero when off)."""
        if not self.scene.effects.frictional_stress:
            return np.zeros_like(eps_s)
        invariant = closures.strain_rate_invariant(dux_dx, dux_dz, duz_dx, duz_dz)
        return closures.frictional_viscosity(eps_s, invariant, self.scene.friction, self.scene.material)

    def wall_slip(self, eps, theta):
        """The Johnson-Jackson coefficient C (kg m-2 s-1) of the wall cells, as a pair
        (left, right) of arrays along z, or None for no-slip and free-slip walls."""
        if not self.slip_walls:
            return None
        material, specularity = self.scene.material, self.scene.walls.specularity
        return tuple(closures.wall_slip_coefficient(eps[:, column], theta[:, column], material, specularity)
                     for column in (0, -1))

    def wall_ratio(self, slip, mu):
        """Per wall, u_w / u_P = (2 mu / dx) / (2 mu / dx + C) of the partial slip, where
        the viscous flux across the half cell, 2 mu (u_P - u_w) / dx, equals the wall
        stress C u_w: 1 for C = 0 (free slip), 0 as C -> inf (no slip)."""
        half = 0.5 * self.dx
        return tuple(m / (m + c * half) for c, m in zip(slip, (mu[:, 0], mu[:, -1])))

    def wall_conductance(self, slip, mu):
        """Per wall cell, the series conductance G = C u_w / u_P = 1 / (1/C + (dx/2)/mu)
        (kg m-2 s-1): the wall shear stress is G u_P. C = 0 gives G = 0 (free slip),
        C -> inf gives 2 mu / dx, the no-slip wall's half-cell viscous conductance."""
        return tuple(c * ratio for c, ratio in zip(slip, self.wall_ratio(slip, mu)))

    def wall_velocity(self, u_z, slip, mu):
        """u_z on the walls: 0 (no-slip), the adjacent cells (free-slip, via None) or
        the partial-slip value u_P u_w / u_P (:meth:`wall_ratio`)."""
        if slip is None:
            return 0.0 if self.scene.walls.velocity == "no-slip" else None
        return tuple(u_z[:, column] * ratio for column, ratio in zip((0, -1), self.wall_ratio(slip, mu)))

    def pressure_slope(self, eps_s, theta_s):
        """dp_s/deps_s at fixed Theta, a central difference of the shared closure."""
        material = self.scene.material
        delta = 1e-7
        upper = EPS_RATIO_CEILING * material.eps_max
        high = np.minimum(eps_s + delta, upper)
        low = np.maximum(eps_s - delta, 0.0)
        return (self.pressure(high, theta_s) - self.pressure(low, theta_s)) / (high - low)

    def velocity_faces(self, u_x, u_z, p, p_outlet, inverse_diagonal):
        """Normal face velocities with Rhie-Chow interpolation on interior faces:
        u_f = mean(u) - d_f (dp/dn|_f - mean(grad p)), d = V/a_P (m3 s kg-1); grad p
        with ``p_outlet`` on the outlet faces, as the momentum equations see it."""
        scene, dx, dz = self.scene, self.dx, self.dz
        grad_px, grad_pz = self.pressure_gradient(p, p_outlet)
        d_x = fc.x_face_average(inverse_diagonal)
        d_z = fc.z_face_average(inverse_diagonal)
        ux_f = fc.x_face_average(u_x, wall_value=0.0)
        ux_f[:, 1:-1] -= d_x[:, 1:-1] * (fc.x_face_difference(p, dx)[:, 1:-1]
                                         - fc.x_face_average(grad_px)[:, 1:-1])
        uz_f = fc.z_face_average(u_z, inlet_value=scene.inlet.u_z)
        uz_f[1:-1] -= d_z[1:-1] * (fc.z_face_difference(p, dz)[1:-1] - fc.z_face_average(grad_pz)[1:-1])
        ux_f[:, 0] = ux_f[:, -1] = 0.0
        return ux_f, uz_f

    def mass_fluxes(self, eps, ux_f, uz_f):
        """rho eps u on every face, eps by the scene's convection scheme (the face
        values the mass equation converges to): zero on the walls, the inlet flux at
        z = 0 and the outflow with the cell value at z = H."""
        rho, inlet = self.rho, self.scene.inlet
        flux_x = rho * ux_f * fc.x_convected(eps, ux_f, self.convection)
        flux_z = rho * uz_f * fc.z_convected(eps, uz_f, self.convection, inlet.eps_s)
        flux_x[:, 0] = flux_x[:, -1] = 0.0
        flux_z[0] = rho * inlet.eps_s * inlet.u_z
        return flux_x, flux_z

    # ------------------------------------------------------------------ one step

    def advance(self, old: dict[str, np.ndarray], dt: float, counters: dict) -> tuple[dict, int, float]:
        """One implicit step of length ``dt`` from ``old``; returns the new fields, the
        sweeps used and the last sweep's change. Raises :class:`StepTrip` when a guard
        trips or the sweeps do not converge."""
        scene, material, effects = self.scene, self.scene.material, self.scene.effects
        rho, dx, dz = self.rho, self.dx, self.dz
        inlet = scene.inlet
        tolerance, max_sweeps = scene.solver.tolerance, scene.solver.max_sweeps
        relax_theta = scene.solver.theta_relaxation
        simplec = scene.solver.correction == "simplec"
        eps_n, theta_n = old["eps_s"], old["theta_s"]
        ux_n, uz_n = old["u_x"], old["u_z"]
        new = {k: v.copy() for k, v in old.items()}
        inlet_flux = rho * inlet.eps_s * inlet.u_z  # kg m-2 s-1 through each inlet face
        inlet_speed = max(abs(inlet.u_z), abs(inlet.u_x))
        no_slip = scene.walls.velocity == "no-slip"
        # d(u_z)/dz along the wall: zero on a no-slip wall, the wall cell's otherwise
        wall_duz_dz = 0.0 if no_slip else None
        gravity_x, gravity_z = effects.gravity
        # inflow per volume through the inlet faces (exterior: not in the face fluxes)
        inflow_rate = np.zeros_like(eps_n)
        inflow_rate[0] = inlet_flux / dz
        zeros_x = np.zeros((self.nz, self.nx + 1))
        zeros_z = np.zeros((self.nz + 1, self.nx))
        change = last_change = np.inf
        rising = 0

        for sweep in range(1, max_sweeps + 1):
            eps, ux, uz, theta = new["eps_s"], new["u_x"], new["u_z"], new["theta_s"]
            previous = {k: v.copy() for k, v in new.items()}
            mu_kinetic = closures.shear_viscosity(eps, theta, material)
            lam = closures.bulk_viscosity(eps, theta, material) if effects.bulk_viscosity else np.zeros_like(eps)
            p = self.pressure(eps, theta)
            p_outlet = self.outlet_pressure(p, eps, theta)
            # the frictional viscosity and the wall slip from the latest iterate
            slip = self.wall_slip(eps, theta)
            wall_uz = self.wall_velocity(uz, slip, mu if sweep > 1 else mu_kinetic)
            dux_dx, dux_dz = self._velocity_gradient(ux, inlet.u_x, wall=0.0)
            duz_dx, duz_dz = self._velocity_gradient(uz, inlet.u_z, wall=wall_uz)
            mu = mu_kinetic + self.frictional_viscosity(eps, dux_dx, dux_dz, duz_dx, duz_dz)

            # ---- momentum, implicit in u, mass-consistent: div(F u) - u div F
            inverse_diagonal = 1.0 / self._momentum_diagonal_estimate(eps_n, mu, dt, ux, uz, eps)
            ux_f, uz_f = self.velocity_faces(ux, uz, p, p_outlet, inverse_diagonal)
            flux_x, flux_z = self.mass_fluxes(eps, ux_f, uz_f)
            interior_x, interior_z = fc.interior_x(flux_x), fc.interior_z(flux_z)
            # the outlet face is left out of div F: it then adds nothing to
            # div(F u) - u div F, which is the zero-gradient outflow
            div_interior = fc.divergence(interior_x, interior_z, dx, dz)
            momentum_diagonal = rho * eps_n / dt - div_interior + inflow_rate
            normal = 4.0 / 3.0 * mu + lam
            mu_xf, mu_zf = fc.x_face_average(mu), fc.z_face_average(mu)
            normal_xf, normal_zf = fc.x_face_average(normal), fc.z_face_average(normal)
            grad_px, grad_pz = self.pressure_gradient(p, p_outlet)
            cross = lam - 2.0 / 3.0 * mu
            if slip is not None:
                # d(u_w)/dz along a partial-slip wall: the wall cell's, scaled as u_w / u_P
                wall_duz_dz = self.wall_velocity(duz_dz, slip, mu)
            # cross stresses: d/dx(cross duz/dz) + d/dz(mu duz/dx) in x, mirrored in z
            tx_x = fc.x_face_average(cross) * fc.x_face_average(duz_dz, wall_value=wall_duz_dz)
            tx_z = mu_zf * _z_face_cross(duz_dx)
            tz_z = fc.z_face_average(cross) * _z_face_cross(dux_dx)
            tz_x = mu_xf * fc.x_face_average(dux_dz, wall_value=0.0)
            source_x = (-grad_px + fc.divergence(tx_x, zeros_z, dx, dz) + fc.divergence(zeros_x, tx_z, dx, dz)
                        + rho * eps_n * ux_n / dt + inflow_rate * inlet.u_x)
            source_z = (-grad_pz + fc.divergence(tz_x, zeros_z, dx, dz) + fc.divergence(zeros_x, tz_z, dx, dz)
                        + rho * eps_n * uz_n / dt + inflow_rate * inlet.u_z)
            if effects.has_gravity:
                source_x = source_x + rho * eps * gravity_x
                source_z = source_z + rho * eps * gravity_z
            diagonal_z = momentum_diagonal
            if slip is not None:
                # the partial-slip wall shear G u_P, implicit, on the wall cells
                diagonal_z = momentum_diagonal.copy()
                for column, conductance in zip((0, -1), self.wall_conductance(slip, mu)):
                    diagonal_z[:, column] += conductance / dx
            ux = self._solve("u_x", Equation(momentum_diagonal, source_x, interior_x, interior_z,
                                             normal_xf, mu_zf), ux)
            uz = self._solve("u_z", Equation(diagonal_z, source_z, interior_x, interior_z,
                                             mu_xf, normal_zf), uz)
            guard_velocity("u_x", ux, inlet_speed)
            guard_velocity("u_z", uz, inlet_speed)

            # ---- mass, implicit in eps, the pressure acting through the correction
            inverse_diagonal = 1.0 / self._momentum_diagonal_estimate(eps_n, mu, dt, ux, uz, eps)
            ux_f, uz_f = self.velocity_faces(ux, uz, p, p_outlet, inverse_diagonal)
            slope = self.pressure_slope(eps, theta)
            # Theta follows a compression (3/2 rho eps dTh = (p/eps) deps), so the
            # kinetic pressure a change of eps brings is the adiabatic one, not the
            # isothermal (the frictional pressure does not depend on Theta)
            p_now = self.kinetic_collisional_pressure(eps, theta)
            slope = slope + (p_now / theta) * 2.0 * p_now / (3.0 * rho * np.maximum(eps, 1e-6) ** 2)
            if simplec:
                correction_inverse = 1.0 / self._momentum_diagonal_estimate(eps_n, mu, dt, ux, uz, eps,
                                                                            neighbours=False)
            else:
                correction_inverse = inverse_diagonal
            d_x = rho * fc.x_face_average(correction_inverse) * fc.x_face_average(eps * slope)
            d_z = rho * fc.z_face_average(correction_inverse) * fc.z_face_average(eps * slope)
            d_x[:, 0] = d_x[:, -1] = 0.0
            d_z[0] = d_z[-1] = 0.0
            mass_diagonal = np.full_like(eps, rho / dt)
            mass_diagonal[-1] += rho * uz_f[-1] / dz
            explicit_correction = fc.divergence(d_x * fc.x_face_difference(eps, dx),
                                                d_z * fc.z_face_difference(eps, dz), dx, dz)
            mass_source = rho * eps_n / dt - explicit_correction
            mass_source[0] += inlet_flux / dz
            eps_new = self._solve("eps_s", Equation(mass_diagonal, mass_source, rho * fc.interior_x(ux_f),
                                                    rho * fc.interior_z(uz_f), d_x, d_z), eps)
            guard_packing(eps_new, material.eps_max, scene.x_centres, scene.z_centres)
            eps_new = clip_solid_fraction(eps_new, material.eps_max, counters)
            # the velocity follows the pressure change that the eps correction implies
            shift = slope * (eps_new - eps)
            shift_x, shift_z = fc.gradient(fc.x_face_average(shift), fc.z_face_average(shift), dx, dz)
            ux = ux - correction_inverse * shift_x
            uz = uz - correction_inverse * shift_z
            eps = eps_new

            # ---- granular energy, implicit in Theta; the frictional stress does no
            # work on it (cfd.closures.frictional_viscosity)
            mu_heat = closures.shear_viscosity(eps, theta, material)
            lam = closures.bulk_viscosity(eps, theta, material) if effects.bulk_viscosity else np.zeros_like(eps)
            p_hat = self.kinetic_collisional_pressure(eps, theta) / theta
            p = self.pressure(eps, theta)
            ux_f, uz_f = self.velocity_faces(ux, uz, p, self.outlet_pressure(p, eps, theta), inverse_diagonal)
            flux_x, flux_z = self.mass_fluxes(eps, ux_f, uz_f)
            interior_x, interior_z = fc.interior_x(flux_x), fc.interior_z(flux_z)
            div_interior = fc.divergence(interior_x, interior_z, dx, dz)
            div_u = fc.divergence(ux_f, uz_f, dx, dz)
            slip = self.wall_slip(eps, theta)
            wall_uz = self.wall_velocity(uz, slip, mu)
            dux_dx, dux_dz = self._velocity_gradient(ux, inlet.u_x, wall=0.0)
            duz_dx, duz_dz = self._velocity_gradient(uz, inlet.u_z, wall=wall_uz)
            heating = (mu_heat * (2.0 * dux_dx ** 2 + 2.0 * duz_dz ** 2 + (dux_dz + duz_dx) ** 2)
                       + (lam - 2.0 / 3.0 * mu_heat) * (dux_dx + duz_dz) ** 2)
            heating = np.maximum(heating, 0.0)
            energy_diagonal = 1.5 * (rho * eps_n / dt - div_interior + inflow_rate)
            energy_diagonal = energy_diagonal + p_hat * np.maximum(div_u, 0.0)
            energy_source = (1.5 * rho * eps_n * theta_n / dt + 1.5 * inflow_rate * inlet.theta_s
                             + p_hat * np.maximum(-div_u, 0.0) * theta)
            dissipated = closures.dissipation(eps, theta, material) if effects.dissipation else 0.0 * theta
            if self.wall_energy_flux:
                heating, dissipated = self._add_wall_energy_flux(heating, dissipated, eps, theta, slip, wall_uz)
            sink_diagonal, sink_source = linearise_energy_sources(heating, dissipated, theta, energy_diagonal)
            if effects.conduction:
                k = closures.conductivity(eps, theta, material)
                k_x, k_z = fc.x_face_average(k), fc.z_face_average(k)
            else:
                k_x = k_z = None
            theta = self._solve("theta_s", Equation(energy_diagonal + sink_diagonal, energy_source + sink_source,
                                                    1.5 * interior_x, 1.5 * interior_z, k_x, k_z), theta)
            theta = floor_granular_temperature(theta, counters)
            if relax_theta < 1.0:
                theta = previous["theta_s"] + relax_theta * (theta - previous["theta_s"])

            new = {"eps_s": eps, "u_x": ux, "u_z": uz, "theta_s": theta}
            changes = {k: _relative_change(new[k], previous[k], self._scale_floor[k]) for k in PRIMARY}
            change = max(changes.values())
            counters["sweeps_total"] += 1
            if sweep >= MIN_SWEEPS and change < tolerance:
                self.last_outlet_flux = float(np.sum(flux_z[-1]) * dx)
                return new, sweep, change
            rising = rising + 1 if change > last_change else 0
            if sweep >= DIVERGENCE_SWEEPS and rising >= 2 and change > DIVERGENCE_FACTOR * tolerance:
                # sweep-to-sweep changes grew twice in a row: this step will not
                # converge; stop now instead of spending the remaining sweeps
                raise StepTrip(max(changes, key=changes.get),
                               f"sweeps diverge (change {last_change:.3g} -> {change:.3g} at sweep {sweep})")
            last_change = change
        raise StepTrip(max(changes, key=changes.get),
                       f"sweeps did not converge in {max_sweeps} (last relative change {change:.3g})")

    def _add_wall_energy_flux(self, heating, dissipated, eps, theta, slip, wall_uz):
        """The Johnson-Jackson wall flux into the wall cells, per volume, added to the
        heating (the slip work C u_w^2, C ~ Theta^0.5) and to the dissipation (the wall
        collisions D_w ~ Theta^1.5), whose powers of Theta are those of the viscous
        heating and of gamma_s: :func:`linearise_energy_sources` then linearises them by
        Newton with the same positivity guard (lagged, the slip heating made the sweeps
        converge at the Picard rate 1/2, measured on stability_hopper_like)."""
        heating, dissipated = heating.copy(), dissipated + np.zeros_like(theta)
        material = self.scene.material
        for side, column in enumerate((0, -1)):
            if slip is not None:
                heating[:, column] += slip[side] * wall_uz[side] ** 2 / self.dx
            dissipated[:, column] += closures.wall_dissipation(eps[:, column], theta[:, column], material) / self.dx
        return heating, dissipated

    def _momentum_diagonal_estimate(self, eps_n, mu, dt, ux, uz, eps, neighbours=True):
        """a_P / V of the momentum equations (kg m-3 s-1): transient, convective and
        viscous parts; it sets the strength of Rhie-Chow and of the eps correction,
        not the converged solution's equations. With ``neighbours=False`` the viscous
        part is SIMPLEC's a_P - sum a_nb: the coupling to the neighbouring cells
        cancels, and what stays is that to the walls and to the inlet's fixed velocity."""
        rho, dx, dz = self.rho, self.dx, self.dz
        ux_f = fc.x_face_average(ux, wall_value=0.0)
        uz_f = fc.z_face_average(uz, inlet_value=self.scene.inlet.u_z)
        eps_xf, eps_zf = fc.x_face_average(eps), fc.z_face_average(eps, inlet_value=self.scene.inlet.eps_s)
        fx = rho * eps_xf * np.abs(ux_f)
        fz = rho * eps_zf * np.abs(uz_f)
        convective = 0.5 * ((fx[:, 1:] + fx[:, :-1]) / dx + (fz[1:] + fz[:-1]) / dz)
        mu_xf, mu_zf = fc.x_face_average(mu), fc.z_face_average(mu)
        if neighbours:
            viscous = (mu_xf[:, 1:] + mu_xf[:, :-1]) / dx ** 2 + (mu_zf[1:] + mu_zf[:-1]) / dz ** 2
        else:
            viscous = np.zeros_like(mu)
            viscous[:, 0] += mu_xf[:, 0] / dx ** 2
            viscous[:, -1] += mu_xf[:, -1] / dx ** 2
            viscous[0] += mu_zf[0] / dz ** 2
        viscous[:, 0] += mu[:, 0] / dx ** 2  # the wall face sits half a cell away
        viscous[:, -1] += mu[:, -1] / dx ** 2
        return rho * eps_n / dt + convective + viscous + 1e-12

    def _velocity_gradient(self, u, inlet_value, wall):
        """Cell gradient (d/dx, d/dz) of a velocity component with its boundary values."""
        return fc.gradient(fc.x_face_average(u, wall_value=wall),
                           fc.z_face_average(u, inlet_value=inlet_value), self.dx, self.dz)


def _z_face_cross(cell: np.ndarray) -> np.ndarray:
    """A tangential derivative on z-faces: mean inside, zero at the uniform inlet, the
    cell value at the outlet."""
    return fc.z_face_average(cell, inlet_value=0.0)


def _relative_change(new: np.ndarray, old: np.ndarray, floor: float) -> float:
    """RMS sweep-to-sweep change over the RMS value (or ``floor``, whichever is larger)."""
    scale = max(float(np.sqrt(np.mean(new * new))), floor)
    return float(np.sqrt(np.mean((new - old) ** 2))) / scale


# --------------------------------------------------------------------------- driver

def run(
    scene: Scene,
    state: SolverState | None = None,
    checkpoint: Callable[[SolverState], None] | None = None,
    progress: Callable[[dict], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    backend: str = "direct",
) -> SolverResult:
    """Integrate ``scene`` from ``state`` (or from :func:`initial_state`) to
    ``scene.time.end`` and average over its window.

    Raises :class:`SolverFailure` (scene, time, variable, why) when a step fails even
    at ``dt_min``.
    """
    with single_threaded_blas():
        return _integrate(scene, state, checkpoint, progress, clock, backend)


def _integrate(scene, state, checkpoint, progress, clock, backend) -> SolverResult:
    solver = KTGFSolver(scene, backend=backend)
    if state is None:
        state = initial_state(scene)
    state = state.copy()
    window = scene.time
    settings = scene.solver
    started = clock()
    wall_before = state.counters.get("wall_s", 0.0)
    last_checkpoint = started
    end = window.end
    while state.t < end - 1e-12 * max(end, 1.0):
        dt = _step_to_milestone(state.t, min(state.dt, settings.dt_max), window)
        # the step the run really started with: dt_initial, never replaced silently
        state.counters.setdefault("dt_first_attempt", dt)
        try:
            fields, sweeps, change = solver.advance(state.fields, dt, state.counters)
        except StepTrip as trip:
            state.counters["steps_rejected"] += 1
            if dt * DT_CUT < settings.dt_min:
                message = (f"scene {scene.name}: at t = {state.t:.6g} s, variable {trip.variable}: "
                           f"{trip.reason}; the step could not be cut below dt_min = {settings.dt_min:g} s")
                limit = climb_limit(scene)
                if limit is not None:
                    raise PhysicalJam(f"{message}. A physical stop, not a numerical one: {limit}") from None
                raise SolverFailure(message) from None
            state.dt = dt * DT_CUT
            state.counters["dt_ceiling"] = CEILING_FRACTION * dt
            state.counters["ceiling_steps"] = 0
            if progress is not None:
                progress({"t": state.t, "dt": dt, "rejected": str(trip), "step": state.step, "end": end})
            continue
        state.t += dt
        state.step += 1
        state.fields = fields
        counters = state.counters
        counters["dt_min_used"] = min(counters["dt_min_used"], dt)
        counters["dt_max_used"] = max(counters["dt_max_used"], dt)
        counters["outlet_flux"] = solver.last_outlet_flux
        if window.average_start - 1e-12 <= state.t - dt and state.t <= window.average_end + 1e-12:
            _accumulate(state, dt, solver.last_outlet_flux)
        state.dt = next_step(state.dt, dt, sweeps, counters, settings.dt_max)
        counters["wall_s"] = wall_before + (clock() - started)
        if progress is not None:
            progress({"t": state.t, "dt": dt, "sweeps": sweeps, "change": change,
                      "step": state.step, "end": end})
        now = clock()
        if checkpoint is not None and now - last_checkpoint >= settings.checkpoint_seconds:
            checkpoint(state.copy())
            last_checkpoint = now
    state.counters["wall_s"] = wall_before + (clock() - started)
    return _result(scene, solver, state)


def next_step(planned: float, taken: float, sweeps: int, counters: dict, dt_max: float) -> float:
    """The adaptive step: grow by DT_GROWTH after a step that converged within
    EASY_SWEEPS sweeps, but stay under the ceiling left by the last rejected step
    (CEILING_FRACTION of it), which itself grows by CEILING_GROWTH after
    CEILING_RELEASE_STEPS easy steps at it, so dt neither oscillates across the limit
    nor stays below it for good. A step shortened to land on a milestone keeps the
    planned size."""
    if taken < planned * 0.999:
        return planned
    ceiling = counters.get("dt_ceiling", np.inf)
    if sweeps <= EASY_SWEEPS:
        if taken >= ceiling * 0.999:
            counters["ceiling_steps"] = counters.get("ceiling_steps", 0) + 1
            if counters["ceiling_steps"] >= CEILING_RELEASE_STEPS:
                counters["dt_ceiling"] = ceiling * CEILING_GROWTH
                counters["ceiling_steps"] = 0
        planned = min(taken * DT_GROWTH, counters.get("dt_ceiling", np.inf))
    return min(planned, dt_max)


def _step_to_milestone(t: float, dt: float, window) -> float:
    """Shorten ``dt`` so that steps land on the window's start and end and the run's end."""
    for milestone in (window.average_start, window.average_end, window.end):
        if t < milestone - 1e-12 and t + dt > milestone:
            return milestone - t
    return dt


def _accumulate(state: SolverState, dt: float, outlet_flux: float) -> None:
    for name, values in state.fields.items():
        if name not in state.sums:
            state.sums[name] = np.zeros_like(values)
            state.squares[name] = np.zeros_like(values)
        state.sums[name] += dt * values
        state.squares[name] += dt * values * values
    state.weight += dt
    state.samples += 1
    state.outflow_sum += dt * outlet_flux


def _result(scene: Scene, solver: KTGFSolver, state: SolverState) -> SolverResult:
    if state.weight <= 0.0:
        raise SolverFailure(f"scene {scene.name}: no step fell inside the averaging window")
    mean = {k: state.sums[k] / state.weight for k in PRIMARY}
    std = {k: np.sqrt(np.maximum(state.squares[k] / state.weight - mean[k] ** 2, 0.0)) for k in PRIMARY}
    inlet = scene.inlet
    mass_in = scene.material.particle_density * inlet.eps_s * inlet.u_z * scene.geometry.width
    return SolverResult(
        mean=mean, std=std, samples=state.samples, state=state, terms=solver.terms,
        mass_in=mass_in, mass_out_final=float(state.counters.get("outlet_flux", np.nan)),
        mass_out_mean=state.outflow_sum / state.weight,
    )
