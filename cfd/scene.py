"""Scenes: one frozen, validated description of a granular-flow case.

A scene is a TOML file (SPEC section 2) with the tables ``[geometry]``, ``[grid]``,
``[material]``, ``[inlet]``, ``[walls]``, ``[time]``, ``[solver]`` and ``[effects]``,
and optionally ``[friction]`` (the parameters of ``effects.frictional_stress``) and
``[expect]`` (the outcome a case is known to have, which the stability suite asserts).
All quantities are SI: metres, seconds, kg m-3, m s-1, m2 s-2.

Coordinates: ``x`` in [-width/2, width/2] across the channel, ``z`` in [0, height]
along it, the inlet at z = 0 and the outlet at z = height. Cell centres are
``x_i = -width/2 + (i + 1/2) dx`` and ``z_j = (j + 1/2) dz``.

The file format lives only in :func:`load_scene`; everything downstream sees the
frozen :class:`Scene` and its parts. Every check raises :class:`cfd.errors.BadInput`
with one line naming the file, the key and the problem.
"""

from __future__ import annotations

import dataclasses
import hashlib
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from cfd.errors import BadInput
from cfd.faces import CONVECTION_SCHEMES
from cfd.linear import REUSE_TOLERANCE

SCENE_PACKAGE = "cfd.scenes"
#: The solids-fraction correction's coefficient (:class:`SolverSettings`).
CORRECTIONS = ("simple", "simplec")


@dataclass(frozen=True)
class Geometry:
    """2D planar channel: ``width`` across (x), ``height`` along the flow (z), in m."""

    width: float
    height: float


@dataclass(frozen=True)
class Grid:
    """Uniform cell counts across (``nx``) and along (``nz``) the channel."""

    nx: int
    nz: int


@dataclass(frozen=True)
class Material:
    """Particle properties of the Lun et al. (1984) closures (paper eqs. 5-14).

    ``particle_diameter`` d_p (m), ``particle_density`` rho_s (kg m-3),
    ``restitution`` e (particle-particle), ``wall_restitution`` e_w (particle-wall),
    ``eps_max`` the packing limit of g0 (paper eq. 14).
    """

    particle_diameter: float
    particle_density: float
    restitution: float
    wall_restitution: float
    eps_max: float = 0.63


@dataclass(frozen=True)
class Inlet:
    """Uniform inlet state at z = 0: solid fraction, axial velocity (m s-1), Theta (m2 s-2)."""

    eps_s: float
    u_z: float
    theta_s: float
    u_x: float = 0.0


@dataclass(frozen=True)
class Walls:
    """Wall conditions at x = +-width/2.

    ``velocity``: "no-slip" (u = 0), "free-slip" (u_x = 0, zero shear) or
    "johnson-jackson" (u_x = 0 and the partial-slip shear stress of Johnson and
    Jackson 1987, set by ``specularity``, the fraction of collisions that transfer
    tangential momentum: 0 is free slip, and no slip is its limit as the wall
    coefficient grows). ``theta``: "adiabatic" (zero normal gradient of Theta_s) or
    "johnson-jackson" (the granular-energy flux of Johnson and Jackson 1987: heating by
    the slip, dissipation by inelastic wall collisions with ``material.wall_restitution``).
    See :func:`cfd.closures.wall_slip_coefficient` and :func:`cfd.closures.wall_dissipation`.
    """

    velocity: str = "no-slip"
    theta: str = "adiabatic"
    specularity: float = 0.0


@dataclass(frozen=True)
class TimeWindow:
    """Integrate t = 0 .. ``end`` (s); average over [``average_start``, ``average_end``]."""

    end: float
    average_start: float
    average_end: float


@dataclass(frozen=True)
class SolverSettings:
    """Numerical settings of the transient FiPy solver (no physics here).

    ``dt_initial``/``dt_min``/``dt_max`` bound the adaptive step (s), ``tolerance`` is
    the relative sweep-to-sweep change at which a step counts as converged,
    ``max_sweeps`` the sweeps allowed before a step is cut and retried,
    ``checkpoint_seconds`` the wall time between checkpoints, ``convection`` the
    face-value rule of every convected quantity (:data:`cfd.faces.CONVECTION_SCHEMES`:
    "upwind", first order, the limited second-order "van_leer", "minmod", "mc", or
    "koren", limited and third order where smooth),
    ``theta_relaxation`` the fraction of each sweep's change of Theta_s that is kept
    (1: none). Dense, shear-heated wall cells next to the inlet can make Theta_s
    oscillate from sweep to sweep (an odd-even mode along the wall that decays by
    about 0.9 a sweep, measured on stability_dense_inlet at t = 0.5 s); 0.7 makes
    it converge in 3 sweeps there. Only scenes that measured the need set it.
    ``linear_tolerance`` the relative residual to which the direct backend takes each
    linear solve that reuses earlier LU factors (:data:`cfd.linear.REUSE_TOLERANCE`
    by default; the FiPy backend solves by LU); 1e-6 moves the fields far less than
    the sweep tolerance and saves about 40 % of the time (docs/cfd.md#linear-tolerance).
    ``correction`` the coefficient d = V / a of the solids-fraction correction (and
    of the velocity shift that follows it), :data:`CORRECTIONS`: "simple" takes the
    whole momentum diagonal a_P, "simplec" subtracts the neighbours' viscous sum a_nb
    (SIMPLEC, Van Doormaal and Raithby 1984; the transient, convective and wall parts
    stay), which drops the interior viscous part: where Schaeffer's viscosity is
    large, the SIMPLE d is so small that the correction hardly moves the bed and the
    sweeps converge only at short steps. Either way Rhie-Chow keeps the SIMPLE d, so
    the converged step solves the same discrete equations; only the sweeps differ.
    """

    dt_initial: float = 1e-3
    dt_min: float = 1e-6
    dt_max: float = 5e-2
    tolerance: float = 1e-4
    max_sweeps: int = 8
    checkpoint_seconds: float = 120.0
    convection: str = "upwind"
    theta_relaxation: float = 1.0
    linear_tolerance: float = REUSE_TOLERANCE
    correction: str = "simple"


@dataclass(frozen=True)
class Friction:
    """The frictional (plastic) stress of dense regions, used when
    ``effects.frictional_stress`` is on (:func:`cfd.closures.frictional_pressure`,
    :func:`cfd.closures.frictional_viscosity`).

    ``model``: the plastic pressure, "johnson-jackson" (Johnson, Jackson and Pollack
    1990: Fr (eps - eps_min)^2 / (eps_max - eps)^5, Fr = 0.05 Pa, which diverges at
    packing) or "schaeffer" (MFIX's and OpenFOAM's Schaeffer model: 1e24 Pa
    (eps - eps_min)^10); the viscosity is Schaeffer's (1987) in both.
    ``angle``: the angle of internal friction phi (degrees). ``eps_min``: the solid
    fraction where friction sets in. ``viscosity_max``: the frictional viscosity's
    ceiling (Pa s), reached where the flow does not shear.
    """

    model: str = "johnson-jackson"
    angle: float = 28.5
    eps_min: float = 0.5
    viscosity_max: float = 1.0e3


@dataclass(frozen=True)
class Expect:
    """What a case is known to do, stated by the scene and asserted by the stability
    suite: ``outcome`` "finishes" (a bounded, valid field at ``time.end``) or "jams"
    (a :class:`cfd.errors.PhysicalJam`, and no file); ``reason`` says why."""

    outcome: str = ""
    reason: str = ""


@dataclass(frozen=True)
class Effects:
    """Which physical terms the scene switches on; both the solver and the PINN
    residual assemble only these.

    ``gravity``: (g_x, g_z) in m s-2 (zero vector: off). ``collisional_stress``:
    the collisional pressure p_col (paper eq. 7). ``bulk_viscosity``: the
    lambda_s (div u) I part of the stress (paper eq. 3, eq. 9). ``conduction``: the
    div(k_s grad Theta) flux (paper eqs. 10-11). ``dissipation``: the collisional
    sink gamma_s (paper eq. 12). ``frictional_stress``: the plastic pressure and
    viscosity of :class:`Friction`, added to the kinetic-collisional stress (not in
    the paper; for dense cases).
    """

    gravity: tuple[float, float] = (0.0, 0.0)
    collisional_stress: bool = True
    bulk_viscosity: bool = True
    conduction: bool = True
    dissipation: bool = True
    frictional_stress: bool = False

    @property
    def has_gravity(self) -> bool:
        return any(component != 0.0 for component in self.gravity)

    def names(self) -> list[str]:
        """The effects that are on, in a fixed order."""
        on = [f.name for f in dataclasses.fields(self) if f.name != "gravity" and getattr(self, f.name)]
        return (["gravity"] if self.has_gravity else []) + on


@dataclass(frozen=True)
class Scene:
    """One granular-flow case; see the module docstring for the coordinates."""

    name: str
    description: str
    geometry: Geometry
    grid: Grid
    material: Material
    inlet: Inlet
    walls: Walls
    time: TimeWindow
    solver: SolverSettings
    effects: Effects
    friction: Friction = field(default_factory=Friction)
    expect: Expect = field(default_factory=Expect)
    source_text: str = field(default="", repr=False, compare=False)

    @property
    def dx(self) -> float:
        return self.geometry.width / self.grid.nx

    @property
    def dz(self) -> float:
        return self.geometry.height / self.grid.nz

    @property
    def x_centres(self) -> np.ndarray:
        """Cell-centre x (m), strictly increasing, symmetric about 0."""
        return -0.5 * self.geometry.width + (np.arange(self.grid.nx) + 0.5) * self.dx

    @property
    def z_centres(self) -> np.ndarray:
        """Cell-centre z (m), strictly increasing from the inlet."""
        return (np.arange(self.grid.nz) + 0.5) * self.dz

    @property
    def content_hash(self) -> str:
        """SHA-256 of the scene's TOML text: the provenance key of everything made from it."""
        return hashlib.sha256(self.source_text.encode("utf-8")).hexdigest()


_TABLES: dict[str, type] = {
    "geometry": Geometry,
    "grid": Grid,
    "material": Material,
    "inlet": Inlet,
    "walls": Walls,
    "time": TimeWindow,
    "solver": SolverSettings,
    "effects": Effects,
    "friction": Friction,
    "expect": Expect,
}
_OPTIONAL_TABLES = {"walls", "solver", "effects", "friction", "expect"}
_WALL_VELOCITY = ("no-slip", "free-slip", "johnson-jackson")
_WALL_THETA = ("adiabatic", "johnson-jackson")
FRICTION_MODELS = ("johnson-jackson", "schaeffer")
OUTCOMES = ("finishes", "jams")


def builtin_scene_names() -> list[str]:
    """Names of the scenes shipped in ``cfd/scenes``."""
    return sorted(
        entry.name[: -len(".toml")]
        for entry in resources.files(SCENE_PACKAGE).iterdir()
        if entry.name.endswith(".toml")
    )


def resolve_scene_path(name_or_path: str | Path) -> Path:
    """A built-in scene name, or a path to a TOML file, to the file's path."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        if not candidate.is_file():
            raise BadInput(f"{candidate}: scene file not found")
        return candidate
    builtin = resources.files(SCENE_PACKAGE) / f"{name_or_path}.toml"
    if not builtin.is_file():
        known = ", ".join(builtin_scene_names())
        raise BadInput(f"{name_or_path}: unknown scene (built-in scenes: {known}; or give a .toml path)")
    return Path(str(builtin))


def load_scene(name_or_path: str | Path) -> Scene:
    """Load and validate a scene from a built-in name or a TOML path."""
    path = resolve_scene_path(name_or_path)
    text = path.read_text(encoding="utf-8")
    return parse_scene(text, origin=str(path), default_name=path.stem)


def parse_scene(text: str, origin: str = "<scene>", default_name: str = "scene") -> Scene:
    """Build a :class:`Scene` from TOML text; ``origin`` names it in error messages."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise BadInput(f"{origin}: not valid TOML ({error})") from None

    top_level = {"name", "description", *_TABLES}
    for key in raw:
        if key not in top_level:
            raise BadInput(f"{origin}: unknown key '{key}' (expected one of {sorted(top_level)})")
    parts: dict[str, Any] = {}
    for table, cls in _TABLES.items():
        if table not in raw:
            if table in _OPTIONAL_TABLES:
                parts[table] = cls()
                continue
            raise BadInput(f"{origin}: missing table [{table}]")
        if not isinstance(raw[table], dict):
            raise BadInput(f"{origin}: '{table}' must be a table")
        parts[table] = _build(cls, raw[table], origin, table)

    name = raw.get("name", default_name)
    description = raw.get("description", "")
    for key, value in (("name", name), ("description", description)):
        if not isinstance(value, str):
            raise BadInput(f"{origin}: '{key}' must be a string, got {type(value).__name__}")
    scene = Scene(name=name, description=description, source_text=text, **parts)
    _validate(scene, origin)
    return scene


def _build(cls: type, table: dict[str, Any], origin: str, table_name: str):
    """One dataclass from one TOML table: no unknown keys, types as declared."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, value in table.items():
        where = f"{table_name}.{key}"
        if key not in fields:
            raise BadInput(f"{origin}: unknown key '{where}' (expected one of {sorted(fields)})")
        values[key] = _coerce(value, fields[key].type, origin, where)
    missing = [
        name for name, f in fields.items()
        if name not in values and f.default is dataclasses.MISSING
    ]
    if missing:
        raise BadInput(f"{origin}: missing key '{table_name}.{missing[0]}'")
    return cls(**values)


def _coerce(value: Any, declared: str, origin: str, where: str) -> Any:
    """Check one TOML value against the field's declared type (a string annotation)."""
    def wrong(expected: str) -> BadInput:
        return BadInput(f"{origin}: '{where}' must be {expected}, got {value!r}")

    if declared == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong("a number")
        if not np.isfinite(value):
            raise wrong("a finite number")
        return float(value)
    if declared == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong("an integer")
        return value
    if declared == "bool":
        if not isinstance(value, bool):
            raise wrong("true or false")
        return value
    if declared == "str":
        if not isinstance(value, str):
            raise wrong("a string")
        return value
    if declared == "tuple[float, float]":
        if (
            not isinstance(value, list) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
        ):
            raise wrong("a pair of numbers [x, z]")
        return (float(value[0]), float(value[1]))
    raise AssertionError(f"scene field {where} has an unsupported type {declared}")


def _validate(scene: Scene, origin: str) -> None:
    """Physical and numerical admissibility; the first problem found is reported."""
    def fail(key: str, problem: str) -> None:
        raise BadInput(f"{origin}: '{key}' {problem}")

    positive = {
        "geometry.width": scene.geometry.width,
        "geometry.height": scene.geometry.height,
        "grid.nx": scene.grid.nx,
        "grid.nz": scene.grid.nz,
        "material.particle_diameter": scene.material.particle_diameter,
        "material.particle_density": scene.material.particle_density,
        "material.eps_max": scene.material.eps_max,
        "inlet.eps_s": scene.inlet.eps_s,
        "inlet.theta_s": scene.inlet.theta_s,
        "time.end": scene.time.end,
        "solver.dt_initial": scene.solver.dt_initial,
        "solver.dt_min": scene.solver.dt_min,
        "solver.dt_max": scene.solver.dt_max,
        "solver.tolerance": scene.solver.tolerance,
        "solver.max_sweeps": scene.solver.max_sweeps,
        "solver.checkpoint_seconds": scene.solver.checkpoint_seconds,
    }
    for key, value in positive.items():
        if not value > 0:
            fail(key, f"must be positive, got {value}")
    if scene.grid.nx < 2 or scene.grid.nz < 2:
        fail("grid", f"needs at least 2 cells each way, got {scene.grid.nx} x {scene.grid.nz}")
    if scene.grid.nx % 2:
        fail("grid.nx", f"must be even so that cell centres are symmetric about x = 0, got {scene.grid.nx}")
    material = scene.material
    if material.eps_max >= 1.0:
        fail("material.eps_max", f"must be below 1, got {material.eps_max}")
    for key, value in (("material.restitution", material.restitution),
                       ("material.wall_restitution", material.wall_restitution)):
        if not 0.0 < value <= 1.0:
            fail(key, f"must lie in (0, 1], got {value}")
    if scene.inlet.eps_s >= material.eps_max:
        fail("inlet.eps_s", f"must lie below eps_max = {material.eps_max}, got {scene.inlet.eps_s}")
    if scene.inlet.u_z <= 0.0:
        fail("inlet.u_z", f"must be positive (flow enters at z = 0), got {scene.inlet.u_z}")
    if scene.walls.velocity not in _WALL_VELOCITY:
        fail("walls.velocity", f"must be one of {list(_WALL_VELOCITY)}, got {scene.walls.velocity!r}")
    if scene.walls.theta not in _WALL_THETA:
        fail("walls.theta", f"must be one of {list(_WALL_THETA)}, got {scene.walls.theta!r}")
    if not 0.0 <= scene.walls.specularity <= 1.0:
        fail("walls.specularity", f"must lie in [0, 1], got {scene.walls.specularity}")
    friction = scene.friction
    if friction.model not in FRICTION_MODELS:
        fail("friction.model", f"must be one of {list(FRICTION_MODELS)}, got {friction.model!r}")
    if not 0.0 < friction.angle < 90.0:
        fail("friction.angle", f"must lie in (0, 90) degrees, got {friction.angle}")
    if not 0.0 < friction.eps_min < material.eps_max:
        fail("friction.eps_min", f"must lie in (0, eps_max = {material.eps_max}), got {friction.eps_min}")
    if not friction.viscosity_max > 0.0:
        fail("friction.viscosity_max", f"must be positive, got {friction.viscosity_max}")
    if scene.expect.outcome and scene.expect.outcome not in OUTCOMES:
        fail("expect.outcome", f"must be one of {list(OUTCOMES)}, got {scene.expect.outcome!r}")
    window = scene.time
    if not 0.0 <= window.average_start < window.average_end <= window.end:
        fail("time", f"averaging window [{window.average_start}, {window.average_end}] must lie "
                     f"inside the run [0, {window.end}] and have positive length")
    solver = scene.solver
    if solver.convection not in CONVECTION_SCHEMES:
        fail("solver.convection", f"must be one of {list(CONVECTION_SCHEMES)}, got {solver.convection!r}")
    if not 0.0 < solver.theta_relaxation <= 1.0:
        fail("solver.theta_relaxation", f"must lie in (0, 1], got {solver.theta_relaxation}")
    if solver.correction not in CORRECTIONS:
        fail("solver.correction", f"must be one of {list(CORRECTIONS)}, got {solver.correction!r}")
    if not 0.0 < solver.linear_tolerance < 1.0:
        fail("solver.linear_tolerance", f"must lie in (0, 1), got {solver.linear_tolerance}")
    if not solver.dt_min <= solver.dt_initial <= solver.dt_max:
        fail("solver.dt_initial", f"must lie in [dt_min, dt_max] = [{solver.dt_min}, {solver.dt_max}], "
                                  f"got {solver.dt_initial}")
