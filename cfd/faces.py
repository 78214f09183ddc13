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


def x_face_average(cell: np.ndarray, wall_value: float | None = None) -> np.ndarray:
    """Cell values to x-faces: the mean of the two neighbours inside, ``wall_value``
    (Dirichlet) or the adjacent cell value (zero normal gradient) on the walls."""
    nz, nx = cell.shape
    faces = np.empty((nz, nx + 1))
    faces[:, 1:-1] = 0.5 * (cell[:, :-1] + cell[:, 1:])
    if wall_value is None:
        faces[:, 0], faces[:, -1] = cell[:, 0], cell[:, -1]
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
