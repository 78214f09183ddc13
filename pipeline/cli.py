"""The ``pipeline`` command (SPEC section 7).

Exit status: 0 on success, 2 on bad input or bad arguments (one line on stderr naming
the file, the variable and what is wrong, no traceback), 1 on an internal failure.
Each sub-command is a thin adapter: the work lives in the stage modules, imported
only when their command runs so that ``pipeline scenes`` stays instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cfd.errors import BadInput, SolverFailure

PROBE_SETS = ("heights8", "heights6", "heights4", "heights2", "random640")
#: --validate's held-out splits (pipeline.validation.SPLITS, kept here so that parsing
#: the arguments imports nothing heavy)
VALIDATION_SPLITS = ("points", "height", "pairs")
#: bench pinn --mirror: off, or one of pinn.network.MIRROR_FORMS (likewise)
BENCH_MIRRORS = ("off", "average", "even")
RESULTS = Path("results")


class _Parser(argparse.ArgumentParser):
    """argparse, with bad arguments reported as one line and exit status 2."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse's hook
        raise BadInput(f"{self.prog}: {message}")


def _positive_minutes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number of minutes, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pipeline", description="Granular-flow reconstruction with PINNs.")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    commands.add_parser("scenes", help="list the scenes and the effects each switches on")

    run = commands.add_parser("run", help="run one stage, or all of them")
    stages = run.add_subparsers(dest="stage", required=True, parser_class=_Parser)

    def common(stage: argparse.ArgumentParser) -> None:
        stage.add_argument("--scene", default="pipe", help="built-in scene name or TOML path (default: pipe)")
        stage.add_argument("--out", type=Path, default=RESULTS, help="results directory (default: results)")
        stage.add_argument("--quiet", action="store_true",
                           help="no progress (a bar on a terminal, a line every 30 s in a log otherwise)")

    cfd = stages.add_parser("cfd", help="CFD reference -> results/reference/<scene>.nc")
    common(cfd)
    cfd.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    cfd.add_argument("--fine", action="store_true",
                     help="the scene on a grid twice as fine (second order), averaged onto its own grid -> "
                          "results/reference/<scene>_fine.nc: the reference's own error in every score "
                          "(resumes from its checkpoint)")

    def reference(stage: argparse.ArgumentParser) -> None:
        stage.add_argument("--reference", type=Path, metavar="F",
                           help="field file (any solver) used instead of the CFD stage")
        stage.add_argument("--var", action="append", default=[], metavar="NAME=SOURCE",
                           help="with --reference: map a quantity to the file's name, e.g. eps_s=EP_S, "
                                "eps_s=1-EP_G, u_z=U.particles[1], z=y")

    def probes(stage: argparse.ArgumentParser) -> None:
        stage.add_argument("--probes", choices=PROBE_SETS, default="heights8",
                           help="probe strategy (default: heights8)")

    def training(stage: argparse.ArgumentParser) -> None:
        stage.add_argument("--budget", default="default", help="training preset and length (default: default)")
        stage.add_argument("--device", choices=("cpu", "cuda"), default="cpu")

    def time_cap(stage: argparse.ArgumentParser) -> None:
        stage.add_argument("--max-minutes", type=_positive_minutes, default=None, metavar="M",
                           help="stop the training after M minutes of wall time, on purpose: the run is "
                                "recorded as capped and is never up to date for the uncapped command "
                                "(a budget is otherwise its steps on any machine)")

    sample = stages.add_parser("sample", help="probe data -> results/<scene>/<probes>/probes.nc")
    common(sample)
    reference(sample)
    probes(sample)
    sample.add_argument("--seed", type=int, default=0, help="seed of random640 and of the noise")
    sample.add_argument("--noise", type=float, default=0.0, help="relative Gaussian noise per variable")

    train = stages.add_parser("train", help="PINN -> reconstruction.nc and model.h5")
    common(train)
    reference(train)
    probes(train)
    training(train)
    time_cap(train)
    train.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    train.add_argument("--validate", nargs="?", const="points", default=None, choices=VALIDATION_SPLITS,
                       help="also train on the probes less a held-out set and score it -> validation.json: "
                            "points (default) a seeded eighth of the probes, height every probe of one "
                            "interior height, pairs a seeded eighth of the mirror pairs about x = 0")

    score = stages.add_parser("score", help="L2 errors -> scores.json")
    common(score)
    reference(score)
    probes(score)

    report = stages.add_parser("report", help="figures and results/<scene>/report.md")
    common(report)
    reference(report)
    probes(report)

    run_all = stages.add_parser("all", help="every stage that is not up to date")
    common(run_all)
    reference(run_all)
    probes(run_all)
    training(run_all)
    time_cap(run_all)
    run_all.add_argument("--seed", type=int, default=0)
    run_all.add_argument("--noise", type=float, default=0.0)
    run_all.add_argument("--validate", nargs="?", const="points", default=None, choices=VALIDATION_SPLITS,
                         help="add the held-out probe validation (validation.json; a second training): "
                              "points (default), height or pairs, as for run train")

    check = commands.add_parser("check", help="validate an external field file")
    check.add_argument("file", type=Path)
    check.add_argument("--var", action="append", default=[], metavar="NAME=SOURCE",
                       help="map a quantity to the file's name, e.g. eps_s=EP_S, eps_s=1-EP_G, "
                            "u_z=U.particles[1], z=y")
    check.add_argument("--scene", default=None,
                       help="scene whose material checks eps_s < eps_max and whose equations --residual "
                            "uses (default: the scene the file records, else pipe)")
    check.add_argument("--residual", action="store_true",
                       help="how well the field satisfies the scene's steady KTGF equations")
    check.add_argument("--developed-from", type=float, default=None, metavar="Z",
                       help="with --residual: height (m) where the developed region starts "
                            "(default: 0.15/0.84 of the field's height)")
    check.add_argument("--bands", type=int, default=None, metavar="N",
                       help="with --residual: the residual over N equal z-bands too (default: 8)")
    check.add_argument("--json", action="store_true", help="with --residual: one JSON line")
    check.add_argument("--plot", type=Path, default=None, metavar="PNG",
                       help="with --residual: also draw each equation's residual map to this PNG file")

    compare = commands.add_parser("compare", help="L2 relative difference of two field files, any nested grids")
    compare.add_argument("a", type=Path, metavar="A.nc", help="the reference field file")
    compare.add_argument("b", type=Path, metavar="B.nc", help="the field file measured against A")
    compare.add_argument("--var", action="append", default=[], metavar="NAME=SOURCE",
                         help="map a quantity to the name both files use, e.g. eps_s=1-EP_G")
    compare.add_argument("--var-a", action="append", default=[], metavar="NAME=SOURCE",
                         help="as --var, for A alone")
    compare.add_argument("--var-b", action="append", default=[], metavar="NAME=SOURCE",
                         help="as --var, for B alone")
    compare.add_argument("--scene", default=None,
                         help="scene whose material reads both files and gives the derived fields "
                              "(default: the scene A records, else pipe)")
    compare.add_argument("--bands", type=int, default=None, metavar="N",
                         help="equal z-bands of the compared grid (default: 8)")
    compare.add_argument("--json", action="store_true", help="one JSON line")

    predict = commands.add_parser("predict", help="evaluate a trained model.h5 on any grid or at points")
    predict.add_argument("model", type=Path)
    where = predict.add_mutually_exclusive_group()
    where.add_argument("--grid", help="NXxNZ cell centres over the scene's domain")
    where.add_argument("--points", type=Path, help="CSV file with columns x, z (m)")
    predict.add_argument("--out", type=Path, required=True, help="NetCDF file to write")
    predict.add_argument("--scene", default=None,
                         help="scene (default: the one recorded beside the model, else pipe)")

    study = commands.add_parser("study", help="sparsity or cost studies -> results/studies/")
    study.add_argument("kind", choices=("sparsity", "cost"))
    study.add_argument("--scheduler", help="address of a dask.distributed scheduler whose workers share "
                                           "this file system (the [distributed] extra)")
    study.add_argument("--workers", type=int, default=1,
                       help="a dask LocalCluster of N worker processes (default: 1, run here)")
    study.add_argument("--seeds", type=int, default=1, help="sparsity: seeds 0 .. N-1 per case (default: 1)")
    study.add_argument("--noise", dest="noise_levels", default="0",
                       help="sparsity: probe noise levels, e.g. 0,0.01,0.05,0.1 (default: 0)")
    study.add_argument("--scene", default="pipe")
    study.add_argument("--out", type=Path, default=RESULTS)
    study.add_argument("--quiet", action="store_true",
                       help="no progress of each case's training (run here: a bar on a terminal, a line "
                            "every 30 s in a log); the study's own lines stay")
    study.add_argument("--cfd", action="store_true",
                       help="cost: the CFD grid x convection-scheme ladder instead of the PINN budgets")
    study.add_argument("--grids", help="with --cfd: NXxNZ,... each refining the one before by 2 "
                                       "(default: 20x140,40x280,80x560,160x1120)")
    study.add_argument("--schemes", help="with --cfd: convection schemes (default: upwind,van_leer)")
    study.add_argument("--budgets", help="cost (PINN): budgets, e.g. quick,default (default: quick,default,long)")
    study.add_argument("--engines", help="cost (PINN): residual engines, e.g. jets-compiled "
                                         "(default: autograd,jets,jets-compiled)")
    study.add_argument("--validate", nargs="?", const="points", default=None, choices=VALIDATION_SPLITS,
                       help="sparsity: each case's held-out probe validation too (validation.json; a second "
                            "training per case): points (default) or pairs; height has no interior height to "
                            "hold out in heights2 or random640")
    study.add_argument("--tabulate-only", action="store_true",
                       help="with --cfd: tabulate the rungs already run; sparsity: the cases already "
                            "scored and up to date, naming the rest; run none")
    reference(study)
    training(study)

    bench = commands.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("target", choices=("pinn", "cfd"))
    bench.add_argument("--points", type=int, default=4096)
    bench.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    bench.add_argument("--threads", type=int, default=None,
                       help="pinn: torch threads (default: as training picks them)")
    bench.add_argument("--finish", action="store_true",
                       help="pinn: the Gauss-Newton finish's cost per CG iteration and per Levenberg-Marquardt "
                            "step at 1 and 2 threads, float64, m = 4 x --points + 2560 rows")
    bench.add_argument("--mirror", choices=BENCH_MIRRORS, default="off",
                       help="pinn: the network's mirror symmetry (two-pass average, or one even pass)")
    return parser


def _list_scenes() -> int:
    from cfd.scene import builtin_scene_names, load_scene

    for name in builtin_scene_names():
        scene = load_scene(name)
        grid = f"{scene.grid.nx}x{scene.grid.nz}"
        walls = "" if scene.walls.velocity == "no-slip" else f"  walls: {scene.walls.velocity}"
        correction = "" if scene.solver.correction == "simple" else f"  correction: {scene.solver.correction}"
        expect = f"  expect: {scene.expect.outcome}" if scene.expect.outcome else ""
        print(f"{name:<32} {grid:>8}  convection: {scene.solver.convection:<8}  "
              f"effects: {', '.join(scene.effects.names()) or 'none'}{walls}{correction}{expect}")
    return 0


def dispatch(args: argparse.Namespace) -> int:
    if args.command == "scenes":
        return _list_scenes()
    if args.command == "bench" and args.target == "pinn":
        from pipeline import bench

        return bench.pinn_main(args)
    if args.command == "bench" and args.target == "cfd":
        from pipeline import cfd_stage

        return cfd_stage.bench_main(args)
    if args.command == "compare":
        from pipeline import compare

        return compare.main(args)
    if args.command == "predict":
        from pipeline import predict

        return predict.main(args)
    if args.command == "study":
        from pipeline import studies

        return studies.main(args)
    from pipeline import stages

    return stages.main(args)


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return dispatch(args)
    except BadInput as error:
        print(f"pipeline: error: {error}", file=sys.stderr)
        return 2
    except SolverFailure as error:
        print(f"pipeline: solver failed: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("pipeline: interrupted; `pipeline run all` picks up where it stopped "
              "(a single stage: add --resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
