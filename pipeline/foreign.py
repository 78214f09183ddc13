"""Field files from other solvers (MFIX, OpenFOAM, ...) brought to the contract form
(SPEC section 6): known aliases or a user's ``--var NAME=SOURCE`` map, any dimension
order, decreasing or wall-based coordinates, units read (UDUNITS, through pint) and
converted to SI, and a one-line :class:`BadInput` naming the file, the variable and
what is wrong when a file cannot be brought there.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from cfd.scene import Material
from pipeline.contract import PRIMARY, X, Z, add_derived, check_admissible, field_dataset, validate_field
from pipeline.files import open_dataset


# ---------------------------------------------------------------------------------
# Units: what a file may say, and the factor that brings it to SI.
# ---------------------------------------------------------------------------------

#: Spellings of a pure number; the factor brings it to a fraction.
_DIMENSIONLESS = {"1": 1.0, "-": 1.0, "": 1.0, "none": 1.0, "dimensionless": 1.0,
                  "fraction": 1.0, "%": 1e-2, "percent": 1e-2}
#: The units a field file may be written in: the SI and CGS units MFIX and OpenFOAM
#: write. Anything else that pint knows (feet, furlongs) is refused rather than
#: converted, so that a mislabelled file stops with a clear message.
_ACCEPTED_UNITS = {"meter", "centimeter", "millimeter", "second", "kilogram", "gram", "joule"}


def si_factor(units: str, expected: str) -> float | None:
    """The factor that brings a value in ``units`` to the contract's ``expected`` SI
    units (one of "m", "m s-1", "m2 s-2", "1"), or None when ``units`` cannot be read,
    is not one of the accepted metric units, or has another dimension.

    UDUNITS strings are read by pint through cf_xarray's UDUNITS registry: "cm",
    "m/s", "cm s-1", "m s^-1", "m2 s-2", "m^2/s^2", "(m/s)^2", "J/kg", "mm", "sec".
    """
    text = units.strip()
    if expected == "1":
        if text.lower() in _DIMENSIONLESS:
            return _DIMENSIONLESS[text.lower()]
        if text in ("m3 m-3", "m3/m3", "m^3/m^3"):
            return 1.0
        return None
    from cf_xarray.units import units as registry
    from pint.errors import DimensionalityError

    text = re.sub(r"\bsec\b", "s", text)  # pint reads 'sec' as the secant's unit
    try:
        quantity = registry.Quantity(1.0, text)
    except Exception:  # pint raises several kinds on a malformed string
        return None
    if not {name for name, _ in quantity.unit_items()} <= _ACCEPTED_UNITS:
        return None
    try:
        return float(quantity.to(expected).magnitude)
    except DimensionalityError:
        return None


# ---------------------------------------------------------------------------------
# External field files: aliases, a user's name map, any dimension order, any strictly
# monotone rectilinear grid, units converted; the result is a SPEC section 6 Dataset.
# ---------------------------------------------------------------------------------

#: Names other solvers use for each contract quantity, matched case-insensitively,
#: best first. MFIX: EP_S/EP_G, U_S1 (x), V_S1 (y), W_S1 (z), THETA_M1; OpenFOAM
#: (twoPhaseEulerFoam, multiphaseEulerFoam): alpha.particles, U.particles, Theta.particles.
ALIASES = {
    "u_x": ("u_x", "ux", "u_s_x", "us_x", "U_S1", "U_s", "Ux.particles", "U.particles_x",
            "U_particles_x", "U.particles_0", "Ux_s", "U_solid_x", "U.solid_x", "Us_x"),
    "u_z": ("u_z", "uz", "u_s_z", "us_z", "W_S1", "Uz.particles", "U.particles_z", "U_particles_z",
            "Uz_s", "U_solid_z", "U.solid_z", "Us_z",
            "V_S1", "Uy.particles", "U.particles_y", "U_particles_y", "Uy_s", "U_solid_y",
            "U.solid_y", "Us_y"),
    "eps_s": ("eps_s", "epsilon_s", "EP_S", "EP_S1", "ROP_S_fraction", "alpha.particles",
              "alpha_particles", "alpha.solid", "alpha.solids", "alpha_s", "alpha.sand",
              "solid_fraction", "solids_volume_fraction", "volume_fraction"),
    "theta_s": ("theta_s", "THETA_M1", "Theta_M1", "theta_m1", "Theta.particles",
                "Theta_particles", "Theta.solid", "Theta.solids", "Theta_s", "Theta",
                "granular_temperature"),
}
#: Gas-fraction names: eps_s = 1 - eps_g when no solid fraction is stored.
GAS_FRACTION_ALIASES = ("eps_g", "EP_G", "alpha.air", "alpha.gas", "alpha_g", "alpha_air",
                        "void_fraction", "voidage")
#: Solid-velocity vectors with a component dimension: u_x is component 0, u_z the
#: component along the file's axial coordinate (1 for y, 2 for z).
VECTOR_ALIASES = ("U.particles", "U_particles", "U.solid", "U.solids", "U_s", "Us", "U_S")
VECTOR_DIMENSIONS = ("component", "components", "vector", "cmpt", "dim", "comp", "nComponents")
#: Coordinate names: x across the channel; z (or y, in planar x-y files) along it.
X_ALIASES = ("x", "X", "xc", "x_c", "x_centre", "x_center", "cell_x", "Cx", "ccx", "r", "radial")
Z_ALIASES = ("z", "Z", "zc", "z_c", "z_centre", "z_center", "cell_z", "y", "Y", "yc", "y_c",
             "cell_y", "Cy", "ccy", "axial", "height")
_Y_NAMES = {"y", "yc", "y_c", "cell_y", "cy", "ccy"}
#: The axial velocity's names when the axial coordinate is y (planar x-y files: MFIX's
#: V_S1, OpenFOAM's y component), tried before the z-named ones in that case.
U_Z_WHEN_AXIAL_IS_Y = ("u_z", "uz", "u_s_z", "us_z", "V_S1", "Uy.particles", "U.particles_y",
                       "U_particles_y", "Uy_s", "U_solid_y", "U.solid_y", "Us_y")

#: A user's --var SOURCE may be ``NAME``, ``1-NAME`` (a complement, e.g. eps_s=1-EP_G) or
#: ``NAME[i]`` (component i of a vector variable).
_SOURCE = re.compile(r"^\s*(?P<complement>1\s*-\s*)?(?P<name>[^\[\]]+?)\s*(?:\[(?P<index>\d+)\])?\s*$")


def parse_name_map(pairs: list[str] | tuple[str, ...] | None, origin: str = "--var") -> dict[str, str]:
    """``["eps_s=EP_S", "u_z=V_S1"]`` to ``{"eps_s": "EP_S", "u_z": "V_S1"}``; the
    names on the left must be contract quantities or the coordinates x and z."""
    mapping: dict[str, str] = {}
    allowed = (*PRIMARY, X, Z)
    for pair in pairs or ():
        name, sep, source = pair.partition("=")
        name, source = name.strip(), source.strip()
        if not sep or not name or not source:
            raise BadInput(f"{origin} {pair!r}: expected NAME=SOURCE, e.g. eps_s=EP_S")
        if name not in allowed:
            raise BadInput(f"{origin} {pair!r}: '{name}' is not one of {', '.join(allowed)}")
        if name in mapping:
            raise BadInput(f"{origin} {pair!r}: '{name}' is mapped twice")
        mapping[name] = source
    return mapping


def _find(dataset: xr.Dataset, names) -> str | None:
    """The first of ``names`` the dataset holds (variables or coordinates), ignoring case."""
    held = {str(key).lower(): str(key) for key in dataset.variables}
    for name in names:
        if name in dataset.variables:
            return name
        if name.lower() in held:
            return held[name.lower()]
    return None


def _units_of(variable: xr.DataArray) -> str | None:
    units = variable.attrs.get("units", variable.attrs.get("unit", variable.attrs.get("Units")))
    return None if units is None else str(units)


def _to_si(values: np.ndarray, variable: xr.DataArray, expected: str, origin: str, label: str
           ) -> tuple[np.ndarray, str]:
    """Convert ``values`` to the contract's units; a missing or unreadable unit on a
    dimensional quantity is an error (MFIX writes CGS, so a bare number is ambiguous)."""
    units = _units_of(variable)
    if units is None:
        if expected == "1":
            return values, "1 (no units attribute; a fraction assumed)"
        raise BadInput(f"{origin}: variable {label} has no 'units' attribute "
                       f"(expected {expected!r} or a convertible unit such as cm or cm s-1)")
    factor = si_factor(units, expected)
    if factor is None:
        raise BadInput(f"{origin}: variable {label} has unknown units {units!r} "
                       f"(expected {expected!r} or a convertible unit)")
    note = units if factor == 1.0 else f"{units} -> {expected} (x {factor:g})"
    return values * factor, note


def _spatial_dims(variable: xr.DataArray, origin: str, label: str, component_dim: str | None) -> tuple:
    """The variable's dims with length-1 dims and the vector component dim dropped; two
    are needed."""
    dims = tuple(d for d in variable.dims if d != component_dim and variable.sizes[d] > 1)
    if len(dims) != 2:
        raise BadInput(f"{origin}: variable {label} has dims {tuple(variable.dims)} "
                       f"{tuple(variable.shape)}; need a 2-D field (z, x) "
                       f"(length-1 dims are dropped)")
    return dims


def _component_dim(variable: xr.DataArray) -> str | None:
    for dim in variable.dims:
        if str(dim) in VECTOR_DIMENSIONS or (str(dim).lower() in {d.lower() for d in VECTOR_DIMENSIONS}):
            return dim
    sized = [d for d in variable.dims if variable.sizes[d] in (2, 3)]
    return sized[-1] if variable.ndim == 3 and len(sized) == 1 else None


class _Source:
    """Where one contract quantity comes from in a file: a variable, perhaps its
    complement (eps_s = 1 - eps_g) or one component of a vector."""

    def __init__(self, name: str, complement: bool = False, component: int | str | None = None,
                 how: str = ""):
        self.name, self.complement, self.component, self.how = name, complement, component, how

    def describe(self) -> str:
        text = f"1 - {self.name}" if self.complement else self.name
        if self.component is not None:
            text += f"[{self.component}]"
        return text + (f" ({self.how})" if self.how else "")


def _resolve_sources(dataset: xr.Dataset, origin: str, name_map: dict[str, str]) -> dict[str, _Source]:
    sources: dict[str, _Source] = {}
    for quantity in PRIMARY:
        if quantity in name_map:
            match = _SOURCE.match(name_map[quantity])
            if not match:
                raise BadInput(f"{origin}: --var {quantity}={name_map[quantity]}: cannot read the source")
            held = _find(dataset, [match.group("name")])
            if held is None:
                raise BadInput(f"{origin}: variable '{match.group('name')}' (given by --var "
                               f"{quantity}={name_map[quantity]}) is missing; the file has "
                               f"{', '.join(map(str, dataset.data_vars)) or 'no variables'}")
            index = match.group("index")
            sources[quantity] = _Source(held, bool(match.group("complement")),
                                        None if index is None else int(index), "from --var")
            continue
        held = _find(dataset, ALIASES[quantity])
        if held is not None:
            sources[quantity] = _Source(held)
            continue
        if quantity == "eps_s":
            gas = _find(dataset, GAS_FRACTION_ALIASES)
            if gas is not None:
                sources[quantity] = _Source(gas, complement=True, how="eps_s = 1 - gas fraction")
                continue
        if quantity in ("u_x", "u_z"):
            vector = _find(dataset, VECTOR_ALIASES)
            if vector is not None and _component_dim(dataset[vector]) is not None:
                sources[quantity] = _Source(vector, component="x" if quantity == "u_x" else "axial",
                                            how="vector component")
                continue
        looked = ", ".join(ALIASES[quantity][:6])
        extra = " or 1 - EP_G" if quantity == "eps_s" else ""
        raise BadInput(f"{origin}: variable '{quantity}' is missing (looked for {looked}, ...{extra}; "
                       f"map it with --var {quantity}=NAME)")
    return sources


def _coordinate_for(dataset: xr.Dataset, dim: str, origin: str, name_map: dict[str, str],
                    spatial: tuple) -> tuple[str, str]:
    """The coordinate variable along ``dim`` and whether it is x or z."""
    for axis in (X, Z):
        if axis in name_map:
            held = _find(dataset, [name_map[axis]])
            if held is None:
                raise BadInput(f"{origin}: coordinate '{name_map[axis]}' (given by --var "
                               f"{axis}={name_map[axis]}) is missing")
            if dim in dataset[held].dims:
                return held, axis
    candidates = []
    if dim in dataset.variables:
        candidates.append(str(dim))
    for name, variable in dataset.variables.items():
        if str(name) != str(dim) and dim in variable.dims and str(name).lower() in (
                {a.lower() for a in X_ALIASES + Z_ALIASES}):
            candidates.append(str(name))
    for name in candidates:
        variable = dataset[name]
        lowered = {name.lower(), str(dim).lower()}
        axis = X if lowered & {a.lower() for a in X_ALIASES} else (
            Z if lowered & {a.lower() for a in Z_ALIASES} else None)
        if axis is None:
            continue
        if variable.ndim == 1:
            return name, axis
        if variable.ndim == 2 and set(variable.dims) <= set(spatial) and _main_dim(variable) == dim:
            return name, axis
    raise BadInput(f"{origin}: coordinate for dimension '{dim}' is missing or has an unknown name "
                   f"(expected one of x, z, y; map it with --var x=NAME or --var z=NAME)")


def _main_dim(variable: xr.DataArray):
    """The dim along which a 2-D coordinate varies most (its axis, on a rectilinear grid)."""
    values = np.asarray(variable.values, dtype=np.float64)
    spread = [np.nanmean(np.abs(np.diff(values, axis=axis))) if values.shape[axis] > 1 else 0.0
              for axis in range(2)]
    return variable.dims[int(np.argmax(spread))]


def _coordinate_values(dataset: xr.Dataset, name: str, dim: str, origin: str) -> np.ndarray:
    """1-D values of a coordinate along ``dim``; a 2-D coordinate must be rectilinear."""
    variable = dataset[name]
    if variable.ndim == 1:
        if variable.dims != (dim,):
            raise BadInput(f"{origin}: coordinate '{name}' lies along {variable.dims}, not along "
                           f"the data dimension '{dim}' (mismatched coordinates)")
        values = np.asarray(variable.values, dtype=np.float64)
    else:
        other = [d for d in variable.dims if d != dim][0]
        array = variable.transpose(dim, other).values.astype(np.float64)
        if not np.allclose(array, array[:, :1], rtol=1e-9, atol=1e-12 * max(1.0, np.abs(array).max())):
            raise BadInput(f"{origin}: coordinate '{name}' varies along '{other}' too: the grid is "
                           f"not rectilinear")
        values = array[:, 0]
    if not np.all(np.isfinite(values)):
        raise BadInput(f"{origin}: coordinate '{name}' has NaN or inf values")
    steps = np.diff(values)
    if not (np.all(steps > 0) or np.all(steps < 0)):
        raise BadInput(f"{origin}: coordinate '{name}' is not strictly monotone "
                       f"(repeated or out-of-order values)")
    return values


def normalise_field(dataset: xr.Dataset, origin: str, material: Material,
                    name_map: dict[str, str] | None = None) -> tuple[xr.Dataset, list[str]]:
    """Bring a field Dataset from any solver to the SPEC section 6 form.

    The four unknowns are found through ``name_map`` (``{"eps_s": "EP_S"}``, or a
    ``1-NAME`` complement, or a ``NAME[i]`` vector component) or else through
    :data:`ALIASES`; the two spatial dims may come in either order, beside any length-1
    dims; decreasing coordinates are flipped; units are converted to SI where they can
    be read. Derived fields in the file are ignored and recomputed from the shared
    closures with ``material``, so that every stage sees one definition. Returns the
    Dataset and one note per mapped quantity; the first problem is a :class:`BadInput`
    naming ``origin``, the variable and what is wrong.
    """
    name_map = dict(name_map or {})
    sources = _resolve_sources(dataset, origin, name_map)
    notes: list[str] = []

    first = sources["eps_s"]
    first_var = dataset[first.name]
    spatial = _spatial_dims(first_var, f"{origin}", f"'{first.name}' (eps_s)",
                            _component_dim(first_var) if first.component is not None else None)
    axes: dict[str, tuple[str, str]] = {}
    for dim in spatial:
        coordinate, axis = _coordinate_for(dataset, dim, origin, name_map, spatial)
        if axis in axes:
            raise BadInput(f"{origin}: coordinates '{axes[axis][1]}' and '{coordinate}' both read "
                           f"as {axis}; map them with --var x=NAME --var z=NAME")
        axes[axis] = (dim, coordinate)
    coordinates = {}
    for axis in (X, Z):
        dim, name = axes[axis]
        values = _coordinate_values(dataset, name, dim, origin)
        values, unit_note = _to_si(values, dataset[name], "m", origin, f"'{name}' ({axis})")
        coordinates[axis] = values
        notes.append(f"{axis:<8}<- {name} [{unit_note}], {values.size} points")
    z_dim, x_dim = axes[Z][0], axes[X][0]
    axial_is_y = axes[Z][1].lower() in _Y_NAMES or str(z_dim).lower() in _Y_NAMES
    if axial_is_y and "u_z" not in name_map:
        # an x-y file may also carry an out-of-plane W_S1 (zeros): take the y component
        held = _find(dataset, U_Z_WHEN_AXIAL_IS_Y)
        if held is not None:
            sources["u_z"] = _Source(held)

    fields: dict[str, np.ndarray] = {}
    for quantity, source in sources.items():
        variable = dataset[source.name]
        label = f"'{source.name}' ({quantity})"
        component_dim = _component_dim(variable) if source.component is not None else None
        if source.component is not None and component_dim is None:
            raise BadInput(f"{origin}: variable {label} has no vector component dimension "
                           f"(dims {tuple(variable.dims)})")
        dims = _spatial_dims(variable, origin, label, component_dim)
        if set(dims) != {z_dim, x_dim}:
            raise BadInput(f"{origin}: variable {label} lies on dims {dims} but '{first.name}' on "
                           f"{spatial} (mismatched coordinates)")
        if component_dim is not None:
            count = variable.sizes[component_dim]
            index = source.component
            if index == "x":
                index = 0
            elif index == "axial":
                index = 1 if (axial_is_y or count == 2) else 2
            if not 0 <= index < count:
                raise BadInput(f"{origin}: variable {label} has {count} components; "
                               f"component {index} does not exist")
            variable = variable.isel({component_dim: index})
        squeeze = [d for d in variable.dims if d not in (z_dim, x_dim)]
        values = np.asarray(variable.isel({d: 0 for d in squeeze}).transpose(z_dim, x_dim).values,
                            dtype=np.float64)
        if not np.all(np.isfinite(values)):
            count = int(np.count_nonzero(~np.isfinite(values)))
            raise BadInput(f"{origin}: variable {label} has {count} NaN or inf values")
        values, unit_note = _to_si(values, variable, PRIMARY[quantity][0], origin, label)
        if source.complement:
            values = 1.0 - values
        fields[quantity] = values
        notes.append(f"{quantity:<8}<- {source.describe()} [{unit_note}]")

    order = {}
    for axis in (X, Z):
        if coordinates[axis][1] < coordinates[axis][0]:
            coordinates[axis] = coordinates[axis][::-1]
            order[axis] = True
            notes.append(f"{axis:<8}   decreasing in the file: flipped")
    for quantity in fields:
        if order.get(Z):
            fields[quantity] = fields[quantity][::-1, :]
        if order.get(X):
            fields[quantity] = fields[quantity][:, ::-1]
        fields[quantity] = np.ascontiguousarray(fields[quantity])
    coordinates[X] = _centred_across(coordinates[X], notes)
    check_admissible(fields, origin, material.eps_max)
    normalised = field_dataset(
        coordinates[X], coordinates[Z], add_derived(fields, material),
        title=str(dataset.attrs.get("title", f"field from {Path(origin).name}")),
        source=f"external file {Path(origin).name}"
               + (f" ({dataset.attrs['source']})" if "source" in dataset.attrs else ""),
        history=f"brought to the granular-pinn contract from {origin} by pipeline.io.normalise_field",
        attrs={
            "external_origin": str(origin),
            "external_mapping": "; ".join(notes),
            "averaging_window": str(dataset.attrs.get("averaging_window", "not recorded by the external file")),
            "sample_count": str(dataset.attrs.get("sample_count", "not recorded by the external file")),
        },
    )
    if "history" in dataset.attrs:  # CF: history accumulates, newest last
        normalised.attrs["history"] = f"{dataset.attrs['history']}\n{normalised.attrs['history']}"
    return normalised, notes


def _centred_across(x: np.ndarray, notes: list[str]) -> np.ndarray:
    """x measured from one wall (cell faces spanning [0, W]) to the contract's x
    measured from the centreline (faces at -W/2 and W/2, SPEC section 2); any other
    span is kept as it is."""
    low = x[0] - 0.5 * (x[1] - x[0])
    high = x[-1] + 0.5 * (x[-1] - x[-2])
    width = high - low
    if abs(low) <= 1e-6 * width:
        notes.append(f"x          measured from the wall at x = 0: shifted by {-0.5 * width:.6g} m "
                     f"to the centreline")
        return x - 0.5 * width
    return x


def read_any_field(path: str | Path, material: Material, name_map: dict[str, str] | None = None
                   ) -> tuple[xr.Dataset, list[str]]:
    """Read a field file in the contract form or in any form :func:`normalise_field`
    accepts; the result is a validated SPEC section 6 Dataset with derived fields."""
    origin = str(path)
    dataset = open_dataset(path)
    try:
        normalised, notes = normalise_field(dataset, origin, material, name_map)
    except BadInput:
        raise
    except (ValueError, TypeError, KeyError, IndexError) as error:
        # e.g. a text variable where a number belongs: still the file's fault, one line
        raise BadInput(f"{origin}: cannot be read as a field ({type(error).__name__}: {error})") from None
    validate_field(normalised, origin, material.eps_max)
    return normalised, notes
