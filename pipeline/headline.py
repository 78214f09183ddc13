"""The results tables of README.md and docs/, made from the committed results files.

A page never carries a figure copied by hand (issue 52): each table here reads the
runs' ``results/<scene>/<probes>[_seed<N>]/scores.json`` or a study's CSV under
``results/studies/``, and a page holds it between two marker lines,

    <!-- headline:start -->
    ...
    <!-- headline:end -->

which ``python -m pipeline.headline --write README.md docs/*.md`` rewrites in place
(atomically) and ``tests/test_docs.py`` checks. The paper's figures come from
:data:`pipeline.score.PAPER_FULL_FIELD`, the one place that holds them.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline import io
from pipeline.score import PAPER_FULL_FIELD

#: The scene the paper's figures are for; any other scene has none to stand beside.
PAPER_SCENE = "pipe"
#: The three quantities the paper scores (SPEC section 5), in its order.
QUANTITIES = ("u_z", "eps_s", "theta_s")
#: (scene, case) of the headline rows; a case is a run directory's name less its
#: ``_seed<N>`` suffix (``heights8_noise0.05``: heights8 at 5 % relative probe noise).
HEADLINE_CASES = (("pipe", "heights8"), ("pipe", "random640"), ("pipe", "heights2"),
                  ("pipe", "heights8_noise0.05"), ("pipe_glass", "heights8"))
#: The cases whose seeds' spread (``scores.json["seeds"]["disagreement"]``) is tabulated.
SPREAD_CASES = (("pipe", "random640"), ("pipe", "heights8"), ("pipe", "heights6"), ("pipe", "heights4"),
                ("pipe", "heights2"), ("pipe", "heights8_noise0.05"))
#: The sparsity study's rows, densest first.
SPARSITY_STRATEGIES = ("random640", "heights8", "heights6", "heights4", "heights2")


def _sci(value: float | None, digits: int = 3) -> str:
    """``value`` in scientific notation with ``digits`` significant digits and a bare
    exponent (``1.28e-2``); ``n/a`` for None."""
    if value is None:
        return "n/a"
    if value == 0:
        return "0"
    mantissa, exponent = f"{value:.{digits - 1}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _triple(values: dict[str, float | None], digits: int = 3) -> str:
    """u_z / eps_s / theta_s of ``values``, ``n/a`` where one is missing (once, where all are)."""
    if all(values.get(name) is None for name in QUANTITIES):
        return "n/a"
    return " / ".join(_sci(values.get(name), digits) for name in QUANTITIES)


def _case_label(scene: str, case: str) -> str:
    probes, _, noise = case.partition("_noise")
    label = f"`{scene}` `{probes}`"
    return f"{label}, {float(noise) * 100:g} % noise" if noise else label


def seed_runs(results: Path, scene: str, case: str) -> dict[int, dict]:
    """seed -> scores.json of every run of ``case`` under ``results/<scene>/``: the
    directory ``<case>`` is seed 0, ``<case>_seed<N>`` seed N."""
    pattern = re.compile(re.escape(case) + r"(?:_seed(?P<seed>[0-9]+))?")
    runs = {}
    for path in sorted((results / scene).glob(f"{case}*/scores.json")):
        match = pattern.fullmatch(path.parent.name)
        if match:
            runs[int(match["seed"] or 0)] = json.loads(path.read_text())
    return dict(sorted(runs.items()))


def _median(values) -> float | None:
    present = [float(value) for value in values if value is not None]
    return float(np.median(present)) if present else None


def case_medians(runs: dict[int, dict], key: str | None = None) -> dict[str, float | None]:
    """Per quantity, the median over the seeds of the full-field L2 (``key`` None) or of
    ``scores[key]["full_field"]`` (``"baseline"``), over the seeds that have it."""
    def full_field(scores):
        section = scores if key is None else scores.get(key) or {}
        return section.get("full_field") or {}
    return {name: _median(full_field(scores).get(name) for scores in runs.values()) for name in QUANTITIES}


def headline_table(results: Path) -> str:
    """The README's headline table: for each of :data:`HEADLINE_CASES` the PINN's
    full-field L2 relative error (median over the seeds present), the number of seeds,
    the interpolation baseline's (``scores.json["baseline"]``; n/a where no run has one)
    and the paper's figure (n/a where the paper has none for the case)."""
    results = Path(results)
    lines = ["| case | seeds | PINN, median of the seeds | interpolation baseline | paper |",
             "|---|---|---|---|---|"]
    for scene, case in HEADLINE_CASES:
        runs = seed_runs(results, scene, case)
        paper = PAPER_FULL_FIELD.get(case, {}) if scene == PAPER_SCENE else {}
        lines.append(f"| {_case_label(scene, case)} | {len(runs)} | {_triple(case_medians(runs))} | "
                     f"{_triple(case_medians(runs, 'baseline'))} | "
                     f"{_triple(paper, 2) if paper else 'n/a'} |")
    lines += ["", "Full-field L2 relative error, u_z / eps_s / theta_s (SPEC section 5). The paper's figures "
                  "are for its own reference, so they are a bar to meet, not numbers to reproduce."]
    return "\n".join(lines)


def seeds_table(results: Path) -> str:
    """Every seed of :data:`HEADLINE_CASES`: its full-field L2 and its training wall time."""
    results = Path(results)
    lines = ["| case | seed | u_z | eps_s | theta_s | training (s) |", "|---|---|---|---|---|---|"]
    for scene, case in HEADLINE_CASES:
        for seed, scores in seed_runs(results, scene, case).items():
            field = scores["full_field"]
            lines.append(f"| {_case_label(scene, case)} | {seed} | "
                         + " | ".join(_sci(field.get(name)) for name in QUANTITIES)
                         + f" | {scores['wall_s']:.0f} |")
    return "\n".join(lines)


def spread_table(results: Path) -> str:
    """How far apart the seeds' reconstructions lie (``scores.json["seeds"]["disagreement"]``
    of a case's seed-0 run: the RMS of the seeds' per-cell standard deviation over the RMS
    of their mean), beside the seeds' median full-field L2."""
    results = Path(results)
    lines = ["| case | seeds | seeds' spread | median full-field L2 |", "|---|---|---|---|"]
    for scene, case in SPREAD_CASES:
        runs = seed_runs(results, scene, case)
        spread = ((runs.get(0) or {}).get("seeds") or {}).get("disagreement") or {}
        lines.append(f"| {_case_label(scene, case)} | {len(runs)} | {_triple(spread, 2)} | "
                     f"{_triple(case_medians(runs), 2)} |")
    lines += ["", "u_z / eps_s / theta_s."]
    return "\n".join(lines)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def sparsity_table(results: Path, scene: str = "pipe") -> str:
    """The sparsity study (``results/studies/sparsity_<scene>.csv``): full-field u_z /
    eps_s / theta_s, median over the seeds, a row per probe strategy and a column per
    noise level."""
    rows = [row for row in _read_csv(Path(results) / "studies" / f"sparsity_{scene}.csv")
            if row["region"] == "full field"]
    noises = sorted({float(row["noise"]) for row in rows})
    lines = ["| probes | " + " | ".join("noise-free" if noise == 0 else f"{noise * 100:g} % noise"
                                        for noise in noises) + " |",
             "|---|" + "---|" * len(noises)]
    for strategy in SPARSITY_STRATEGIES:
        cells = []
        for noise in noises:
            members = [row for row in rows if row["strategy"] == strategy and float(row["noise"]) == noise]
            medians = {name: _median(float(row[name]) for row in members) for name in QUANTITIES}
            cells.append(_triple(medians, 2) + f" ({len(members)})")
        lines.append(f"| `{strategy}` | " + " | ".join(cells) + " |")
    lines += ["", "Full-field L2 relative error, u_z / eps_s / theta_s, median over the seeds (their number in "
                  "brackets)."]
    return "\n".join(lines)


def pinn_cost_table(results: Path, scene: str = "pipe") -> str:
    """The PINN cost study (``results/studies/cost_<scene>.csv``): each budget's last
    monitor point with each residual engine."""
    rows = [row for row in _read_csv(Path(results) / "studies" / f"cost_{scene}.csv") if row["final"] == "1"]
    lines = ["| budget | engine | steps done | training (s) | ms a step | full-field L2 |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        steps, wall = int(row["step"]), float(row["wall_s"])
        field = {name: float(row[f"l2_{name}"]) for name in QUANTITIES}
        lines.append(f"| `{row['budget']}` | `{row['engine']}` | {steps} | {wall:.0f} | "
                     f"{1000.0 * wall / steps:.1f} | {_triple(field)} |")
    lines += ["", "`heights8`, seed 0; full-field L2 u_z / eps_s / theta_s at the end of the run."]
    return "\n".join(lines)


def cfd_cost_table(results: Path, scene: str = "pipe") -> str:
    """The CFD cost ladder (``results/studies/cost_cfd_<scene>.csv``): each grid and
    convection scheme, its wall time, its L2 against the finest field and its residual
    against the continuous steady equations in the developed region."""
    rows = _read_csv(Path(results) / "studies" / f"cost_cfd_{scene}.csv")
    lines = ["| grid | convection | wall (s) | steps | sweeps | L2 against the finest | centreline eps_s, "
             "z = 0.75 m | residual: mass / x-mom. / z-mom. / energy |",
             "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        field = {name: float(row[f"l2_{name}"]) for name in QUANTITIES}
        residual = " / ".join(f"{100 * float(row[f'residual_{name}']):.1f} %"
                              for name in ("mass", "momentum_x", "momentum_z", "energy"))
        lines.append(f"| {row['nx']} x {row['nz']} | `{row['convection']}` | {float(row['wall_s']):.0f} | "
                     f"{row['steps']} | {row['sweeps']} | {_triple(field, 2)} | "
                     f"{float(row['centre_eps_s_075']):.4f} | {residual} |")
    against = sorted({row["against"] for row in rows})
    lines += ["", f"L2 u_z / eps_s / theta_s against the {', '.join(against)} field, averaged conservatively "
                  "onto each grid; residual: RMS over the RMS of the equation's largest term, developed "
                  "region (`pipeline check --residual`)."]
    return "\n".join(lines)


def reference_error_table(results: Path, scene: str = "pipe") -> str:
    """The reference's own error: ``results/reference/<scene>.nc`` against its fine field
    (``<scene>_fine.nc``, :mod:`pipeline.fine`), full field, developed region and per
    z-band, as ``pipeline compare`` reads them."""
    from pipeline.compare import compare_fields

    reference = Path(results) / "reference" / f"{scene}.nc"
    fine = Path(results) / "reference" / f"{scene}_fine.nc"
    if not fine.is_file():
        return f"No fine field of `{scene}` is committed (`pipeline run cfd --scene {scene} --fine` makes one)."
    fine_field, own = io.read_field(fine), io.read_field(reference)
    figures = compare_fields(fine_field, own, QUANTITIES, 8)
    lines = ["| region | u_z | eps_s | theta_s |", "|---|---|---|---|",
             f"| full field | {' | '.join(_sci(figures['full_field'][q], 2) for q in QUANTITIES)} |",
             f"| developed, z > {figures['developed_from_z']:.3g} m | "
             f"{' | '.join(_sci(figures['developed'][q], 2) for q in QUANTITIES)} |"]
    for band in figures["bands"]:
        lines.append(f"| z = {band['z_from']:.3g}-{band['z_to']:.3g} m | "
                     f"{' | '.join(_sci(band[q], 2) for q in QUANTITIES)} |")
    lines += ["", f"L2 relative difference of `results/reference/{scene}.nc` against the "
                  f"{fine_field.attrs.get('fine_grid')} {fine_field.attrs.get('fine_convection_scheme')} field "
                  f"averaged onto its grid (`{fine.relative_to(results).as_posix()}` in `results/`; that run took "
                  f"{float(fine_field.attrs.get('fine_wall_time_s', float('nan'))):.0f} s of wall time, the "
                  f"reference {float(own.attrs.get('wall_time_s', float('nan'))):.0f} s)."]
    return "\n".join(lines)


#: Marker name -> the function that makes its block.
TABLES: dict[str, Callable[[Path], str]] = {
    "headline": headline_table,
    "seeds": seeds_table,
    "spread": spread_table,
    "sparsity": sparsity_table,
    "cost-pinn": pinn_cost_table,
    "cost-cfd": cfd_cost_table,
    "reference-error": reference_error_table,
}

_BLOCK = re.compile(r"^<!-- (?P<name>[a-z-]+):start -->\n(?P<body>.*?)\n<!-- (?P=name):end -->$",
                    re.MULTILINE | re.DOTALL)


def blocks(text: str) -> dict[str, list[str]]:
    """name -> the bodies of every generated block of that name in ``text``."""
    found: dict[str, list[str]] = {}
    for match in _BLOCK.finditer(text):
        found.setdefault(match["name"], []).append(match["body"])
    return found


def render(text: str, results: Path) -> str:
    """``text`` with every generated block's body made afresh from ``results``; a block of
    an unknown name, or a start marker without its end, raises ValueError."""
    starts = re.findall(r"^<!-- ([a-z-]+):start -->$", text, re.MULTILINE)
    names = [match["name"] for match in _BLOCK.finditer(text)]
    if starts != names:
        raise ValueError(f"unmatched generated-block markers: {sorted(set(starts) - set(names))}")
    unknown = sorted(set(names) - set(TABLES))
    if unknown:
        raise ValueError(f"unknown generated block(s) {unknown} (known: {', '.join(TABLES)})")
    made: dict[str, str] = {}

    def body(match):
        name = match["name"]
        if name not in made:
            made[name] = TABLES[name](results)
        return f"<!-- {name}:start -->\n{made[name]}\n<!-- {name}:end -->"
    return _BLOCK.sub(body, text)


def write(path: Path, results: Path) -> bool:
    """Rewrite the generated blocks of ``path`` in place, atomically
    (:func:`pipeline.io.write_bytes_atomic`); True if anything changed."""
    path = Path(path)
    old = path.read_text()
    new = render(old, results)
    if new == old:
        return False
    io.write_bytes_atomic(new.encode(), path)
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.headline", description=(
        "Print the headline table, or rewrite the generated tables of Markdown pages from the results."))
    parser.add_argument("--results", type=Path, default=Path("results"), help="the results directory")
    parser.add_argument("--write", nargs="+", type=Path, metavar="PAGE.md",
                        help="rewrite every generated block of these pages in place")
    parser.add_argument("--table", choices=sorted(TABLES), default="headline", help="the table to print")
    args = parser.parse_args(argv)
    if not args.write:
        print(TABLES[args.table](args.results))
        return 0
    for page in args.write:
        try:
            changed = write(page, args.results)
        except (OSError, ValueError, KeyError) as error:
            print(f"python -m pipeline.headline: error: {page}: {error}", file=sys.stderr)
            return 2
        print(f"{page}: {'rewritten' if changed else 'up to date'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
