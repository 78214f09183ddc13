"""``results/<case>/report.md``: what was run, the figures, and the scores beside the
paper's (SPEC section 5).

Every number in the report is read from the run's own files (``scores.json``,
``run.json``, the attributes of ``reconstruction.nc`` and the reference); the paper's
figures are the fixed table of SPEC section 5 below.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from pipeline import io
from pipeline.score import PAPER_FULL_FIELD
from pipeline.sample import ANALYSIS_HEIGHTS

#: Bumped when the report's layout changes, so that an old report is rewritten.
REPORT_VERSION = 10

#: The paper's range over the four analysis heights (SPEC section 5).
PAPER_HEIGHTS = {
    "heights8": {"u_z": (6.9e-3, 4.5e-3), "eps_s": (6.5e-3, 5.7e-3), "theta_s": (1.2e-2, 4.8e-3)},
    "random640": {"mu_s": (8.6e-2, 3.1e-2), "k_s": (8.6e-2, 3.1e-2), "gamma_s": (8.6e-2, 3.1e-2),
                  "p_kin": (1.9e-2, 1.5e-2), "p_col": (1.2e-1, 6.0e-2)},
}
FIGURE_CAPTIONS = (
    ("contours_u_x.png", "Radial velocity u_x: CFD, PINN, absolute error; probes dashed or dotted"),
    ("contours_u_z.png", "Axial velocity u_z"),
    ("contours_eps_s.png", "Solid volume fraction eps_s"),
    ("contours_theta_s.png", "Granular temperature theta_s (log colour scale)"),
    ("profiles.png", "Radial profiles at the analysis heights, PINN (dashed) against CFD (solid)"),
    ("l2_full_field.png", "Full-field L2 relative errors"),
    ("l2_heights.png", "L2 relative errors at the analysis heights"),
    ("training_history.png", "Training history: loss terms, w_data, full-field L2 against wall time"),
    ("seed_spread.png", "Where the seeds' reconstructions part: their standard deviation over the RMS of their mean, "
                        "from the reconstructions alone"),
)



def capped_text(capped: dict | None) -> str:
    """The report's note on a run stopped by the user's time cap; "" for a full run."""
    if not capped:
        return ""
    planned = capped.get("iterations_planned")
    of = f" of {planned}" if planned is not None else ""
    return f" (stopped at step {capped['iterations']}{of} by --max-minutes {capped['max_minutes']:g})"

def _number(value) -> str:
    return "n/a" if value is None else f"{value:.2e}"


def _attributes(path: Path) -> dict:
    """Global attributes of a NetCDF file, without reading its data."""
    if not path.is_file():
        return {}
    import netCDF4

    with netCDF4.Dataset(path) as handle:
        return {name: handle.getncattr(name) for name in handle.ncattrs()}


#: The project's code: what a result's provenance calls uncommitted changes when changed.
CODE_PATHS = ("cfd", "pinn", "pipeline", "pyproject.toml")


def code_state() -> tuple[str | None, list[str]]:
    """The commit of the code that is running (not of the current directory: an
    editable install runs its own tree) and its files changed since; (None, []) outside
    a git checkout. The results that a run writes beside the code are not changes."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=5).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--", *CODE_PATHS], cwd=root,
                                capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return None, []
    if not head:
        return None, []
    return head, sorted(line[3:] for line in status.splitlines() if line.strip())


def code_commit() -> str:
    """:func:`code_state` in words, for a report or a study table: the commit, and the
    files changed since if any. It names the commit, never a path of the machine."""
    head, changed = code_state()
    if head is None:
        return "unknown (not a git checkout)"
    return f"{head}, with uncommitted changes in {', '.join(changed)}" if changed else head


def recorded_preset(path: Path) -> dict:
    """The training preset a ``model.h5`` records (``settings_json``), {} when it records
    none or cannot be read."""
    if not path.is_file():
        return {}
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            settings = handle.attrs.get("settings_json")
    except OSError:
        return {}
    return json.loads(settings).get("preset", {}) if settings else {}


def recipe_row(member) -> str:
    """The preset that trained a run and what it knew beyond the probes and the
    equations: the scene's wall conditions when it took them (``walls``), else none."""
    preset = recorded_preset(member.model_path)
    if not preset:
        return "n/a (model.h5 records no preset)"
    walls = ("the scene's wall conditions as residuals (`walls`)" if preset.get("walls")
             else "none (no boundary conditions, as in the paper)")
    return f"`{preset.get('name', 'n/a')}`; beyond the probes and the equations: {walls}"


def consistency_figures(path: Path, scene) -> dict | str:
    """``pipeline check --residual``'s figures of the field file at ``path`` against the
    scene's equations (:func:`pinn.consistency.field_consistency`), or why there are none."""
    from pinn.consistency import PRIMARY_FIELDS, field_consistency

    try:
        field, _ = io.read_any_field(path, scene.material)
        fields = {name: field[name].values for name in PRIMARY_FIELDS}
        return field_consistency(field[io.X].values, field[io.Z].values, fields, scene)
    except (ValueError, IndexError) as error:  # BadInput is a ValueError: a file it cannot read
        return f"n/a ({error})"


def consistency_lines(reconstruction: dict | str, reference: dict | str) -> list[str]:
    """How well the reconstruction satisfies the steady KTGF equations on the reference
    grid, beside the reference's own figure: the part of a run's quality that a user
    without the reference can measure everywhere, not only at held-out probes."""
    lines = ["Physics consistency on the reference grid (`pipeline check --residual`: each equation's RMS "
             "residual over the RMS of its largest term, 0 for a field that solves the equations, about 1 "
             "for one that ignores them; the reconstruction's needs no reference field; the reference's, "
             "beside it, is what a converged CFD solution reads on this grid):", ""]
    if isinstance(reconstruction, str):
        return lines + [f"Reconstruction: {reconstruction}", ""]
    region = f"developed (z > {reconstruction['developed_from_z']:.3g} m)"
    lines += [f"| equation | reconstruction, {region} | reconstruction, whole | reference, {region} "
              f"| reference, whole |", "|---|---|---|---|---|"]
    for equation in reconstruction["developed"]:
        own = [f"{reconstruction[part][equation]:.3g}" for part in ("developed", "whole")]
        theirs = (["n/a", "n/a"] if isinstance(reference, str)
                  else [f"{reference[part][equation]:.3g}" for part in ("developed", "whole")])
        lines.append(f"| {equation} | " + " | ".join(own + theirs) + " |")
    if isinstance(reference, str):
        lines += ["", f"Reference: {reference}"]
    return lines + [""]


def _seconds(value) -> str:
    if value is None:
        return "n/a"
    value = float(value)
    return f"{value:.0f} s ({value / 60:.1f} min)" if value >= 60 else f"{value:.1f} s"


def run_table(case, member) -> list[str]:
    """What was run for one probe strategy (``member``: its run's case), as a Markdown table."""
    probes = member.probes
    scores = json.loads(member.scores_path.read_text())
    log = json.loads(member.run_log_path.read_text()) if member.run_log_path.is_file() else {}
    stages = log.get("stages", {})
    train = stages.get("train", {})
    recon = _attributes(member.reconstruction_path)
    probe_attrs = _attributes(member.probes_path)
    reference = _attributes(case.reference_path)
    scene = case.scene
    budget = recon.get("budget", train.get("budget", "n/a"))
    device = recon.get("device", train.get("device", "n/a"))
    points = probe_attrs.get("fraction_sampled")
    cells = probe_attrs.get("grid_cells")
    sampled = "n/a" if points is None or cells is None else \
        f"{round(points * cells)} points, {100 * points:.2f} % of {cells} cells"
    rows = [
        ("scene", f"`{scene.name}` ({scene.grid.nx} x {scene.grid.nz} cells; effects: "
                  f"{', '.join(scene.effects.names()) or 'none'}; sha256 {scene.content_hash[:12]})"),
        ("reference", f"`{case.reference_path}` ({reference.get('source', 'n/a')})"
                      + (f"; CFD wall time {_seconds(reference['wall_time_s'])} for "
                         f"{float(reference.get('simulated_time_s', float('nan'))):.2f} s simulated, "
                         f"{reference.get('averaging_samples', 'n/a')} samples averaged over "
                         f"[{reference.get('averaging_window_start_s', '?')}, "
                         f"{reference.get('averaging_window_end_s', '?')}] s"
                         if "wall_time_s" in reference else "")),
        ("probes", f"`{probes}`, {sampled}, seed {probe_attrs.get('seed', 'n/a')}, "
                   f"noise {probe_attrs.get('noise', 'n/a')}"),
        ("budget", f"`{budget}` on {device}"),
        ("recipe", recipe_row(member)),
        ("training", f"{_seconds(scores.get('wall_s'))}, {scores.get('iterations', 'n/a')} iterations"
                     + capped_text(scores.get("capped"))),
        ("stage wall times", (", ".join(f"{name} {_seconds(entry.get('wall_s'))}"
                                        for name, entry in stages.items())
                              + f"; total {_seconds(sum(e.get('wall_s') or 0.0 for e in stages.values()))}")
         if stages else "n/a"),
        ("machine", recon.get("machine", log.get("machine", "n/a"))),
    ]
    lines = ["| | |", "|---|---|"] + [f"| {key} | {value} |" for key, value in rows]
    return lines


#: How scores.json's baseline interpolated the probes, in words.
BASELINE_METHODS = {
    "linear-in-z": "linear in z between the probe rows, each row held beyond the outermost ones",
    "thin-plate-spline": "a thin-plate-spline RBF through the probes, in x and z scaled to a unit square",
}


def baseline_lines(scores: dict) -> list[str]:
    """What the baseline is and what the physics buys over it: for each quantity, the
    baseline's full-field L2 over this run's (above 1, the PINN beats interpolating the
    probes alone)."""
    baseline = scores.get("baseline")
    if not baseline:
        return ["Baseline: n/a (these scores predate it; `pipeline run score` adds it)."]
    method = BASELINE_METHODS.get(baseline.get("method"), baseline.get("method", "n/a"))
    ratios = []
    for name in io.SCORED:
        ours, theirs = scores["full_field"].get(name), baseline["full_field"].get(name)
        if ours and theirs is not None:
            ratios.append(f"`{name}` {theirs / ours:.3g}")
    clamped = {name: count for name, count in (baseline.get("clamped_cells") or {}).items() if count}
    lines = [f"Baseline: the probes alone, with no physics ({method}); derived quantities from its fields "
             f"through the same closures. What the physics buys, the baseline's full-field L2 over this run's "
             f"(above 1, the PINN does better than the interpolation): " + (", ".join(ratios) or "n/a") + "."]
    if clamped:
        lines[0] += (" The interpolation left the closures' range in " + ", ".join(
            f"{count} cells of `{name}`" for name, count in clamped.items()) + ", clamped there.")
    return lines


def fine_lines(scores: dict) -> list[str]:
    """The truth's own error (``reference_error``, :mod:`pipeline.fine`): the reference
    against the scene's finer grid, beside this run scored against the reference and
    against that finer field, full field and at each analysis height; or why there is none."""
    own, against = scores.get("reference_error"), scores.get("against_fine") or {}
    if not own:
        return [f"The reference's own error: not known ({scores.get('fine_field_note', 'no fine field')})."]
    lines = [f"The reference's own error: the reference against the same scene on the {scores.get('fine_grid')} "
             f"grid averaged onto its own (`{scores.get('fine_field')}`); a reconstruction cannot be scored "
             f"much below it.", "",
             "| quantity | this run vs the reference | this run vs the fine field | reference vs the fine field |",
             "|---|---|---|---|"]
    for name in io.SCORED:
        lines.append(f"| `{name}` | {_number(scores['full_field'].get(name))} | "
                     f"{_number((against.get('full_field') or {}).get(name))} | "
                     f"{_number(own['full_field'].get(name))} |")
    heights = list(own.get("heights", {}))
    lines += ["", "The reference against the fine field at the analysis heights (u_z / eps_s / theta_s): "
              + "; ".join(f"z = {h} m: " + " / ".join(_number(own["heights"][h].get(name))
                                                      for name in ("u_z", "eps_s", "theta_s")) for h in heights)
              + "."]
    return lines


def score_tables(probes: str, scores: dict, noise: bool = False) -> list[str]:
    """The full-field and per-height L2 tables, beside the paper's figures (its
    noise-free ones for a noisy run: the paper has no noisy case) and the probes'
    interpolation with no physics (``scores["baseline"]``), and the median and range
    over the seeds when ``scores["seeds"]`` holds several."""
    paper_full = PAPER_FULL_FIELD.get(probes, {})
    seeds = scores.get("seeds")
    baseline = scores.get("baseline") or {}
    alone_full = baseline.get("full_field", {})
    paper_label = ("its noise-free " if noise else "its ") + probes + " case" if paper_full else \
        "no figures for this case"
    head = "| quantity | this run (seed 0) | baseline |" + (
        f" median of {len(seeds['seeds'])} seeds [min, max] |" if seeds else "") + " paper |"
    lines = [f"Full-field L2 relative error (paper: {paper_label}; baseline: this run's probes interpolated, "
             f"no physics):", "", head, "|---|---|---|" + ("---|" if seeds else "") + "---|"]
    for name in io.SCORED:
        spread = ""
        if seeds:
            entry = seeds["full_field"].get(name) or {}
            spread = (f" {_number(entry.get('median'))} [{_number(entry.get('min'))}, "
                      f"{_number(entry.get('max'))}] |")
        lines.append(f"| `{name}` | {_number(scores['full_field'].get(name))} | {_number(alone_full.get(name))} |"
                     f"{spread} {_number(paper_full.get(name)) if name in paper_full else ''} |")
    lines += [""] + baseline_lines(scores) + [""] + fine_lines(scores)
    if seeds:
        drawn = (["the probe points"] if probes == "random640" else []) + (["the noise"] if noise else []) + [
            "the network's initial weights", "the collocation draws"]
        lines += ["", f"Seeds {', '.join(str(seed) for seed in seeds['seeds'])}: each seed draws "
                  + ", ".join(drawn[:-1]) + f" and {drawn[-1]}"
                  + ("" if probes == "random640" else "; the probe points are the same for every seed") + "."]
        apart = seeds.get("disagreement")
        if apart:
            lines += ["", "How far apart the seeds' reconstructions lie, from the reconstructions alone (no "
                      "reference field enters it; RMS over the cells of the seeds' standard deviation, over the "
                      "RMS of their mean): " + ", ".join(f"`{name}` {_number(value)}" for name, value in apart.items())
                      + ". Where the seeds part, the probes and the equations leave the field open (the "
                      "seed-spread figure below); where they agree the field can still be wrong, by a bias every "
                      "seed shares."]
    paper_heights = PAPER_HEIGHTS.get(probes, {})
    heights = list(scores["heights"])
    alone_heights = baseline.get("heights", {})
    lines += ["", "At the analysis heights (never supervised; each beside the baseline there; paper's range over "
              "the four heights):", "",
              "| quantity | " + " | ".join(f"z = {h} m | baseline" for h in heights) + " | paper |",
              "|---|" + "---|---|" * len(heights) + "---|"]
    for name in io.SCORED:
        paper = paper_heights.get(name)
        paper_text = "" if paper is None else f"{paper[0]:.1e} .. {paper[1]:.1e}"
        cells = " | ".join(f"{_number(scores['heights'][h].get(name))} | "
                           f"{_number((alone_heights.get(h) or {}).get(name))}" for h in heights)
        lines.append(f"| `{name}` | {cells} | {paper_text} |")
    return lines


def validation_lines(probes: str, scores: dict, validation: dict | None) -> list[str]:
    """When the full-field L2 first reached the paper's figure, and the held-out probe
    errors of ``validation.json`` (what a user without the reference can see)."""
    reached = scores.get("time_to_paper_s") or {}
    paper = PAPER_FULL_FIELD.get(probes, {})
    seeds = (scores.get("seeds") or {}).get("time_to_paper_s")
    lines = []
    if paper:
        lines += ["Training wall time at which the full-field L2 first reached the paper's figure "
                  "(`time_to_paper_s`; never: not within the budget):", "",
                  "| | `u_z` | `eps_s` | `theta_s` |", "|---|---|---|---|",
                  "| seed 0 | " + " | ".join("never" if reached.get(name) is None else _seconds(reached[name])
                                            for name in ("u_z", "eps_s", "theta_s")) + " |"]
        if seeds:
            count = len(scores["seeds"]["seeds"])
            lines.append(f"| median of {count} seeds (seeds that reached it) | " + " | ".join(
                ("never" if seeds[name]["median_s"] is None else _seconds(seeds[name]["median_s"]))
                + f" ({seeds[name]['seeds_reached']} of {count})" for name in ("u_z", "eps_s", "theta_s")) + " |")
        lines.append("")
    if validation is not None:
        split, held = validation["split"], validation["held_out_l2"]
        where = {"height": f" (every probe at z = {split.get('height_m', float('nan')):.5g} m)",
                 "pairs": " (a seeded eighth of the mirror pairs about x = 0, both probes of each)"}.get(
                     split.get("kind"), " (a seeded eighth of the points)")
        lines += [f"Held-out probe validation (`validation.json`): a second PINN trained on {split['fit']} "
                  f"probes, scored at the {split['held_out']} held out{where} (no reference field enters it):", "",
                  "| " + " | ".join(f"`{name}`" for name in held) + " |", "|" + "---|" * len(held),
                  "| " + " | ".join(_number(value) for value in held.values()) + " |", ""]
        lines += held_out_curve_lines(validation.get("held_out_history"))
    return lines


def held_out_curve_lines(curve: dict | None) -> list[str]:
    """Where along the validation training the held-out error was lowest (geometric
    mean over the quantities), against where the training ended: a user's sign that the
    budget ran past its best point, read without the reference."""
    from pipeline.validation import geometric_mean

    if not curve or not curve.get("step"):
        return []
    names = [name for name in curve if name not in ("step", "wall_s")]
    mean = [geometric_mean({name: curve[name][i] for name in names}) for i in range(len(curve["step"]))]
    usable = [i for i, value in enumerate(mean) if value is not None]
    if not usable:
        return []
    best = min(usable, key=mean.__getitem__)
    end = "n/a" if mean[-1] is None else f"{mean[-1]:.3g}"
    return [f"Held-out error along the validation training (geometric mean of "
            f"{', '.join(f'`{n}`' for n in names)}, {len(curve['step'])} monitor points): "
            f"{end} at the end (step {curve['step'][-1]}, {_seconds(curve['wall_s'][-1])}), lowest "
            f"{mean[best]:.3g} at step {curve['step'][best]} ({_seconds(curve['wall_s'][best])}).", ""]


def render_report(case, members: list) -> str:
    """The Markdown text of ``<case>/report.md``, one section for each run of ``members``
    (:func:`pipeline.stages.scored_runs`)."""
    lines = [
        f"# Reconstruction report: `{case.name}`",
        "",
        f"Generated {io.now_utc()} by `pipeline run report` (granular-pinn {io.project_version()}, "
        f"commit {code_commit()}). The CFD reference is the truth; the PINN saw only the probes and the "
        f"physics, and the scene's wall conditions where a run's recipe row says so. L2 relative error = sqrt(mean((y_hat - y)^2)) / "
        f"sqrt(mean(y^2)) (SPEC section 5); derived quantities come from the shared closures. "
        f"The paper's figures are for its own reference, so they are a bar to meet, not numbers "
        f"to reproduce. Analysis heights: {', '.join(str(h) for h in ANALYSIS_HEIGHTS)} m.",
        "",
    ]
    reference = consistency_figures(case.reference_path, case.scene)
    for member in members:
        probes, noise = member.probes, member.variant.startswith("_noise")
        scores = json.loads(member.scores_path.read_text())
        title = f"`{probes}`" + (f", probe noise {member.variant[len('_noise'):]}" if noise else "")
        lines += [f"## {title}", "", "What was run:", ""]
        lines += run_table(case, member)
        lines += [""] + score_tables(probes, scores, noise) + [""]
        validation = json.loads(member.validation_path.read_text()) if member.validation_path.is_file() else None
        lines += validation_lines(probes, scores, validation)
        lines += consistency_lines(consistency_figures(member.reconstruction_path, case.scene), reference)
        manifest = member.figures_dir / "manifest.json"
        present = json.loads(manifest.read_text()).get("figures", []) if manifest.is_file() else []
        for name, caption in FIGURE_CAPTIONS:
            if name in present:
                lines += [f"![{caption}]({member.run_dir.name}/figures/{name})", "", f"*{caption}.*", ""]
    return "\n".join(lines).rstrip() + "\n"
