"""``pipeline run cfd``: the CFD reference, ``results/reference/<scene>.nc``.

The solver (:mod:`cfd.solver`) does the numerics and never touches a file; this stage
hands it a checkpoint callable (HDF5 via h5py under ``results/reference/checkpoints/``,
written atomically) and a progress callable (a tqdm bar), writes the time-averaged
field through :mod:`pipeline.io` with its provenance, and prints a summary: mass
balance, symmetry about x = 0 and steadiness over the averaging window.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from cfd import solver
from cfd.errors import BadInput
from cfd.scene import Scene, load_scene, parse_scene
from pipeline import io
from pipeline.progress import LogLines, eta_text, on_terminal

#: The attribute that names the solver version a reference was made with.
SOLVER_VERSION_ATTR = "cfd_solver_version"
BENCH_SCENES = ("pipe_tiny", "pipe_coarse")
#: ``bench cfd`` also runs this scene with this looser linear tolerance beside the
#: scene's own (:data:`cfd.linear.REUSE_TOLERANCE` unless it sets one).
TOLERANCE_BENCH_SCENE = "pipe_coarse"
LOOSE_LINEAR_TOLERANCE = 1.0e-6
TOLERANCE_COMPARED = ("u_z", "eps_s", "theta_s")


def reference_path(scene: Scene, results_root: Path) -> Path:
    return Path(results_root) / "reference" / f"{scene.name}.nc"


def checkpoint_path(scene: Scene, results_root: Path) -> Path:
    return Path(results_root) / "reference" / "checkpoints" / f"{scene.name}.h5"


def is_up_to_date(scene: Scene, path: Path) -> bool:
    """The reference exists and was made from this scene text by this solver version."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        attrs = io.open_dataset(path).attrs
    except BadInput:
        return False
    return (attrs.get("scene_sha256") == scene.content_hash
            and str(attrs.get(SOLVER_VERSION_ATTR)) == solver.solver_version(scene))


# --------------------------------------------------------------------------- checkpoints

def save_checkpoint(state: solver.SolverState, scene: Scene, path: Path) -> Path:
    """Write ``state`` to ``path`` (HDF5): a temporary file beside it, then a rename."""
    import h5py

    with io.atomic_output(path) as temporary:
        with h5py.File(temporary, "w") as store:
            store.attrs["scene_sha256"] = scene.content_hash
            store.attrs[SOLVER_VERSION_ATTR] = solver.solver_version(scene)
            for key in ("t", "dt", "step", "weight", "samples", "outflow_sum"):
                store.attrs[key] = getattr(state, key)
            for group_name in ("fields", "sums", "squares"):
                group = store.create_group(group_name)
                for name, values in getattr(state, group_name).items():
                    group.create_dataset(name, data=values)
            counters = store.create_group("counters")
            for name, value in state.counters.items():
                counters.attrs[name] = float(value)
    return Path(path)


def load_checkpoint(scene: Scene, path: Path) -> solver.SolverState:
    """Read a checkpoint made from this scene by this solver version."""
    import h5py

    with h5py.File(path, "r") as store:
        if store.attrs["scene_sha256"] != scene.content_hash:
            raise BadInput(f"{path}: checkpoint was made from another version of scene {scene.name!r}; "
                           f"it cannot be continued")
        version = solver.solver_version(scene)
        if str(store.attrs[SOLVER_VERSION_ATTR]) != version:
            raise BadInput(f"{path}: checkpoint was made by solver version {store.attrs[SOLVER_VERSION_ATTR]}, "
                           f"this is {version}")
        groups = {name: {key: np.array(store[name][key]) for key in store[name]}
                  for name in ("fields", "sums", "squares")}
        counters = {key: float(value) for key, value in store["counters"].attrs.items()}
        return solver.SolverState(
            t=float(store.attrs["t"]), dt=float(store.attrs["dt"]), step=int(store.attrs["step"]),
            weight=float(store.attrs["weight"]), samples=int(store.attrs["samples"]),
            outflow_sum=float(store.attrs["outflow_sum"]), counters=counters, **groups,
        )


# --------------------------------------------------------------------------- the stage

class _ProgressBar:
    """Progress over simulated time: t, dt, sweeps, the last sweep change, an ETA; a
    tqdm bar on a terminal, a line every 30 s in a log (:mod:`pipeline.progress`)."""

    def __init__(self, scene: Scene, start: float, enabled: bool):
        self.bar = self.lines = None
        self.end, self.start = scene.time.end, start
        if enabled and on_terminal():
            from tqdm import tqdm

            self.bar = tqdm(total=scene.time.end, initial=start, unit="s(sim)", desc=f"cfd {scene.name}",
                            bar_format="{l_bar}{bar}| {n:.3f}/{total:.1f} s [{elapsed}<{remaining}] {postfix}",
                            file=sys.stderr, dynamic_ncols=True)
        elif enabled:
            self.lines = LogLines(f"cfd {scene.name}")
        self.position = start

    def __call__(self, info: dict) -> None:
        if self.lines is not None and "rejected" not in info:
            self.lines.maybe(lambda: (
                f"t = {info['t']:.4f} / {self.end:g} s, dt = {info['dt']:.2e} s, step {info['step']}, "
                f"sweeps {info['sweeps']}, change {info['change']:.1e}, ETA "
                f"{eta_text(info['t'] - self.start, self.end - self.start, self.lines.elapsed())}"))
        if self.bar is None:
            return
        if "rejected" in info:
            self.bar.set_postfix_str(f"dt={info['dt']:.2e} REJECTED: {info['rejected'][:60]}")
            return
        self.bar.update(info["t"] - self.position)
        self.position = info["t"]
        self.bar.set_postfix_str(f"t={info['t']:.4f} dt={info['dt']:.2e} sweeps={info['sweeps']} "
                                 f"change={info['change']:.1e}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_cfd(scene: Scene, results_root: Path, resume: bool = False, progress: bool = True,
            backend: str = "direct") -> Path:
    """Solve ``scene`` and write ``results/reference/<scene>.nc``; returns its path.

    With ``resume``, continues from the scene's checkpoint when there is one; a
    checkpoint made from another scene text or solver version cannot be continued, so
    the run says so and starts from t = 0 (``run all`` and the studies always resume,
    and would otherwise stop at every old checkpoint). A solver failure raises
    :class:`cfd.errors.SolverFailure` and writes no reference file.
    """
    results_root = Path(results_root)
    checkpoint_file = checkpoint_path(scene, results_root)
    state = None
    if resume and checkpoint_file.is_file():
        try:
            state = load_checkpoint(scene, checkpoint_file)
        except BadInput as stale:
            print(f"pipeline: {stale}; starting {scene.name} from t = 0 instead", file=sys.stderr)
        else:
            print(f"resuming {scene.name} from {checkpoint_file} at t = {state.t:.4f} s", file=sys.stderr)
    bar = _ProgressBar(scene, state.t if state else 0.0, progress)
    try:
        result = solver.run(scene, state=state, progress=bar,
                            checkpoint=lambda s: save_checkpoint(s, scene, checkpoint_file),
                            backend=backend)
    finally:
        bar.close()
    save_checkpoint(result.state, scene, checkpoint_file)
    dataset = reference_dataset(scene, result)
    path = io.write_atomic(dataset, reference_path(scene, results_root))
    print(summary(scene, result, path))
    return path


def diagnostics(scene: Scene, result: solver.SolverResult) -> dict[str, float]:
    """Mass balance, symmetry and steadiness of a run, as plain numbers."""
    mean = result.mean
    symmetry = max(
        float(np.max(np.abs(mean[name] + (1.0 if name == "u_x" else -1.0) * mean[name][:, ::-1])))
        / (float(np.max(np.abs(mean[name]))) + 1e-300)
        for name in solver.PRIMARY
    )
    steadiness = {f"temporal_std_max_{name}": float(np.max(result.std[name])) for name in solver.PRIMARY}
    steadiness_relative = max(
        float(np.max(result.std[name])) / (float(np.max(np.abs(mean[name]))) + 1e-300) for name in solver.PRIMARY
    )
    return {
        "mass_in_kg_per_m_s": result.mass_in,
        "mass_out_kg_per_m_s": result.mass_out_mean,
        "mass_out_final_kg_per_m_s": result.mass_out_final,
        "mass_balance_relative": abs(result.mass_out_mean - result.mass_in) / result.mass_in,
        "mass_balance_final_relative": abs(result.mass_out_final - result.mass_in) / result.mass_in,
        "symmetry_relative": symmetry,
        "steadiness_relative": steadiness_relative,
        **steadiness,
    }


def reference_dataset(scene: Scene, result: solver.SolverResult):
    """The SPEC section 6 Dataset of a run: the window average, the derived fields, the
    temporal standard deviation of each unknown and the provenance."""
    import fipy

    counters = result.state.counters
    steps = result.state.step
    fields = io.add_derived({name: result.mean[name] for name in solver.PRIMARY}, scene.material)
    window = scene.time
    numbers = diagnostics(scene, result)
    attrs = {
        **io.scene_attributes(scene),
        SOLVER_VERSION_ATTR: solver.solver_version(scene),
        "solver_backend": "direct five-point assembly + SuperLU (FiPy terms as the reference backend)",
        "fipy_version": fipy.__version__,
        "project_version": io.project_version(),
        "assembled_terms": ", ".join(result.terms),
        "convection_scheme": scene.solver.convection,
        "theta_relaxation": scene.solver.theta_relaxation,
        "solids_fraction_correction": scene.solver.correction,
        "averaging_window_start_s": window.average_start,
        "averaging_window_end_s": window.average_end,
        "averaging_samples": result.samples,
        "averaging": "dt-weighted time average of the end-of-step states over the window",
        "simulated_time_s": result.state.t,
        "wall_time_s": float(counters["wall_s"]),
        "steps": steps,
        "steps_rejected": int(counters["steps_rejected"]),
        "dt_first_attempt_s": float(counters.get("dt_first_attempt", scene.solver.dt_initial)),
        "sweeps_total": int(counters["sweeps_total"]),
        "dt_min_s": float(counters["dt_min_used"]),
        "dt_max_s": float(counters["dt_max_used"]),
        "dt_mean_s": result.state.t / max(steps, 1),
        "clip_eps_low": int(counters["clip_eps_low"]),
        "clip_eps_high": int(counters["clip_eps_high"]),
        "clip_theta_low": int(counters["clip_theta_low"]),
        # a number that could not be measured (e.g. the final outflow of a run resumed
        # after its end) is left out rather than written as NaN
        **{key: value for key, value in numbers.items() if np.isfinite(value)},
    }
    dataset = io.field_dataset(
        scene.x_centres, scene.z_centres, fields,
        title=f"KTGF granular pipe flow, scene {scene.name}: time average over "
              f"[{window.average_start}, {window.average_end}] s",
        source=f"granular-pinn {io.project_version()} cfd solver v{solver.solver_version(scene)} (FiPy {fipy.__version__})",
        history=f"pipeline run cfd --scene {scene.name}",
        attrs=attrs,
    )
    for name in solver.PRIMARY:
        units, long_name = io.PRIMARY[name]
        std = result.std[name]
        if not np.all(np.isfinite(std)):
            raise ValueError(f"{name}: non-finite temporal standard deviation")
        dataset[f"{name}_temporal_std"] = (
            (io.Z, io.X), std,
            {"units": units, "long_name": f"temporal standard deviation of the {long_name} over the window"},
        )
    return dataset


def summary(scene: Scene, result: solver.SolverResult, path: Path | None = None) -> str:
    numbers = diagnostics(scene, result)
    counters = result.state.counters
    lines = [
        f"cfd {scene.name}: t = {result.state.t:.3f} s in {result.state.step} steps "
        f"({int(counters['steps_rejected'])} rejected, {int(counters['sweeps_total'])} sweeps), "
        f"wall {counters['wall_s']:.1f} s, {counters['wall_s'] / max(result.state.step, 1):.3f} s/step",
        f"  dt in [{counters['dt_min_used']:.3g}, {counters['dt_max_used']:.3g}] s; "
        f"clips: eps<0 {int(counters['clip_eps_low'])}, eps high {int(counters['clip_eps_high'])}, "
        f"theta floor {int(counters['clip_theta_low'])}",
        f"  mass balance: in {numbers['mass_in_kg_per_m_s']:.6g}, out (window mean) "
        f"{numbers['mass_out_kg_per_m_s']:.6g} kg m-1 s-1, relative {numbers['mass_balance_relative']:.2e}",
        f"  symmetry about x = 0: {numbers['symmetry_relative']:.2e} (relative)",
        f"  steadiness over [{scene.time.average_start}, {scene.time.average_end}] s "
        f"({result.samples} samples): max temporal std / max |mean| = {numbers['steadiness_relative']:.2e}",
    ]
    if path is not None:
        lines.append(f"  wrote {path}")
    return "\n".join(lines)


def main(args) -> int:
    scene = load_scene(args.scene)
    path = reference_path(scene, args.out)
    if not args.resume and is_up_to_date(scene, path):
        print(f"{path} is up to date (scene {scene.name}, solver v{solver.solver_version(scene)}); nothing to do")
        return 0
    run_cfd(scene, args.out, resume=args.resume, progress=True)
    return 0


def linear_tolerance_scene(base: Scene, tolerance: float) -> Scene:
    """``base`` with ``[solver] linear_tolerance = tolerance``, as TOML text (the line
    replaced where the scene has one, added to its ``[solver]`` table otherwise), so
    that the scene differs from ``base`` in that setting alone."""
    lines = [line for line in base.source_text.splitlines()
             if not line.strip().startswith("linear_tolerance")]
    if "[solver]" not in (line.strip() for line in lines):
        lines.append("[solver]")  # the table is optional in a scene
    solver_at = [line.strip() for line in lines].index("[solver]")
    lines.insert(solver_at + 1, f"linear_tolerance = {tolerance!r}")
    return parse_scene("\n".join(lines) + "\n",
                       origin=f"{base.name} with linear_tolerance = {tolerance!r}", default_name=base.name)


def bench_main(args) -> int:
    """Seconds per step, sweeps per step and total wall time of the small scenes with
    each convection scheme (upwind and the scene's own second-order one; full 10 s
    runs, no file written), and the recorded figure of the committed reference. Then
    :data:`TOLERANCE_BENCH_SCENE` with its own linear tolerance beside
    :data:`LOOSE_LINEAR_TOLERANCE`: wall and CPU time (the CPU time of this process
    reads the same on a busy machine), steps, sweeps, and the L2 relative difference
    (SPEC section 5) of the loose run's fields against the scene's own."""
    from pipeline.score import l2_relative_error

    print(f"{'scene':<14} {'grid':>8} {'convection':>10} {'steps':>6} {'sweeps':>7} {'sweeps/step':>11} "
          f"{'wall_s':>9} {'s/step':>8}")

    def line(name, scene, convection, steps, sweeps, wall, note=""):
        steps, sweeps = max(steps, 1), max(sweeps, 1)
        print(f"{name:<14} {scene.grid.nx}x{scene.grid.nz:<5} {convection:>10} {steps:>6} {sweeps:>7} "
              f"{sweeps / steps:>11.2f} {wall:>9.1f} {wall / steps:>8.3f}{note}", flush=True)

    def timed(run_scene):
        started, cpu_started = time.perf_counter(), time.process_time()
        result = solver.run(run_scene)
        return result, time.perf_counter() - started, time.process_time() - cpu_started

    own_tolerance_run = None
    for name in BENCH_SCENES:
        scene = load_scene(name)
        for convection in dict.fromkeys(("upwind", scene.solver.convection)):
            variant = dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, convection=convection))
            run = timed(variant)
            result, wall, _ = run
            line(name, variant, convection, result.state.step, int(result.state.counters["sweeps_total"]), wall)
            if name == TOLERANCE_BENCH_SCENE and convection == scene.solver.convection:
                own_tolerance_run = run
    for name in ("pipe",):
        scene = load_scene(name)
        path = reference_path(scene, getattr(args, "out", Path("results")))
        if path.is_file():
            attrs = io.open_dataset(path).attrs
            line(name, scene, str(attrs.get("convection_scheme", "upwind")), int(attrs.get("steps", 0)),
                 int(attrs.get("sweeps_total", 0)), float(attrs.get("wall_time_s", float("nan"))),
                 f"  (recorded in {path})")

    scene = load_scene(TOLERANCE_BENCH_SCENE)
    loose = linear_tolerance_scene(scene, LOOSE_LINEAR_TOLERANCE)
    if own_tolerance_run is None:  # the loop above ran it unless the scene left BENCH_SCENES
        own_tolerance_run = timed(scene)
    loose_run = timed(loose)
    print(f"\n{TOLERANCE_BENCH_SCENE} ({scene.solver.convection}), linear tolerance of the solves that reuse "
          f"LU factors; L2 of each run's fields against the scene's own tolerance:")
    print(f"{'linear_tolerance':<18} {'steps':>6} {'sweeps':>7} {'wall_s':>9} {'cpu_s':>9} {'s/step':>8} "
          + " ".join(f"{'L2 ' + name:>11}" for name in TOLERANCE_COMPARED))
    reference = own_tolerance_run[0].mean
    for label, (result, wall, cpu) in ((f"{scene.solver.linear_tolerance:.0e} (scene)", own_tolerance_run),
                                       (f"{LOOSE_LINEAR_TOLERANCE:.0e}", loose_run)):
        steps = max(result.state.step, 1)
        differences = " ".join(f"{l2_relative_error(result.mean[name], reference[name]):>11.2e}"
                               for name in TOLERANCE_COMPARED)
        print(f"{label:<18} {steps:>6} {int(result.state.counters['sweeps_total']):>7} {wall:>9.1f} "
              f"{cpu:>9.1f} {wall / steps:>8.3f} {differences}", flush=True)
    return 0


__all__ = ["run_cfd", "is_up_to_date", "main", "bench_main", "linear_tolerance_scene", "save_checkpoint",
           "load_checkpoint", "reference_dataset", "diagnostics", "summary"]
