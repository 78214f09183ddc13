"""The direct five-point assembly solves the same equations as FiPy's terms."""

import numpy as np
import pytest

from cfd.linear import DirectBackend, Dirichlet, Equation, FipyBackend


def random_equation(rng, nx, nz):
    """An equation with random positive diagonal and diffusion, random face fluxes
    (zero on exterior faces, as the solver hands them) and a random source."""
    equation = Equation(
        diagonal=rng.uniform(1.0, 2.0, (nz, nx)), source=rng.uniform(-1.0, 1.0, (nz, nx)),
        flux_x=rng.uniform(-1.0, 1.0, (nz, nx + 1)), flux_z=rng.uniform(-1.0, 1.0, (nz + 1, nx)),
        gamma_x=rng.uniform(1e-3, 1e-2, (nz, nx + 1)), gamma_z=rng.uniform(1e-3, 1e-2, (nz + 1, nx)),
    )
    equation.flux_x[:, [0, -1]] = 0.0
    equation.flux_z[[0, -1]] = 0.0
    return equation


@pytest.mark.parametrize("seed", [0, 1])
def test_direct_assembly_matches_fipy_terms(seed):
    from fipy import Grid2D

    nx, nz, dx, dz = 6, 9, 0.01, 0.02
    rng = np.random.default_rng(seed)
    mesh = Grid2D(dx=dx, dy=dz, nx=nx, ny=nz)
    dirichlet = {"walls_and_inlet": Dirichlet(inlet=1.5, walls=0.3), "free": Dirichlet(),
                 "inlet_only": Dirichlet(inlet=2.0)}
    direct = DirectBackend(nx, nz, dx, dz, dirichlet)
    fipy_backend = FipyBackend(mesh, nx, nz, dirichlet, list(dirichlet), {})
    for name in dirichlet:
        equation = random_equation(rng, nx, nz)
        ours = direct.solve(name, equation, np.zeros((nz, nx)))
        theirs = fipy_backend.solve(name, equation, np.zeros((nz, nx)))
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12 * np.abs(theirs).max())


def test_assembly_is_the_coo_conversion_bit_for_bit():
    """The fixed compressed-column layout holds exactly the matrix that scipy's COO ->
    CSC conversion of the same five-point triplets builds (so the switch to it left
    every solve, and pipe.nc, unchanged), in canonical form for SuperLU."""
    import scipy.sparse as sparse

    nx, nz = 5, 7
    backend = DirectBackend(nx, nz, 0.01, 0.02, {"phi": Dirichlet(inlet=1.0, walls=0.5)})
    matrix, _ = backend.assemble("phi", random_equation(np.random.default_rng(4), nx, nz))
    ids = np.arange(nx * nz).reshape(nz, nx)
    west, east, south, north = ids[:, :-1].ravel(), ids[:, 1:].ravel(), ids[:-1].ravel(), ids[1:].ravel()
    rows = np.concatenate([ids.ravel(), west, east, south, north])
    cols = np.concatenate([ids.ravel(), east, west, north, south])
    dense = matrix.toarray()
    assert np.count_nonzero(dense) <= rows.size and not np.any(np.delete(dense.ravel(), rows * nx * nz + cols))
    converted = sparse.csc_matrix((dense[rows, cols], (rows, cols)), shape=matrix.shape)
    assert matrix.has_canonical_format
    for part in ("indptr", "indices", "data"):
        assert np.array_equal(getattr(matrix, part), getattr(converted, part))


def test_reused_factors_solve_to_round_off():
    nx, nz = 8, 12
    rng = np.random.default_rng(3)
    backend = DirectBackend(nx, nz, 0.01, 0.01, {"phi": Dirichlet(inlet=1.0)})

    def equation(scale):
        return Equation(np.full((nz, nx), 5.0 * scale), rng.uniform(0, 1, (nz, nx)),
                        np.zeros((nz, nx + 1)), np.full((nz + 1, nx), 0.02) * np.r_[0, np.ones(nz - 1), 0][:, None],
                        np.full((nz, nx + 1), 1e-4), np.full((nz + 1, nx), 1e-4))

    backend.solve("phi", equation(1.0), np.zeros((nz, nx)))
    changed = equation(1.05)
    reused = backend.solve("phi", changed, np.zeros((nz, nx)))
    assert backend.reused == 1
    backend.forget()
    fresh = backend.solve("phi", changed, np.zeros((nz, nx)))
    np.testing.assert_allclose(reused, fresh, rtol=1e-10)


def test_the_solver_runs_blas_on_one_thread_and_restores_it():
    from threadpoolctl import threadpool_info, threadpool_limits

    from cfd.linear import single_threaded_blas

    with threadpool_limits(limits=2, user_api="blas"):
        before = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
        assert before and max(before) == min(before)
        with single_threaded_blas():
            assert {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"} == {1}
        assert [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"] == before
