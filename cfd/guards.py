"""The solver's stability guards: named functions that raise a :class:`StepTrip` (the
step is cut and retried) or clamp with a count, never a silent fix (STYLE.md)."""

from __future__ import annotations

import numpy as np

from cfd.scene import Scene

#: Lower bound of Theta_s (m2 s-2) kept by :func:`floor_granular_temperature`.
THETA_FLOOR = 1.0e-14
#: Upper bound of eps_s / eps_max kept by :func:`clip_solid_fraction`.
EPS_RATIO_CEILING = 0.995
#: A velocity this many times the inlet speed (plus 1 m/s) trips :func:`guard_velocity`.
VELOCITY_TRIP_FACTOR = 20.0


class StepTrip(Exception):
    """A guard refused the current sweep; the step is cut and retried."""

    def __init__(self, variable: str, reason: str):
        super().__init__(f"{variable}: {reason}")
        self.variable, self.reason = variable, reason


def guard_finite(name: str, values: np.ndarray) -> None:
    """Trip when a solve returned NaN or inf."""
    if not np.all(np.isfinite(values)):
        raise StepTrip(name, f"{np.count_nonzero(~np.isfinite(values))} non-finite values after the solve")


def clip_solid_fraction(eps_s: np.ndarray, eps_max: float, counters: dict) -> np.ndarray:
    """Keep 0 <= eps_s <= EPS_RATIO_CEILING eps_max; every clipped cell is counted."""
    low = eps_s < 0.0
    ceiling = EPS_RATIO_CEILING * eps_max
    high = eps_s > ceiling
    counters["clip_eps_low"] += int(np.count_nonzero(low))
    counters["clip_eps_high"] += int(np.count_nonzero(high))
    return np.clip(eps_s, 0.0, ceiling)


def floor_granular_temperature(theta_s: np.ndarray, counters: dict) -> np.ndarray:
    """Keep Theta_s >= THETA_FLOOR; every clipped cell is counted."""
    low = theta_s < THETA_FLOOR
    counters["clip_theta_low"] += int(np.count_nonzero(low))
    return np.maximum(theta_s, THETA_FLOOR)


def guard_velocity(name: str, velocity: np.ndarray, inlet_speed: float) -> None:
    """Trip when a velocity component runs away (a diverging step, not a flow)."""
    limit = VELOCITY_TRIP_FACTOR * inlet_speed + 1.0
    peak = float(np.max(np.abs(velocity)))
    if peak > limit:
        raise StepTrip(name, f"|{name}| reached {peak:.3g} m/s, above the guard {limit:.3g} m/s")


def guard_packing(eps_s: np.ndarray, eps_max: float, x: np.ndarray, z: np.ndarray) -> None:
    """Trip when the solve put cells at or past the packing ceiling EPS_RATIO_CEILING
    eps_max (g0 ~ 600 there): the step was too long, or the scene compacts beyond what
    the kinetic-collisional closures can carry, and a dt cut decides which. Clipping
    there instead would let a jammed flow pass as a converged one."""
    ceiling = EPS_RATIO_CEILING * eps_max
    peak = float(np.max(eps_s))
    if peak >= ceiling:
        row, column = np.unravel_index(int(np.argmax(eps_s)), eps_s.shape)
        raise StepTrip("eps_s", f"reached {peak:.4f} at x = {x[column]:.4g} m, z = {z[row]:.4g} m, at or "
                                f"above the packing ceiling {ceiling:.4f} ({EPS_RATIO_CEILING} eps_max)")


def linearise_energy_sources(heating: np.ndarray, dissipated: np.ndarray, theta: np.ndarray,
                              base_diagonal: np.ndarray):
    """Newton linearisation of the net sink S = gamma_s - tau:grad u about Theta*.

    At fixed eps and u, gamma ~ Theta^1.5 and the heating ~ mu_s ~ Theta^0.5, so
    S' = (1.5 gamma* - 0.5 H*) / Theta*. The implicit coefficient is S', but never
    below -0.5 ``base_diagonal`` (the transient, convective and pressure-work part of
    the diagonal), and the source is H* - gamma* + S' Theta* >= 0.5 (H* + gamma*).
    So the diagonal stays dominant and the source non-negative: Theta stays positive,
    and the sweeps converge near quadratically instead of halving the error each
    sweep (the Picard rate of Theta = a Theta^0.5).
    Returns (implicit coefficient, explicit source), W m-3 per (m2 s-2) and W m-3.
    """
    slope = (1.5 * dissipated - 0.5 * heating) / theta
    slope = np.maximum(slope, -0.5 * base_diagonal)
    source = heating - dissipated + slope * theta
    return slope, np.maximum(source, 0.0)


def climb_limit(scene: Scene) -> str | None:
    """Why the scene's flow cannot reach the outlet, when gravity forbids it: solids
    entering at u_in against gravity g rise at most u_in^2 / (2 g) ballistically, and
    when that is short of the channel they fall back and pile up at the inlet. None
    when gravity does not oppose the flow or the climb clears the channel."""
    g_against = -scene.effects.gravity[1]
    if g_against <= 0.0:
        return None
    climb = scene.inlet.u_z ** 2 / (2.0 * g_against)
    if climb >= scene.geometry.height:
        return None
    return (f"solids entering at u_z = {scene.inlet.u_z:g} m/s against gravity {g_against:g} m s-2 climb "
            f"at most u^2 / 2g = {climb:.3g} m, short of the channel height {scene.geometry.height:g} m, "
            f"so they fall back and pile up at the inlet")
