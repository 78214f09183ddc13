"""``pipeline bench pinn``: milliseconds per full PINN training step, jets against
nested autograd, measured interleaved in one process.

A step is what :func:`pinn.training.train` does once: the forward pass, the four
residuals at ``--points`` collocation points, the data loss at 640 probes, the
backward pass and an Adam update. The two implementations train two copies of one
network on the same points; blocks of steps alternate between them so that a change in
the machine's load hits both alike. The figure is the median over blocks. A third copy
runs the jet step through ``torch.compile`` (what the training budgets use); its one-off
compile time is reported apart (``GRANULAR_PINN_BENCH_COMPILE=0`` skips it). One JSON
line goes to stdout: ``speedup`` is autograd over eager jets, ``speedup_compiled``
autograd over compiled jets. ``--mirror average|even`` times the mirror-symmetric
network of that form (:class:`pinn.network.GranularPINN`) in all three copies.
"""

from __future__ import annotations

import json
import os
import statistics
import time

import numpy as np
import torch

from cfd.scene import load_scene
from pinn.network import GranularPINN
from pinn.residuals import autograd_residuals, jet_residuals
from pinn.losses import TrainingProblem, compiled_loss_terms, total_loss, weighted_total

BLOCKS = 6
STEPS_PER_BLOCK = 3
PROBES = 640


def _problem(scene, points: int, dtype: torch.dtype, seed: int) -> TrainingProblem:
    rng = np.random.default_rng(seed)
    width, height = scene.geometry.width, scene.geometry.height

    def uniform(n):
        return np.stack([rng.uniform(-width / 2, width / 2, n), rng.uniform(0.0, height, n)], axis=1)

    probe_points = uniform(PROBES)
    probe_values = np.stack([
        0.05 * rng.standard_normal(PROBES), rng.uniform(0.5, 2.0, PROBES),
        rng.uniform(0.01, 0.5, PROBES), rng.uniform(1e-4, 1e-2, PROBES)], axis=1)
    return TrainingProblem.from_arrays(scene, uniform(points), probe_points, probe_values, dtype=dtype)


def _stepper(model: GranularPINN, problem: TrainingProblem, residuals_of):
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        total_loss(model, problem, problem.collocation, 0.5, residuals_of)["loss"].backward()
        optimizer.step()

    return step


def _compiled_stepper(model: GranularPINN, problem: TrainingProblem):
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    terms_of = compiled_loss_terms(model, problem, enabled=True)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        weighted_total(terms_of(problem.collocation), 0.5)["loss"].backward()
        optimizer.step()

    return step


def measure(points: int = 4096, dtype: str = "float32", scene_name: str = "pipe", seed: int = 0,
            blocks: int = BLOCKS, steps_per_block: int = STEPS_PER_BLOCK, compiled: bool = True,
            mirror: str = "off") -> dict:
    """Interleaved per-step timings (ms) of the jet steps (eager and, with ``compiled``,
    through torch.compile) and the nested-autograd steps, of the network with ``mirror``
    ("off", or a form of :data:`pinn.network.MIRROR_FORMS`)."""
    torch_dtype = getattr(torch, dtype)
    scene = load_scene(scene_name)
    problem = _problem(scene, points, torch_dtype, seed)
    options = {} if mirror == "off" else {"mirror": True, "mirror_form": mirror}
    jet_model = GranularPINN.for_scene(scene, generator=torch.Generator().manual_seed(seed),
                                       **options).to(torch_dtype)
    autograd_model = GranularPINN.for_scene(scene, **options).to(torch_dtype)
    autograd_model.load_state_dict(jet_model.state_dict())
    steppers = {"jet": _stepper(jet_model, problem, jet_residuals),
                "autograd": _stepper(autograd_model, problem, autograd_residuals)}
    compile_s = None
    if compiled:
        compiled_model = GranularPINN.for_scene(scene, **options).to(torch_dtype)
        compiled_model.load_state_dict(jet_model.state_dict())
        steppers["jet_compiled"] = _compiled_stepper(compiled_model, problem)
        started = time.perf_counter()
        steppers["jet_compiled"]()  # compiles forward and backward
        compile_s = time.perf_counter() - started
    for step in steppers.values():  # warm-up: allocator, first-call overheads
        step()
    times: dict[str, list[float]] = {name: [] for name in steppers}
    for _ in range(blocks):
        for name, step in steppers.items():
            started = time.perf_counter()
            for _ in range(steps_per_block):
                step()
            times[name].append((time.perf_counter() - started) / steps_per_block * 1e3)
    jet_ms = statistics.median(times["jet"])
    autograd_ms = statistics.median(times["autograd"])
    extra = {}
    if compiled:
        compiled_ms = statistics.median(times["jet_compiled"])
        extra = {"jet_compiled_ms": round(compiled_ms, 2), "speedup_compiled": round(autograd_ms / compiled_ms, 2),
                 "compile_s": round(compile_s, 1),
                 "jet_compiled_ms_blocks": [round(t, 1) for t in times["jet_compiled"]]}
    return {
        "bench": "pinn training step",
        "points": points,
        "dtype": dtype,
        "mirror": mirror,
        "threads": torch.get_num_threads(),
        "jet_ms": round(jet_ms, 2),
        "autograd_ms": round(autograd_ms, 2),
        "speedup": round(autograd_ms / jet_ms, 2),
        "blocks": blocks,
        "steps_per_block": steps_per_block,
        "jet_ms_blocks": [round(t, 1) for t in times["jet"]],
        "autograd_ms_blocks": [round(t, 1) for t in times["autograd"]],
        **extra,
        "torch": torch.__version__,
    }


def measure_finish(points: int = 2048, threads: tuple[int, ...] = (1, 2), cg_iterations: int = 10,
                   scene_name: str = "pipe", seed: int = 0) -> dict:
    """The Gauss-Newton finish's cost (:mod:`pinn.gauss_newton`) on the 5 x 60 network in
    float64: one conjugate-gradient iteration (a JVP and a VJP over every row) and one
    Levenberg-Marquardt step of ``cg_iterations`` of them, at m = 4 ``points`` + 4 x 640
    rows (the loss's residual vector, :func:`pinn.losses.residual_vector`), at each
    thread count of ``threads``."""
    from pinn import gauss_newton
    from pinn.losses import residual_vector

    scene = load_scene(scene_name)
    problem = _problem(scene, points, torch.float64, seed)
    model = GranularPINN.for_scene(scene, generator=torch.Generator().manual_seed(seed)).double()
    theta, r, _ = gauss_newton.residual_function(
        model, lambda m: residual_vector(m, problem, problem.collocation, 0.5, jet_residuals))
    saved = torch.get_num_threads()
    rows, timings = int(r(theta).numel()), {}
    try:
        for count in threads:
            torch.set_num_threads(count)
            gauss_newton.lm_direction(r, theta, 1e-3, iterations=1)  # warm-up
            started = time.perf_counter()
            _, _, used = gauss_newton.lm_direction(r, theta, 1e-3, iterations=cg_iterations, tolerance=0.0)
            elapsed = time.perf_counter() - started
            timings[str(count)] = {"lm_step_s": round(elapsed, 2), "cg_iteration_ms": round(1e3 * elapsed / used, 1),
                                   "cg_iterations": used}
    finally:
        torch.set_num_threads(saved)
    return {"bench": "gauss-newton finish", "rows": rows, "parameters": int(theta.numel()), "dtype": "float64",
            "threads": timings, "torch": torch.__version__}


def pinn_main(args) -> int:
    """Adapter for ``pipeline bench pinn [--points N] [--dtype float32|float64] [--threads N]
    [--mirror off|average|even]``."""
    from cfd.errors import BadInput
    from pipeline.train_stage import pick_threads

    if getattr(args, "threads", None) is not None and args.threads < 1:
        raise BadInput(f"--threads {args.threads}: must be at least 1")

    torch.set_num_threads(pick_threads(getattr(args, "threads", None)))
    if getattr(args, "finish", False):
        print(json.dumps(measure_finish(points=int(args.points))))
        return 0
    compiled = os.environ.get("GRANULAR_PINN_BENCH_COMPILE", "1") != "0"
    print(json.dumps(measure(points=int(args.points), dtype=str(args.dtype), compiled=compiled,
                             mirror=getattr(args, "mirror", "off"))))
    return 0
