"""``pipeline study cost --cfd``: what CFD accuracy costs in time.

A ladder of grids (20 x 140, 40 x 280, 80 x 560, 160 x 1120 by default: each a
refinement by 2 of the one before) times convection schemes (first-order upwind and
the bounded second-order van Leer MUSCL scheme), every rung the `pipe` physics run to
t = 10 s and averaged over [5, 10] s by the project's solver. For each rung: wall time,
steps, sweeps, and the L2 relative difference (SPEC section 5) of u_z, eps_s,
theta_s against the finest second-order field, which is averaged conservatively (the
mean of the 2^k x 2^k fine cells a coarse cell covers) onto the coarser grid. Per
scheme, the observed order of convergence of the centreline eps_s at z = 0.75 m from
the three finest grids, p = log2(|f_4h - f_2h| / |f_2h - f_h|), and the Richardson
estimate f_h + (f_h - f_2h) / (2^p - 1) on the 80 x 560 grid. The same reading of whole
fields: per scheme and field, the order in L2, p = log2(d_4h / d_2h) with d_4h the L2
relative difference of the 4h field from the 2h one averaged onto it (and d_2h likewise
from h), and the finest field's own discretisation error that it implies,
d_2h / (2^p - 1): how far that field lies from the grid-converged one, the floor a
reconstruction that solves the continuous equations cannot be scored below. And per
rung, how well it satisfies the continuous steady equations: the developed-region
residual of ``pipeline check --residual`` (:func:`pinn.consistency.field_consistency`),
per equation, relative to its largest term.

Every rung is an ordinary CFD stage (:func:`pipeline.cfd_stage.run_cfd`): it is
skipped when its file is up to date, resumes from its checkpoint after an
interruption, and writes atomically. The rungs live in
``results/studies/cfd_ladder/reference/``; the rung that is the scene itself (for
``pipe``: 80 x 560, van Leer) is its own reference in ``results/reference/``.
Outputs: ``results/studies/cost_cfd_<scene>.{csv,md,png}``.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cfd.errors import BadInput
from cfd.scene import Scene, load_scene, parse_scene
from pinn.consistency import PRIMARY_FIELDS, field_consistency
from pinn.residuals import EQUATIONS
from pipeline import cfd_stage, io, stages
from pipeline.compare import coarsened
from pipeline.score import l2_relative_error

DEFAULT_GRIDS = ((20, 140), (40, 280), (80, 560), (160, 1120))
DEFAULT_SCHEMES = ("upwind", "van_leer")
#: The scalar whose convergence order the study reports: centreline eps_s here.
PROBE_HEIGHT = 0.75
COMPARED = ("u_z", "eps_s", "theta_s")


@dataclass(frozen=True)
class Rung:
    nx: int
    nz: int
    convection: str
    scene: Scene
    path: Path


def parse_grids(text: str) -> tuple[tuple[int, int], ...]:
    """``"20x140,40x280"`` to ((20, 140), (40, 280)); each a refinement by 2."""
    grids = []
    for item in text.split(","):
        try:
            nx, nz = (int(part) for part in item.lower().split("x"))
        except ValueError:
            raise BadInput(f"--grids {text}: '{item}' is not NXxNZ (e.g. 40x280)") from None
        grids.append((nx, nz))
    grids.sort()
    for (nx, nz), (fine_nx, fine_nz) in zip(grids, grids[1:]):
        if (fine_nx, fine_nz) != (2 * nx, 2 * nz):
            raise BadInput(f"--grids {text}: each grid must refine the one before by 2 in both "
                           f"directions ({nx}x{nz} is followed by {fine_nx}x{fine_nz})")
    return tuple(grids)


def rung_scene(base: Scene, nx: int, nz: int, convection: str) -> Scene:
    """``base`` on an nx x nz grid with ``convection``, as TOML text (so the file
    records exactly what ran)."""
    text = base.source_text
    replacements = {f"nx = {base.grid.nx}": f"nx = {nx}", f"nz = {base.grid.nz}": f"nz = {nz}",
                    f'name = "{base.name}"': f'name = "{base.name}_{nx}x{nz}_{convection}"'}
    for old, new in replacements.items():
        if old not in text:
            raise BadInput(f"scene {base.name}: cannot derive the ladder (no line '{old}' in its TOML)")
        text = text.replace(old, new, 1)
    lines = [line for line in text.splitlines() if not line.strip().startswith("convection")]
    if "[solver]" not in (line.strip() for line in lines):
        lines.append("[solver]")  # the table is optional in a scene
    solver_at = [line.strip() for line in lines].index("[solver]")
    lines.insert(solver_at + 1, f'convection = "{convection}"')
    return parse_scene("\n".join(lines) + "\n", origin=f"{base.name} ladder rung {nx}x{nz} {convection}")


def ladder(base: Scene, grids, schemes, results: Path) -> list[Rung]:
    """The rungs, each with the path its field is (or will be) in."""
    rungs = []
    for nx, nz in grids:
        for convection in schemes:
            if (base.grid.nx, base.grid.nz, base.solver.convection) == (nx, nz, convection):
                scene, root = base, results
            else:
                scene, root = rung_scene(base, nx, nz, convection), results / "studies" / "cfd_ladder"
            rungs.append(Rung(nx, nz, convection, scene, cfd_stage.reference_path(scene, root)))
    return rungs


def centreline_value(dataset, name: str, height: float) -> float:
    values = dataset[name].values
    z = dataset[io.Z].values
    nx = values.shape[1]
    row = int(np.argmin(np.abs(z - height)))
    return float(values[row, nx // 2 - 1: nx // 2 + 1].mean())


def observed_order(coarse: float, medium: float, fine: float) -> float | None:
    """p = log2(|f_4h - f_2h| / |f_2h - f_h|), None when the differences do not shrink
    monotonically (no asymptotic range to read an order from)."""
    big, small = abs(coarse - medium), abs(medium - fine)
    if small == 0.0 or big == 0.0 or (coarse - medium) * (medium - fine) < 0.0:
        return None
    return math.log2(big / small)


def run_rungs(rungs: list[Rung]) -> None:
    for rung in rungs:
        if cfd_stage.is_up_to_date(rung.scene, rung.path):
            stages.say(f"study     up to date   {rung.nx}x{rung.nz} {rung.convection}: {rung.path}")
            continue
        stages.say(f"study     cfd          {rung.nx}x{rung.nz} {rung.convection} -> {rung.path}")
        cfd_stage.run_cfd(rung.scene, rung.path.parent.parent, resume=True, progress=True)


def tabulate(rungs: list[Rung]) -> tuple[list[dict], dict]:
    """One row per rung that exists, and per scheme the order and Richardson figures."""
    fields = {(r.nx, r.nz, r.convection): io.read_field(r.path) for r in rungs if r.path.is_file()}
    second_order = [key for key in fields if key[2] != "upwind"]
    if not second_order:
        raise BadInput("study cost --cfd: no second-order rung has been run; nothing to compare against")
    finest = max(second_order)
    truth = fields[finest]
    rows = []
    for rung in rungs:
        key = (rung.nx, rung.nz, rung.convection)
        if key not in fields:
            continue
        dataset = fields[key]
        factor = finest[0] // rung.nx
        attrs = dataset.attrs
        row = {"nx": rung.nx, "nz": rung.nz, "convection": rung.convection,
               "wall_s": float(attrs.get("wall_time_s", float("nan"))), "steps": int(attrs.get("steps", 0)),
               "sweeps": int(attrs.get("sweeps_total", 0)),
               "centre_eps_s_075": centreline_value(dataset, "eps_s", PROBE_HEIGHT),
               "against": f"{finest[0]}x{finest[1]} {finest[2]}"}
        for name in COMPARED:
            row[f"l2_{name}"] = l2_relative_error(dataset[name].values, coarsened(truth[name].values, factor))
        row.update(consistency_row(dataset, rung.scene))
        rows.append(row)
    convergence = {}
    for scheme in sorted({row["convection"] for row in rows}):
        series = sorted((row["nx"], row["centre_eps_s_075"]) for row in rows if row["convection"] == scheme)
        entry = {"grids": [nx for nx, _ in series], "values": [value for _, value in series],
                 "order": None, "richardson_80x560": None}
        if len(series) >= 3:
            (_, coarse), (_, medium), (_, fine) = series[-3:]
            entry["order"] = observed_order(coarse, medium, fine)
            on_80 = dict(series).get(80)
            below_80 = dict(series).get(40)
            if entry["order"] is not None and on_80 is not None and below_80 is not None:
                entry["richardson_80x560"] = on_80 + (on_80 - below_80) / (2 ** entry["order"] - 1)
        entry.update(l2_convergence({key[0]: data for key, data in fields.items() if key[2] == scheme}))
        convergence[scheme] = entry
    return rows, convergence


def consistency_row(dataset, scene: Scene) -> dict[str, float]:
    """``residual_<equation>``: the field's developed-region consistency residual."""
    figures = field_consistency(dataset[io.X].values, dataset[io.Z].values,
                                {name: dataset[name].values for name in PRIMARY_FIELDS}, scene)
    return {f"residual_{equation}": value for equation, value in figures["developed"].items()}


def l2_convergence(fields_by_nx: dict) -> dict:
    """From the three finest of ``{nx: dataset}`` (each refining the one before by 2),
    per compared field the L2 order p = log2(d_4h / d_2h) and the finest field's
    estimated discretisation error d_2h / (2^p - 1) (module docstring); empty when
    fewer than three grids exist, None where the differences do not shrink."""
    if len(fields_by_nx) < 3:
        return {}
    coarse, medium, fine = (fields_by_nx[nx] for nx in sorted(fields_by_nx)[-3:])
    order, error = {}, {}
    for name in COMPARED:
        d_coarse = l2_relative_error(coarse[name].values, coarsened(medium[name].values, 2))
        d_fine = l2_relative_error(medium[name].values, coarsened(fine[name].values, 2))
        p = math.log2(d_coarse / d_fine) if d_coarse > d_fine > 0.0 else None
        order[name] = p
        error[name] = None if p is None else d_fine / (2.0 ** p - 1.0)
    return {"l2_grids": sorted(fields_by_nx)[-3:], "l2_order": order, "l2_error_finest": error}


RESIDUALS = tuple(f"residual_{equation}" for equation in EQUATIONS)
COLUMNS = ("nx", "nz", "convection", "wall_s", "steps", "sweeps", "l2_u_z", "l2_eps_s", "l2_theta_s",
           "centre_eps_s_075", "against") + RESIDUALS


def write_outputs(rows: list[dict], convergence: dict, out: Path, stem: str) -> None:
    csv = [",".join(COLUMNS)]
    for row in rows:
        csv.append(",".join(f"{row[c]:.6e}" if isinstance(row[c], float) else str(row[c]) for c in COLUMNS))
    io.write_bytes_atomic(("\n".join(csv) + "\n").encode(), out / f"{stem}.csv")
    against = rows[0]["against"] if rows else "n/a"
    markdown = [
        f"# What CFD accuracy costs: `{stem}`", "",
        f"Every rung is the `pipe` physics run to t = 10 s on this project's 2-core machine; the L2 "
        f"relative difference is against the finest second-order field ({against}), averaged "
        f"conservatively onto each grid. Made by `pipeline study cost --cfd`.", "",
        "| grid | convection | wall (s) | steps | sweeps | L2 u_z | L2 eps_s | L2 theta_s | centreline eps_s, z = 0.75 m |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        markdown.append(f"| {row['nx']} x {row['nz']} | {row['convection']} | {row['wall_s']:.0f} | {row['steps']} | "
                        f"{row['sweeps']} | {row['l2_u_z']:.2e} | {row['l2_eps_s']:.2e} | {row['l2_theta_s']:.2e} | "
                        f"{row['centre_eps_s_075']:.4f} |")
    markdown += ["", "How well each rung satisfies the continuous steady equations (`pipeline check --residual`: "
                     "RMS residual over the RMS of the equation's largest term, developed region, fourth-order "
                     "differences on the rung's own grid):", "",
                 "| grid | convection | " + " | ".join(EQUATIONS) + " |", "|---|---|" + "---|" * len(EQUATIONS)]
    for row in rows:
        markdown.append(f"| {row['nx']} x {row['nz']} | {row['convection']} | "
                        + " | ".join(f"{row[name]:.3f}" for name in RESIDUALS) + " |")
    markdown += ["", "Observed order of the centreline eps_s at z = 0.75 m (three finest grids of each scheme) "
                     "and its Richardson estimate on 80 x 560:", "",
                 "| convection | grids (nx) | values | observed order | Richardson estimate |", "|---|---|---|---|---|"]
    for scheme, entry in convergence.items():
        order = "n/a" if entry["order"] is None else f"{entry['order']:.2f}"
        estimate = "n/a" if entry["richardson_80x560"] is None else f"{entry['richardson_80x560']:.4f}"
        markdown.append(f"| {scheme} | {', '.join(map(str, entry['grids']))} | "
                        f"{', '.join(f'{v:.4f}' for v in entry['values'])} | {order} | {estimate} |")
    with_l2 = {scheme: entry for scheme, entry in convergence.items() if entry.get("l2_order")}
    if with_l2:
        markdown += ["", "Order in L2 from the three finest grids of each scheme, and the finest field's own "
                         "discretisation error that it implies, d_2h / (2^p - 1) (its distance from the "
                         "grid-converged field):", "",
                     "| convection | grids (nx) | " + " | ".join(f"order {n}" for n in COMPARED) + " | "
                     + " | ".join(f"error {n}" for n in COMPARED) + " |",
                     "|---|---|" + "---|" * (2 * len(COMPARED))]

        def number(value, form):
            return "n/a" if value is None else format(value, form)

        for scheme, entry in with_l2.items():
            markdown.append(f"| {scheme} | {', '.join(map(str, entry['l2_grids']))} | "
                            + " | ".join(number(entry["l2_order"][n], ".2f") for n in COMPARED) + " | "
                            + " | ".join(number(entry["l2_error_finest"][n], ".2e") for n in COMPARED) + " |")
    markdown += ["", f"![error against wall time]({stem}.png)", ""]
    io.write_bytes_atomic("\n".join(markdown).encode(), out / f"{stem}.md")
    _pareto_plot(rows, out / f"{stem}.png", against)


def _pareto_plot(rows: list[dict], path: Path, against: str) -> None:
    from pipeline import figures

    plt = figures.plt
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    markers = {"upwind": "o", "van_leer": "s", "minmod": "^", "mc": "D", "koren": "v"}
    for ax, name in zip(axes, COMPARED):
        for scheme in sorted({row["convection"] for row in rows}):
            points = sorted((row["wall_s"], row[f"l2_{name}"], row["nx"], row["nz"])
                            for row in rows if row["convection"] == scheme and row[f"l2_{name}"] > 0.0)
            if not points:
                continue
            ax.plot([p[0] for p in points], [p[1] for p in points], marker=markers.get(scheme, "o"),
                    label=scheme)
            for wall, error, nx, nz in points:
                ax.annotate(f"{nx}x{nz}", (wall, error), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("CFD wall time (s, 2-core machine)")
        ax.set_title(f"$L_2$ of {figures.LABELS[name]} vs {against}", fontsize=9)
        ax.grid(which="both", alpha=0.3)
        ax.legend(fontsize=8)
    figures._save(figure, path)


def main(args: argparse.Namespace) -> int:
    base = load_scene(args.scene)
    grids = parse_grids(args.grids) if getattr(args, "grids", None) else DEFAULT_GRIDS
    schemes = tuple(args.schemes.split(",")) if getattr(args, "schemes", None) else DEFAULT_SCHEMES
    results = Path(args.out)
    if not getattr(args, "tabulate_only", False):
        run_rungs(ladder(base, grids, schemes, results))
    # --grids and --schemes choose what runs; the table holds every rung on disk, so
    # that one rung run alone (e.g. --schemes upwind) is compared with the finest
    # second-order field of an earlier call instead of finding none
    every_grid = tuple(sorted(set(DEFAULT_GRIDS) | set(grids)))
    every_scheme = tuple(dict.fromkeys(DEFAULT_SCHEMES + schemes))
    rows, convergence = tabulate(ladder(base, every_grid, every_scheme, results))
    stem = f"cost_cfd_{base.name}"
    write_outputs(rows, convergence, results / "studies", stem)
    stages.say(f"study     wrote        {results / 'studies' / stem}.md, .csv, .png")
    return 0
