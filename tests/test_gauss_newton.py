"""The Levenberg-Marquardt core of the second-order finish (pinn/gauss_newton.py), each
piece against something exact: a known least-squares minimiser, the Woodbury identity,
the dense normal equations, and the PINN's own weighted loss."""

from __future__ import annotations

import pytest
import torch

from _problems import small_problem
from cfd.scene import load_scene
from pinn import gauss_newton as gn
from pinn.losses import loss_terms, residual_vector, weighted_total
from pinn.network import GranularPINN

SCENE = load_scene("pipe")


def small_pinn(seed: int = 0) -> GranularPINN:
    return GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(seed), hidden_layers=2,
                                  hidden_width=6).double()


def pinn_residuals(collocation: int, w_data: float = 0.4, walls: bool = False):
    model, problem = small_pinn(), small_problem(collocation=collocation, probes=12)
    problem = problem.with_walls() if walls else problem
    return model, problem, gn.residual_function(model, lambda m: residual_vector(m, problem, problem.collocation,
                                                                               w_data))


def test_the_residual_vector_squares_to_the_weighted_loss():
    for walls in (False, True):
        model, problem, _ = pinn_residuals(40, w_data=0.37, walls=walls)
        r = residual_vector(model, problem, problem.collocation, 0.37)
        loss = weighted_total(loss_terms(model, problem, problem.collocation), 0.37)["loss"]
        assert float(r @ r) == pytest.approx(float(loss), rel=1e-12)


def test_a_linear_least_squares_problem_is_solved_in_one_undamped_step():
    """r(theta) = A theta - b: one Gauss-Newton step from anywhere lands on the normal
    equations' solution (numpy's lstsq), to round-off."""
    generator = torch.Generator().manual_seed(1)
    A = torch.randn(30, 5, generator=generator, dtype=torch.float64)
    b = torch.randn(30, generator=generator, dtype=torch.float64)
    best = torch.linalg.lstsq(A, b).solution
    theta = torch.randn(5, generator=generator, dtype=torch.float64)
    delta, _, _ = gn.lm_direction(lambda t: A @ t - b, theta, damping=0.0, iterations=20, tolerance=1e-14)
    assert torch.allclose(theta + delta, best, rtol=0.0, atol=1e-10)


def test_levenberg_marquardt_reaches_the_rosenbrock_minimum():
    """r = (10 (y - x^2), 1 - x) from (-1.2, 1): the minimiser (1, 1), where the loss is 0."""
    def r(theta):
        return torch.stack([10.0 * (theta[1] - theta[0] ** 2), 1.0 - theta[0]])

    method, theta = gn.LevenbergMarquardt(damping=1e-2), torch.tensor([-1.2, 1.0], dtype=torch.float64)
    for _ in range(60):
        theta, record = method.step(r, theta)
    assert theta.tolist() == pytest.approx([1.0, 1.0], abs=1e-8)
    assert float(r(theta) @ r(theta)) < 1e-16


@pytest.mark.parametrize("collocation", [3, 60])   # m = 60 and 288 rows, about the 88 parameters
def test_the_residual_space_step_is_the_parameter_space_step(collocation):
    """The Woodbury identity on the PINN's own residual vector, with fewer rows than
    parameters and with more."""
    model, _, (theta, r, _) = pinn_residuals(collocation)
    assert theta.numel() == 88 and r(theta).numel() == 4 * collocation + 4 * 12
    parameter_space, residual_space = gn.dense_directions(r, theta, damping=1e-3)
    assert torch.allclose(parameter_space, residual_space, rtol=0.0, atol=1e-10 * float(parameter_space.abs().max()))


def test_matrix_free_cg_gives_the_dense_step_and_a_step_lowers_the_loss():
    model, problem, (theta, r, load) = pinn_residuals(60)
    dense, _ = gn.dense_directions(r, theta, damping=1e-2)
    delta, residual, used = gn.lm_direction(r, theta, damping=1e-2, iterations=300, tolerance=1e-12)
    assert torch.allclose(delta, dense, rtol=0.0, atol=1e-8 * float(dense.abs().max()))
    method = gn.LevenbergMarquardt(damping=1e-2, cg_iterations=300)
    start = float(residual @ residual)
    for _ in range(5):
        theta, record = method.step(r, theta)
    load(theta)
    after = residual_vector(model, problem, problem.collocation, 0.4)
    assert float(after @ after) < 0.5 * start
    assert torch.equal(torch.cat([p.detach().reshape(-1) for p in model.parameters()]), theta)


def test_the_finish_benchmark_counts_its_rows_and_parameters():
    """`pipeline bench pinn --finish` on the real 5 x 60 network: m = 4 points + 4 x 640
    probe rows, P = 15,064, one timing per thread count asked for."""
    from pipeline.bench import PROBES, measure_finish

    report = measure_finish(points=8, threads=(1,), cg_iterations=1)
    assert (report["rows"], report["parameters"]) == (4 * 8 + 4 * PROBES, 15064)
    assert set(report["threads"]) == {"1"} and report["threads"]["1"]["cg_iterations"] == 1
