"""The NetCDF data contract (SPEC section 6): the names and units of every variable,
the CF attributes and provenance a file carries, the Datasets of a field and of probes,
and the checks a Dataset must pass. No other module spells a variable name or a unit.

A field file is one xarray Dataset, dims ``(z, x)``, coordinates ``x`` and ``z`` (cell
centres in metres, strictly increasing), data variables ``u_x``, ``u_z`` (m s-1),
``eps_s`` (1), ``theta_s`` (m2 s-2) and optionally the derived fields. CF-1.10. A probe
file holds the four unknowns along one ``probe`` dimension.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from importlib import metadata
from pathlib import Path

import numpy as np
import xarray as xr

from cfd import closures
from cfd.errors import BadInput
from cfd.scene import Material, Scene

X, Z, PROBE = "x", "z", "probe"
CONVENTIONS = "CF-1.10"

#: The four primary unknowns: name -> (units, long_name).
PRIMARY = {
    "u_x": ("m s-1", "solid velocity, x (cross-channel) component"),
    "u_z": ("m s-1", "solid velocity, z (axial) component"),
    "eps_s": ("1", "solid volume fraction"),
    "theta_s": ("m2 s-2", "granular temperature"),
}
#: Derived fields, from the shared closures: name -> (units, long_name).
DERIVED = {
    "mu_s": ("Pa s", "solids shear viscosity"),
    "lambda_s": ("Pa s", "solids bulk viscosity"),
    "k_s": ("kg m-1 s-1", "solids granular-energy conductivity"),
    "gamma_s": ("W m-3", "collisional dissipation of granular energy"),
    "p_kin": ("Pa", "kinetic solids pressure"),
    "p_col": ("Pa", "collisional solids pressure"),
    "g0": ("1", "radial distribution function at contact"),
}
VARIABLES = {**PRIMARY, **DERIVED}
COORDINATES = {
    X: ("m", "cross-channel position of the cell centre", "projection_x_coordinate"),
    Z: ("m", "axial position of the cell centre (inlet at 0)", "projection_y_coordinate"),
}
#: The quantities scored (SPEC section 5), in report order.
SCORED = ("u_x", "u_z", "eps_s", "theta_s", "mu_s", "k_s", "gamma_s", "p_kin", "p_col")
assert set(closures.DERIVED_FIELDS) | {"g0"} == set(DERIVED)


def project_version() -> str:
    try:
        return metadata.version("granular-pinn")
    except metadata.PackageNotFoundError:
        return "unknown"


def now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def scene_attributes(scene: Scene) -> dict[str, str]:
    """The scene's provenance, as global attributes: its name, TOML text and hash."""
    return {
        "scene": scene.name,
        "scene_toml": scene.source_text,
        "scene_sha256": scene.content_hash,
        "effects": ", ".join(scene.effects.names()),
    }


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes: the provenance key of what is made from it."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def settings_sha256(parts: dict, *, compact: bool = True) -> str:
    """SHA-256 of a stage's inputs and settings (file hashes, numbers, names), in a
    canonical JSON form (keys sorted), so that equal settings give equal keys on every
    machine. ``compact=False`` keeps json's default separators (", ", ": "): the form
    the training stage's key has had from the start, which every reconstruction.nc and
    model.h5 records (compact separators would retrain every committed run)."""
    text = json.dumps(parts, sort_keys=True, default=str, separators=(",", ":") if compact else None)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def add_derived(fields: dict[str, np.ndarray], material: Material) -> dict[str, np.ndarray]:
    """The primary fields plus every derived field, through the shared closures."""
    return {**fields, **closures.derived_fields(fields["eps_s"], fields["theta_s"], material)}


def field_dataset(
    x: np.ndarray,
    z: np.ndarray,
    fields: dict[str, np.ndarray],
    *,
    title: str,
    source: str,
    history: str,
    attrs: dict | None = None,
) -> xr.Dataset:
    """A SPEC section 6 field Dataset from arrays of shape (len(z), len(x)).

    Variables are written in the contract's order with their units and long names;
    ``attrs`` adds provenance (the scene, the window, ...). Non-finite values are
    refused here, so that a NaN can never reach a file.
    """
    data_vars = {}
    for name, (units, long_name) in VARIABLES.items():
        if name not in fields:
            continue
        values = np.asarray(fields[name], dtype=np.float64)
        if values.shape != (len(z), len(x)):
            raise ValueError(f"{name}: shape {values.shape} is not (z, x) = {(len(z), len(x))}")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name}: {np.count_nonzero(~np.isfinite(values))} non-finite values")
        data_vars[name] = ((Z, X), values, {"units": units, "long_name": long_name})
    unknown = set(fields) - set(VARIABLES)
    if unknown:
        raise ValueError(f"not contract variables: {sorted(unknown)}")
    missing = set(PRIMARY) - set(fields)
    if missing:
        raise ValueError(f"a field file needs {sorted(missing)}")
    dataset = xr.Dataset(data_vars, coords={X: _coordinate(X, x), Z: _coordinate(Z, z)})
    dataset.attrs.update({
        "Conventions": CONVENTIONS,
        "title": title,
        "source": source,
        "history": f"{now_utc()} {history}",
        "granular_pinn_version": project_version(),
        **(attrs or {}),
    })
    return dataset


def _coordinate(name: str, values: np.ndarray) -> xr.Variable:
    units, long_name, standard_name = COORDINATES[name]
    return xr.Variable(name, np.asarray(values, dtype=np.float64),
                       {"units": units, "long_name": long_name, "standard_name": standard_name,
                        "axis": "X" if name == X else "Y"})


def validate_field(dataset: xr.Dataset, origin: str, eps_max: float = 0.63) -> None:
    """Check a Dataset against the field contract; the first problem is a :class:`BadInput`."""
    for coordinate in (X, Z):
        if coordinate not in dataset.coords:
            raise BadInput(f"{origin}: coordinate '{coordinate}' is missing")
        values = np.asarray(dataset[coordinate].values, dtype=np.float64)
        if values.ndim != 1 or values.size < 2:
            raise BadInput(f"{origin}: coordinate '{coordinate}' must be 1-D with at least 2 points")
        if not np.all(np.isfinite(values)):
            raise BadInput(f"{origin}: coordinate '{coordinate}' has non-finite values")
        if not np.all(np.diff(values) > 0):
            raise BadInput(f"{origin}: coordinate '{coordinate}' is not strictly increasing")
    for name in PRIMARY:
        if name not in dataset:
            raise BadInput(f"{origin}: variable '{name}' is missing")
    for name in VARIABLES:
        if name not in dataset:
            continue
        variable = dataset[name]
        if variable.dims != (Z, X):
            raise BadInput(f"{origin}: variable '{name}' has dims {variable.dims}, expected ('z', 'x')")
        units = variable.attrs.get("units")
        if units != VARIABLES[name][0]:
            raise BadInput(f"{origin}: variable '{name}' has units {units!r}, expected {VARIABLES[name][0]!r}")
        values = variable.values
        if not np.all(np.isfinite(values)):
            count = int(np.count_nonzero(~np.isfinite(values)))
            raise BadInput(f"{origin}: variable '{name}' has {count} NaN or inf values")
    eps = dataset["eps_s"].values
    if eps.min() < 0.0 or eps.max() >= eps_max:
        raise BadInput(f"{origin}: variable 'eps_s' must lie in [0, {eps_max}), "
                       f"got [{eps.min():.4g}, {eps.max():.4g}]")
    if dataset["theta_s"].values.min() < 0.0:
        raise BadInput(f"{origin}: variable 'theta_s' is negative (min {dataset['theta_s'].values.min():.4g})")


def check_admissible(fields: dict[str, np.ndarray], origin: str, eps_max: float) -> None:
    """eps_s in [0, eps_max) and theta_s >= 0, the physical range of the closures."""
    eps = fields["eps_s"]
    if eps.min() < 0.0 or eps.max() >= eps_max:
        raise BadInput(f"{origin}: variable 'eps_s' must lie in [0, {eps_max}), "
                       f"got [{eps.min():.4g}, {eps.max():.4g}]")
    theta = fields["theta_s"]
    if theta.min() < 0.0:
        raise BadInput(f"{origin}: variable 'theta_s' is negative (min {theta.min():.4g} m2 s-2)")


# ---------------------------------------------------------------------------------
# Probe files: the four unknowns at scattered cell centres, along a `probe` dimension.
# ---------------------------------------------------------------------------------

PROBE_COORDINATES = {
    X: ("m", "cross-channel position of the probe (a cell centre)"),
    Z: ("m", "axial position of the probe (a cell centre)"),
}


def probe_dataset(x: np.ndarray, z: np.ndarray, fields: dict[str, np.ndarray], *,
                  title: str, source: str, history: str, attrs: dict | None = None) -> xr.Dataset:
    """A probe Dataset: dim ``probe``; ``x(probe)``, ``z(probe)`` in m; ``u_x``, ``u_z``,
    ``eps_s``, ``theta_s`` along ``probe`` with their contract units."""
    x = np.asarray(x, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if x.shape != z.shape or x.ndim != 1:
        raise ValueError(f"probe positions: x {x.shape} and z {z.shape} must be equal 1-D shapes")
    data_vars = {}
    for name, (units, long_name) in PRIMARY.items():
        values = np.asarray(fields[name], dtype=np.float64)
        if values.shape != x.shape:
            raise ValueError(f"{name}: shape {values.shape} is not (probe,) = {x.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name}: non-finite probe values")
        data_vars[name] = ((PROBE,), values, {"units": units, "long_name": f"{long_name} at the probe"})
    coords = {
        axis: ((PROBE,), values, {"units": PROBE_COORDINATES[axis][0], "long_name": PROBE_COORDINATES[axis][1]})
        for axis, values in ((X, x), (Z, z))
    }
    dataset = xr.Dataset(data_vars, coords=coords)
    dataset.attrs.update({
        "Conventions": CONVENTIONS,
        "featureType": "point",
        "title": title,
        "source": source,
        "history": f"{now_utc()} {history}",
        "granular_pinn_version": project_version(),
        **(attrs or {}),
    })
    return dataset


def validate_probes(dataset: xr.Dataset, origin: str) -> None:
    """Check a probe Dataset: a ``probe`` dim, x and z, the four unknowns, units, finite."""
    if PROBE not in dataset.dims:
        raise BadInput(f"{origin}: no '{PROBE}' dimension: not a probe file")
    for name in (X, Z, *PRIMARY):
        if name not in dataset.variables:
            raise BadInput(f"{origin}: variable '{name}' is missing")
        variable = dataset[name]
        if variable.dims != (PROBE,):
            raise BadInput(f"{origin}: variable '{name}' has dims {variable.dims}, expected ('probe',)")
        expected = PRIMARY[name][0] if name in PRIMARY else "m"
        if variable.attrs.get("units") != expected:
            raise BadInput(f"{origin}: variable '{name}' has units {variable.attrs.get('units')!r}, "
                           f"expected {expected!r}")
        if not np.all(np.isfinite(variable.values)):
            raise BadInput(f"{origin}: variable '{name}' has NaN or inf values")
