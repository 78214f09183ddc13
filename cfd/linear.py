"""One linearised transport equation per unknown, and two ways to assemble and solve it.

Every equation the solver sweeps has the finite-volume form (per unit cell volume)

    a_P phi + div_h(F phi_f) - div_h(G grad phi) = b

on the structured grid of :mod:`cfd.faces`: ``diagonal`` a_P and ``source`` b are cell
arrays; ``flux_x``/``flux_z`` the convective face fluxes F (zero on exterior faces,
whose inflow and outflow the solver adds to a_P and b itself); ``gamma_x``/``gamma_z``
the diffusion coefficients G on every face; ``dirichlet`` the exterior faces that fix
phi, where the diffusive flux is G (phi_b - phi_P) / (h/2). Exterior faces not listed
carry no diffusive flux.

The face value phi_f of the convected quantity follows the backend's ``convection``
scheme (:data:`cfd.faces.CONVECTION_SCHEMES`). Upwind is implicit. A limited
second-order scheme is a deferred correction (Khosla and Rubin 1974): implicit upwind
plus the explicit difference ``-div_h(F (phi_f - phi_upwind))`` evaluated at the
iterate the solve starts from, so the matrix stays an M-matrix and the correction
vanishes into the scheme as the solver's sweeps converge.

:class:`FipyBackend` builds this once as FiPy terms (``ImplicitSourceTerm`` +
``UpwindConvectionTerm`` [+ the explicit limited correction, FiPy's
``VanLeerConvectionTerm`` machinery, on the old value] == ``DiffusionTerm`` + source,
coefficients as FiPy variables whose values are reset each sweep) and solves with FiPy. :class:`DirectBackend`
assembles the same five-point matrix with numpy in a few milliseconds and factorises it
with SuperLU; the tests check that both give the same solution to round-off. The
direct backend exists because FiPy's Python-level assembly costs about twice the
linear solve on these grids.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg as sparse_linalg

from cfd import faces as fc


#: Relative residual to which a solve preconditioned by reused LU factors is taken by
#: default (a scene may set ``[solver] linear_tolerance``); far below the sweep
#: tolerance, so reuse changes results only at round-off level.
REUSE_TOLERANCE = 1e-12
#: Preconditioned iterations allowed before the factors count as stale.
REUSE_ITERATIONS = 8
#: SuperLU column ordering: minimum degree on A^T + A suits the structurally symmetric
#: five-point matrices (80 x 560: 2.0e6 nonzeros in L + U against COLAMD's 3.3e6, a
#: triangular solve in 4 ms against 8 ms; the pipe run 531 s against 1128 s).
ORDERING = "MMD_AT_PLUS_A"


@contextlib.contextmanager
def single_threaded_blas():
    """Run the block with every loaded BLAS (OpenBLAS, MKL, BLIS) on one thread, then
    restore it, through threadpoolctl.

    SuperLU's triangular solves and BiCGSTAB's dot products call BLAS on vectors of
    44 800 entries; multi-threaded OpenBLAS on a machine whose cores are busy with
    other jobs made a full-grid sweep 6x slower (1.56 s against 0.26 s, measured),
    and one thread also fixes the summation order.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def convection_correction(equation: "Equation", guess: np.ndarray, scheme: str,
                          dx: float, dz: float) -> np.ndarray:
    """The deferred correction -div_h(F (phi_f - phi_upwind)) at ``guess`` (per
    volume, the units of the source): zero for "upwind", and zero on exterior faces,
    whose fluxes the solver adds itself."""
    if scheme == "upwind":
        return np.zeros_like(guess)
    flux_x, flux_z = equation.flux_x, equation.flux_z
    excess_x = fc.x_convected(guess, flux_x, scheme) - fc.x_upwind(guess, flux_x)
    excess_z = fc.z_convected(guess, flux_z, scheme, 0.0) - fc.z_upwind(guess, flux_z, 0.0)
    return -fc.divergence(fc.interior_x(flux_x) * excess_x, fc.interior_z(flux_z) * excess_z, dx, dz)


@dataclass(frozen=True)
class Dirichlet:
    """Fixed values on exterior faces: ``inlet`` (z = 0) and/or ``walls`` (x = +-W/2);
    None leaves that boundary without diffusive flux."""

    inlet: float | None = None
    walls: float | None = None


@dataclass
class Equation:
    """The coefficients of one linear solve (see the module docstring), SI per volume."""

    diagonal: np.ndarray
    source: np.ndarray
    flux_x: np.ndarray
    flux_z: np.ndarray
    gamma_x: np.ndarray | None = None
    gamma_z: np.ndarray | None = None


class DirectBackend:
    """Five-point assembly in numpy, SuperLU factorisation (scipy)."""

    name = "direct"

    def __init__(self, nx: int, nz: int, dx: float, dz: float, dirichlet: dict[str, Dirichlet],
                 convection: str = "upwind", tolerance: float = REUSE_TOLERANCE):
        self.nx, self.nz, self.dx, self.dz = nx, nz, dx, dz
        self.dirichlet = dirichlet
        self.convection = convection
        self.tolerance = tolerance
        ids = np.arange(nx * nz).reshape(nz, nx)
        # neighbour pairs: x-direction (L, R) interior faces, z-direction (S, N)
        xl, xr = ids[:, :-1].ravel(), ids[:, 1:].ravel()
        zs, zn = ids[:-1].ravel(), ids[1:].ravel()
        # (row, column) of the coefficients in assemble()'s order: diagonal, LR, RL, SN, NS
        rows = np.concatenate([ids.ravel(), xl, xr, zs, zn])
        cols = np.concatenate([ids.ravel(), xr, xl, zn, zs])
        # the compressed-column layout of those (row, column) pairs, fixed by the grid:
        # each assembly only permutes its coefficients into it (no pair repeats, so this
        # is the matrix the COO -> CSC conversion builds, without its sort every solve)
        self._csc_order = np.lexsort((rows, cols))
        self._csc_indices = rows[self._csc_order].astype(np.int32)
        self._csc_indptr = np.searchsorted(cols[self._csc_order], np.arange(nx * nz + 1)).astype(np.int32)
        self._factors: dict[str, object] = {}
        self.reused = self.factorised = 0

    def solve(self, name: str, equation: Equation, guess: np.ndarray) -> np.ndarray:
        """Solve to a relative residual of ``tolerance``: BiCGSTAB preconditioned by
        the last LU factors of this equation while that converges within
        REUSE_ITERATIONS (the matrices change little from sweep to sweep and step to
        step), else a fresh SuperLU factorisation and a direct solve."""
        matrix, rhs = self.assemble(name, equation)
        if self.convection != "upwind":
            rhs = rhs + convection_correction(equation, guess, self.convection, self.dx, self.dz).ravel()
        factors = self._factors.get(name)
        if factors is not None:
            # dtype given: without it LinearOperator probes the dtype by one extra
            # triangular solve of a zero vector, a tenth of all solves (docs/cfd.md)
            preconditioner = sparse_linalg.LinearOperator(matrix.shape, matvec=factors.solve, dtype=np.float64)
            solution, info = sparse_linalg.bicgstab(matrix, rhs, x0=guess.ravel(), rtol=self.tolerance,
                                                    atol=0.0, maxiter=REUSE_ITERATIONS, M=preconditioner)
            if info == 0 and np.all(np.isfinite(solution)):
                self.reused += 1
                return solution.reshape(self.nz, self.nx)
        factors = sparse_linalg.splu(matrix, permc_spec=ORDERING)
        self._factors[name] = factors
        self.factorised += 1
        return factors.solve(rhs).reshape(self.nz, self.nx)

    def forget(self) -> None:
        """Drop the cached factors (the next solve of each equation factorises)."""
        self._factors.clear()

    def assemble(self, name: str, equation: Equation) -> tuple[sparse.csc_matrix, np.ndarray]:
        nx, nz, dx, dz = self.nx, self.nz, self.dx, self.dz
        diagonal = equation.diagonal.astype(np.float64).copy()
        rhs = equation.source.astype(np.float64).copy()
        # upwind convection on interior faces: F > 0 carries phi_L into R
        fx = equation.flux_x[:, 1:-1] / dx
        fz = equation.flux_z[1:-1] / dz
        out_x, in_x = np.maximum(fx, 0.0), np.minimum(fx, 0.0)
        out_z, in_z = np.maximum(fz, 0.0), np.minimum(fz, 0.0)
        diagonal[:, :-1] += out_x
        diagonal[:, 1:] -= in_x
        diagonal[:-1] += out_z
        diagonal[1:] -= in_z
        lr = in_x.copy()      # row L, column R
        rl = -out_x.copy()    # row R, column L
        sn = in_z.copy()      # row S, column N
        ns = -out_z.copy()    # row N, column S
        if equation.gamma_x is not None:
            gx = equation.gamma_x[:, 1:-1] / dx ** 2
            gz = equation.gamma_z[1:-1] / dz ** 2
            diagonal[:, :-1] += gx
            diagonal[:, 1:] += gx
            diagonal[:-1] += gz
            diagonal[1:] += gz
            lr -= gx
            rl -= gx
            sn -= gz
            ns -= gz
            fixed = self.dirichlet.get(name, Dirichlet())
            if fixed.walls is not None:
                for column, face in ((0, 0), (nx - 1, nx)):
                    conductance = 2.0 * equation.gamma_x[:, face] / dx ** 2
                    diagonal[:, column] += conductance
                    rhs[:, column] += conductance * fixed.walls
            if fixed.inlet is not None:
                conductance = 2.0 * equation.gamma_z[0] / dz ** 2
                diagonal[0] += conductance
                rhs[0] += conductance * fixed.inlet
        data = np.concatenate([diagonal.ravel(), lr.ravel(), rl.ravel(), sn.ravel(), ns.ravel()])
        size = nx * nz
        matrix = sparse.csc_matrix((data[self._csc_order], self._csc_indices, self._csc_indptr), shape=(size, size))
        return matrix, rhs.ravel()


class FipyBackend:
    """The same equations as FiPy terms, built once; each solve resets coefficient values."""

    name = "fipy"

    def __init__(self, mesh, nx: int, nz: int, dirichlet: dict[str, Dirichlet], names, conduction: dict[str, bool],
                 convection: str = "upwind"):
        from fipy import CellVariable, DiffusionTerm, FaceVariable, ImplicitSourceTerm, UpwindConvectionTerm
        from fipy.solvers.scipy import LinearLUSolver

        self.nx, self.nz = nx, nz
        self.convection = convection
        self._solver = LinearLUSolver
        walls = mesh.facesLeft | mesh.facesRight
        self.var, self.coeff, self.equation = {}, {}, {}
        for name in names:
            var = CellVariable(mesh=mesh, name=name, value=0.0, hasOld=convection != "upwind")
            fixed = dirichlet.get(name, Dirichlet())
            if fixed.inlet is not None:
                var.constrain(fixed.inlet, mesh.facesBottom)
            if fixed.walls is not None:
                var.constrain(fixed.walls, walls)
            coeff = {
                "diagonal": CellVariable(mesh=mesh, value=0.0),
                "source": CellVariable(mesh=mesh, value=0.0),
                "flux": FaceVariable(mesh=mesh, rank=1, value=0.0),
                "gamma": FaceVariable(mesh=mesh, value=0.0),
            }
            lhs = (ImplicitSourceTerm(coeff=coeff["diagonal"], var=var)
                   + UpwindConvectionTerm(coeff=coeff["flux"], var=var))
            if convection != "upwind":
                # deferred correction on var.old (the sweep's guess): the limited
                # face values minus the upwind ones, both explicit
                lhs = lhs + limited_correction_term(convection, coeff["flux"], var)
            rhs = coeff["source"]
            if conduction.get(name, True):
                rhs = DiffusionTerm(coeff=coeff["gamma"], var=var) + rhs
            self.var[name], self.coeff[name], self.equation[name] = var, coeff, (lhs == rhs)

    def solve(self, name: str, equation: Equation, guess: np.ndarray) -> np.ndarray:
        coeff = self.coeff[name]
        coeff["diagonal"].setValue(equation.diagonal.ravel())
        coeff["source"].setValue(equation.source.ravel())
        coeff["flux"].setValue(fc.face_vector(fc.interior_z(equation.flux_z), fc.interior_x(equation.flux_x)))
        if equation.gamma_x is not None:
            coeff["gamma"].setValue(fc.to_fipy_faces(equation.gamma_z, equation.gamma_x))
        var = self.var[name]
        var.setValue(guess.ravel())
        explicit = {}
        if self.convection != "upwind":
            var.updateOld()
            # FiPy's explicit MUSCL scales the slope by (1 - Courant number): a
            # vanishing dt leaves the steady spatial reconstruction, the direct
            # backend's; no other term here uses dt
            explicit["dt"] = VANISHING_DT
        with np.errstate(invalid="ignore", divide="ignore"):
            # FiPy forms a Peclet number convection/diffusion on every face; on the
            # exterior faces both are zero (0/0), which it then ignores.
            self.equation[name].solve(var=var, solver=self._solver(tolerance=FIPY_TOLERANCE), **explicit)
        return np.array(var.value).reshape(self.nz, self.nx)


#: Residual tolerance of FiPy's LU solver, relative to the right-hand side. FiPy's
#: default (1e-5) skips the solve when the guess already meets it, and a sweep's guess
#: often does: the deferred correction then stays unapplied (seen as a 1e-4 relative
#: gap to the direct backend on the first steps of pipe_tiny).
FIPY_TOLERANCE = 1e-13

#: The dt handed to FiPy's explicit convection terms (s): small enough that the Courant
#: factor (V - |F A| dt) / A of its MUSCL face values is V / A to round-off.
VANISHING_DT = 1e-300


def limited_correction_term(scheme: str, coeff, var):
    """FiPy's explicit MUSCL convection (``VanLeerConvectionTerm``) of the limited
    face values minus the upwind ones, for the deferred correction. Its limiter is
    the monotonised central one ("mc"); for "van_leer", "minmod" and "koren" only the limiter
    is replaced. One term rather than ``VanLeer - ExplicitUpwind``: FiPy negates a
    term by negating its coefficient, which flips that term's upwind direction."""
    from fipy import ExplicitUpwindConvectionTerm, VanLeerConvectionTerm

    if scheme not in fc.CONVECTION_SCHEMES or scheme == "upwind":
        raise ValueError(f"no limited FiPy term for convection scheme {scheme!r}")

    class LimitedCorrectionTerm(VanLeerConvectionTerm):
        def _getGradient(self, normalGradient, gradUpwind):
            if scheme == "mc":
                return VanLeerConvectionTerm._getGradient(self, normalGradient, gradUpwind)
            # FiPy's convention: gradUpwind = (phi_D - phi_U)/h across the face, and
            # the upstream difference is 2 (cell gradient) - gradUpwind
            return fc.limited_slope(scheme, np.asarray(gradUpwind), np.asarray(2 * normalGradient - gradUpwind))

        def _getOldAdjacentValues(self, oldArray, id1, id2, dt):
            limited = VanLeerConvectionTerm._getOldAdjacentValues(self, oldArray, id1, id2, dt)
            upwind = ExplicitUpwindConvectionTerm._getOldAdjacentValues(self, oldArray, id1, id2, dt)
            return limited[0] - upwind[0], limited[1] - upwind[1]

    return LimitedCorrectionTerm(coeff=coeff, var=var)
