"""The NetCDF data contract (SPEC section 6): names, units, attributes, validation,
atomic writes. Every stage reads and writes field, probe and reconstruction files
through this module, and no other module spells a variable name or a unit.

A field file is one xarray Dataset, dims ``(z, x)``, coordinates ``x`` and ``z`` (cell
centres in metres, strictly increasing), data variables ``u_x``, ``u_z`` (m s-1),
``eps_s`` (1), ``theta_s`` (m2 s-2) and optionally the derived fields. CF-1.10.
"""

from __future__ import annotations

import datetime as _dt
import os
import tempfile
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


def write_atomic(dataset: xr.Dataset, path: str | Path) -> Path:
    """Write ``dataset`` to ``path`` with netCDF4 so that a crash leaves the old file or
    none, never a half-written one: write a temporary file beside it, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        dataset.to_netcdf(temporary, engine="netcdf4", format="NETCDF4")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomic(data: bytes, path: str | Path) -> Path:
    """Atomic write of a small file (JSON, Markdown): temporary file, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def open_dataset(path: str | Path) -> xr.Dataset:
    """Open a NetCDF file fully into memory; an unreadable file is a :class:`BadInput`."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: file not found")
    try:
        with xr.open_dataset(path, engine="netcdf4") as dataset:
            return dataset.load()
    except (OSError, ValueError, RuntimeError) as error:
        raise BadInput(f"{path}: not a readable NetCDF file ({error})") from None


def read_field(path: str | Path) -> xr.Dataset:
    """Read a field file already in the SPEC section 6 form, validated."""
    dataset = open_dataset(path)
    validate_field(dataset, str(path))
    return dataset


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
