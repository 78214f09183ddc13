"""Structured-grid face operations for the FiPy solver, in plain numpy.

The solver's mesh is a FiPy ``Grid2D`` with ``nx`` cells across (x) and ``nz`` along
(z). Cell arrays here have shape ``(nz, nx)`` (row j, column i, FiPy cell id
``i + j nx``). Face arrays come in two parts: ``x``-faces (normal x, between columns)
of shape ``(nz, nx + 1)`` and ``z``-faces (normal z, between rows) of shape
``(nz + 1, nx)``. FiPy numbers a ``Grid2D``'s faces z-faces first (row by row), then
x-faces; :func:`to_fipy_faces` packs the two parts in that order.

Boundaries: x-faces 0 and nx are the walls (x = -W/2, +W/2); z-face 0 is the inlet
(z = 0) and z-face nz the outlet (z = H). No physics lives here.
"""

from __future__ import annotations

import numpy as np


def to_fipy_faces(z_faces: np.ndarray, x_faces: np.ndarray) -> np.ndarray:
    """One FiPy face array from its z-face and x-face parts."""
    return np.concatenate([z_faces.ravel(), x_faces.ravel()])


def face_vector(z_faces: np.ndarray, x_faces: np.ndarray) -> np.ndarray:
    """A rank-1 FiPy face value (2, n_faces) whose normal component is the given one:
    (value, 0) on x-faces, (0, value) on z-faces."""
    n_z, n_x = z_faces.size, x_faces.size
    vector = np.zeros((2, n_z + n_x))
    vector[1, :n_z] = z_faces.ravel()
    vector[0, n_z:] = x_faces.ravel()
    return vector


def x_face_average(cell: np.ndarray, wall_value=None) -> np.ndarray:
    """Cell values to x-faces: the mean of the two neighbours inside, ``wall_value``
    (Dirichlet: one number, or a pair (left, right) of numbers or arrays along z) or
    the adjacent cell value (zero normal gradient) on the walls."""
    nz, nx = cell.shape
    faces = np.empty((nz, nx + 1))
    faces[:, 1:-1] = 0.5 * (cell[:, :-1] + cell[:, 1:])
    if wall_value is None:
        faces[:, 0], faces[:, -1] = cell[:, 0], cell[:, -1]
    elif isinstance(wall_value, tuple):
        faces[:, 0], faces[:, -1] = wall_value
    else:
        faces[:, 0] = faces[:, -1] = wall_value
    return faces


def z_face_average(cell: np.ndarray, inlet_value: float | None = None) -> np.ndarray:
    """Cell values to z-faces: the mean inside, ``inlet_value`` (Dirichlet) or the cell
    value at the inlet, and always the cell value at the outlet (free outflow)."""
    nz, nx = cell.shape
    faces = np.empty((nz + 1, nx))
    faces[1:-1] = 0.5 * (cell[:-1] + cell[1:])
    faces[0] = cell[0] if inlet_value is None else inlet_value
    faces[-1] = cell[-1]
    return faces


def divergence(x_faces: np.ndarray, z_faces: np.ndarray, dx: float, dz: float) -> np.ndarray:
    """Gauss divergence of a face-normal field: (f_e - f_w)/dx + (f_n - f_s)/dz."""
    return (x_faces[:, 1:] - x_faces[:, :-1]) / dx + (z_faces[1:] - z_faces[:-1]) / dz


def gradient(x_faces: np.ndarray, z_faces: np.ndarray, dx: float, dz: float) -> tuple[np.ndarray, np.ndarray]:
    """Gauss cell gradient (d/dx, d/dz) from face values of a scalar."""
    return (x_faces[:, 1:] - x_faces[:, :-1]) / dx, (z_faces[1:] - z_faces[:-1]) / dz


def x_face_difference(cell: np.ndarray, dx: float) -> np.ndarray:
    """Normal derivative on x-faces from the two neighbours; zero on the walls."""
    nz, nx = cell.shape
    faces = np.zeros((nz, nx + 1))
    faces[:, 1:-1] = (cell[:, 1:] - cell[:, :-1]) / dx
    return faces


def z_face_difference(cell: np.ndarray, dz: float) -> np.ndarray:
    """Normal derivative on z-faces from the two neighbours; zero on inlet and outlet."""
    nz, nx = cell.shape
    faces = np.zeros((nz + 1, nx))
    faces[1:-1] = (cell[1:] - cell[:-1]) / dz
    return faces


def x_upwind(cell: np.ndarray, x_velocity: np.ndarray) -> np.ndarray:
    """Upwind cell values on interior x-faces (walls carry no flux: zero there)."""
    nz, nx = cell.shape
    faces = np.zeros((nz, nx + 1))
    inner = x_velocity[:, 1:-1]
    faces[:, 1:-1] = np.where(inner >= 0.0, cell[:, :-1], cell[:, 1:])
    return faces


def z_upwind(cell: np.ndarray, z_velocity: np.ndarray, inlet_value: float) -> np.ndarray:
    """Upwind cell values on z-faces: ``inlet_value`` at the inlet, the cell value at
    the outlet (free outflow)."""
    nz, nx = cell.shape
    faces = np.empty((nz + 1, nx))
    inner = z_velocity[1:-1]
    faces[1:-1] = np.where(inner >= 0.0, cell[:-1], cell[1:])
    faces[0] = inlet_value
    faces[-1] = cell[-1]
    return faces


def interior_x(x_faces: np.ndarray) -> np.ndarray:
    """A copy of an x-face array with the two wall faces zeroed."""
    out = x_faces.copy()
    out[:, 0] = out[:, -1] = 0.0
    return out


def interior_z(z_faces: np.ndarray) -> np.ndarray:
    """A copy of a z-face array with the inlet and outlet faces zeroed."""
    out = z_faces.copy()
    out[0] = out[-1] = 0.0
    return out


# --------------------------------------------------------------------------- convection

#: Face-value rules for convected quantities: first-order upwind, or an upwind cell
#: value plus half a limited slope (MUSCL, van Leer 1979), with one of four TVD
#: limiters of the slope pair (a, b) = (phi_D - phi_U, phi_U - phi_UU):
#:   van_leer  2 a b / (a + b)                       (van Leer 1974, harmonic)
#:   minmod    sign(a) min(|a|, |b|)                 (Roe 1986)
#:   mc        sign(a) min(2|a|, 2|b|, (|a|+|b|)/2)  (van Leer 1977, monotonised central;
#:             FiPy's VanLeerConvectionTerm at vanishing Courant number)
#:   koren     sign(a) min(2|a|, 2|b|, (2|a|+|b|)/3) (Koren 1993; where unlimited, the
#:             kappa = 1/3 upwind-biased face value phi_U + a/3 + b/6, third order for
#:             cell averages; the one limiter here not symmetric in a and b)
#: each zero where a b <= 0 and at most 2|a|, so a face value lies between its upwind
#: and downwind cell values (the TVD region of Sweby 1984).
CONVECTION_SCHEMES = ("upwind", "van_leer", "minmod", "mc", "koren")


def limited_slope(scheme: str, downwind: np.ndarray, upwind: np.ndarray) -> np.ndarray:
    """The limited increment L(a, b) of ``scheme`` for the differences a = ``downwind``
    (phi_D - phi_U) and b = ``upwind`` (phi_U - phi_UU); the face value is
    phi_U + L / 2. Zero at extrema (a b <= 0)."""
    a, b = downwind, upwind
    same_sign = a * b > 0.0
    if scheme == "van_leer":
        total = np.where(same_sign, a + b, 1.0)
        return np.where(same_sign, 2.0 * a * b / total, 0.0)
    magnitude = {"minmod": lambda: np.minimum(np.abs(a), np.abs(b)),
                 "mc": lambda: np.minimum(np.minimum(2.0 * np.abs(a), 2.0 * np.abs(b)),
                                          0.5 * (np.abs(a) + np.abs(b))),
                 "koren": lambda: np.minimum(np.minimum(2.0 * np.abs(a), 2.0 * np.abs(b)),
                                             (2.0 * np.abs(a) + np.abs(b)) / 3.0)}.get(scheme)
    if magnitude is None:
        raise ValueError(f"unknown convection scheme {scheme!r} (one of {CONVECTION_SCHEMES})")
    return np.where(same_sign, np.sign(a) * magnitude(), 0.0)


def _limited_rows(cell: np.ndarray, flux: np.ndarray, scheme: str) -> np.ndarray:
    """Limited values on the interior faces between columns of ``cell`` (m, n), for
    the signed interior-face fluxes ``flux`` (m, n - 1). Beyond the first and last
    column the slope sees a zero-gradient ghost (the cell value), as FiPy's cell
    gradient of an unconstrained ``old`` variable does: the face next to a boundary
    cell that is upwind is then first order."""
    padded = np.concatenate([cell[:, :1], cell, cell[:, -1:]], axis=1)
    left, right = padded[:, 1:-2], padded[:, 2:-1]          # the face's two cells
    left_far, right_far = padded[:, :-3], padded[:, 3:]     # one further out each way
    positive = flux >= 0.0
    upwind = np.where(positive, left, right)
    downwind = np.where(positive, right, left)
    far = np.where(positive, left_far, right_far)
    return upwind + 0.5 * limited_slope(scheme, downwind - upwind, upwind - far)


def x_convected(cell: np.ndarray, x_flux: np.ndarray, scheme: str) -> np.ndarray:
    """Convected cell values on interior x-faces by ``scheme`` (zero on the walls,
    which carry no flux); "upwind" is :func:`x_upwind` exactly."""
    if scheme == "upwind":
        return x_upwind(cell, x_flux)
    faces = np.zeros((cell.shape[0], cell.shape[1] + 1))
    faces[:, 1:-1] = _limited_rows(cell, x_flux[:, 1:-1], scheme)
    return faces


def z_convected(cell: np.ndarray, z_flux: np.ndarray, scheme: str, inlet_value: float) -> np.ndarray:
    """Convected cell values on z-faces by ``scheme``: ``inlet_value`` at the inlet,
    the cell value at the outlet (free outflow); "upwind" is :func:`z_upwind` exactly."""
    if scheme == "upwind":
        return z_upwind(cell, z_flux, inlet_value)
    faces = np.empty((cell.shape[0] + 1, cell.shape[1]))
    faces[1:-1] = _limited_rows(cell.T, z_flux[1:-1].T, scheme).T
    faces[0] = inlet_value
    faces[-1] = cell[-1]
    return faces
