"""``pipeline study sparsity|cost``: the paper's supplementary studies, into
``results/studies/``.

- ``sparsity`` (paper S1, S2): every probe strategy (heights8, heights6, heights4,
  heights2, random640) through sample, train and score, each one reusing what is up
  to date, then one table and one bar chart of the L2 errors, full field and mean over
  the analysis heights. Strategies run one after the other by default; ``--workers N``
  runs N at a time in local processes, ``--scheduler ADDRESS`` on a dask.distributed
  cluster that shares this file system (dask is optional and not a dependency).
- ``cost``: what the accuracy costs: for every strategy of the case that has been
  trained (heights8 is run first if it has not), the training wall time, the
  iterations, the time per iteration and the CFD reference's wall time where the file
  records one, with the full-field L2 against training wall time from ``model.h5``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from cfd.errors import BadInput
from pipeline import io, stages
from pipeline.sample import STRATEGIES

#: Quantities the study tables show, in order.
SHOWN = io.SCORED


def _studies_dir(case: stages.Case) -> Path:
    return case.results / "studies"


def _run_strategy(args: argparse.Namespace, probes: str) -> str:
    """One strategy's stages (in a worker process or here); returns the strategy."""
    case = stages.case_from_args(args).with_probes(probes)
    stages.run_case(case, budget=args.budget, device=args.device, progress=False, report=False)
    return probes


def _client(address: str):
    try:
        from dask.distributed import Client
    except ImportError:
        raise BadInput(f"--scheduler {address}: needs dask.distributed, which is not installed "
                       f"(pip install 'dask[distributed]'), or leave --scheduler out") from None
    try:
        return Client(address, timeout=10)
    except (OSError, TimeoutError) as error:
        raise BadInput(f"--scheduler {address}: cannot reach the scheduler ({error})") from None


def run_strategies(args: argparse.Namespace, case: stages.Case, strategies) -> None:
    """Bring every strategy up to date: sequentially, in local processes, or on dask."""
    if args.workers < 1:
        raise BadInput(f"--workers {args.workers}: must be at least 1")
    client = _client(args.scheduler) if args.scheduler else None
    stages.stage_reference(case, resume=True, progress=False)  # once, before any worker reads it
    if client is not None:
        try:
            for probes in client.gather(client.map(_run_strategy, [args] * len(strategies), strategies)):
                stages.say(f"study     done         {probes}")
        finally:
            client.close()
    elif args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            for probes in pool.map(_run_strategy, [args] * len(strategies), strategies):
                stages.say(f"study     done         {probes}")
    else:
        for probes in strategies:
            stages.say(f"study     ---          {probes}")
            _run_strategy(args, probes)


def _mean_over_heights(scores: dict, name: str) -> float | None:
    values = [per_height.get(name) for per_height in scores["heights"].values()]
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _format(value) -> str:
    return "n/a" if value is None else f"{value:.2e}"


def sparsity(args: argparse.Namespace) -> int:
    case = stages.case_from_args(args)
    run_strategies(args, case, STRATEGIES)
    table = {probes: json.loads(case.with_probes(probes).scores_path.read_text()) for probes in STRATEGIES}
    out = _studies_dir(case)
    stem = f"sparsity_{case.name}"
    rows = ["strategy,points,region," + ",".join(SHOWN)]
    markdown = [f"# Sparsity study: `{case.name}`, budget `{args.budget}`", "",
                "L2 relative error (SPEC section 5), full field and mean over the four analysis heights.", "",
                "| strategy | region | " + " | ".join(f"`{n}`" for n in SHOWN) + " |",
                "|---|---|" + "---|" * len(SHOWN)]
    for probes, scores in table.items():
        points = io.open_dataset(case.with_probes(probes).probes_path).sizes[io.PROBE]
        for region, values in (("full field", scores["full_field"]),
                               ("analysis heights (mean)", {n: _mean_over_heights(scores, n) for n in SHOWN})):
            rows.append(f"{probes},{points},{region}," + ",".join(
                "" if values[n] is None else f"{values[n]:.6e}" for n in SHOWN))
            markdown.append(f"| `{probes}` ({points} points) | {region} | "
                            + " | ".join(_format(values[n]) for n in SHOWN) + " |")
    io.write_bytes_atomic(("\n".join(rows) + "\n").encode(), out / f"{stem}.csv")
    io.write_bytes_atomic(("\n".join(markdown) + f"\n\n![L2 by strategy]({stem}.png)\n").encode(),
                          out / f"{stem}.md")
    _sparsity_plot(table, out / f"{stem}.png", f"{case.name}, budget {args.budget}")
    stages.stage_report(case)
    stages.say(f"study     wrote        {out / stem}.md, .csv, .png")
    return 0


def _sparsity_plot(table: dict, path: Path, title: str) -> None:
    from pipeline import figures

    plt = figures.plt
    figure, ax = plt.subplots(figsize=(9, 3.8), constrained_layout=True)
    width = 0.8 / len(table)
    colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(table)))
    for index, ((probes, scores), colour) in enumerate(zip(table.items(), colours)):
        values = [np.nan if scores["full_field"][n] is None else scores["full_field"][n] for n in SHOWN]
        ax.bar(np.arange(len(SHOWN)) + (index - (len(table) - 1) / 2) * width, values, width=width,
               color=colour, label=probes)
    ax.set_yscale("log")
    ax.set_xticks(range(len(SHOWN)), [figures.LABELS[n] for n in SHOWN])
    ax.set_ylabel(r"full-field $L_2$ relative error")
    ax.set_title(f"Sparsity study: {title}", fontsize=10)
    ax.legend(fontsize=8, ncol=3)
    ax.grid(axis="y", which="both", alpha=0.3)
    figures._save(figure, path)


def cost(args: argparse.Namespace) -> int:
    case = stages.case_from_args(args)
    if not stages.scored_strategies(case):
        run_strategies(args, case, ["heights8"])
    strategies = stages.scored_strategies(case)
    reference = io.open_dataset(case.reference_path).attrs
    cfd_wall = reference.get("wall_time_s", reference.get("wall_s"))
    out = _studies_dir(case)
    stem = f"cost_{case.name}"
    markdown = [f"# Cost study: `{case.name}`", "",
                f"CFD reference: {'not recorded in the file' if cfd_wall is None else f'{float(cfd_wall):.0f} s'}"
                f" (`{case.reference_path}`).", "",
                "| strategy | training wall time (s) | iterations | s per iteration | full-field L2 u_z | eps_s | theta_s |",
                "|---|---|---|---|---|---|---|"]
    rows = ["strategy,wall_s,iterations,s_per_iteration,l2_u_z,l2_eps_s,l2_theta_s"]
    from pipeline import figures

    plt = figures.plt
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    for probes in strategies:
        member = case.with_probes(probes)
        scores = json.loads(member.scores_path.read_text())
        wall, iterations = scores.get("wall_s"), scores.get("iterations")
        per = wall / iterations if wall and iterations else None
        full = scores["full_field"]
        markdown.append(f"| `{probes}` | {_format(wall)} | {iterations} | {_format(per)} | "
                        f"{_format(full['u_z'])} | {_format(full['eps_s'])} | {_format(full['theta_s'])} |")
        rows.append(f"{probes},{wall},{iterations},{per},{full['u_z']},{full['eps_s']},{full['theta_s']}")
        history = figures.read_history(member.model_path)
        for ax, name in zip(axes, ("u_z", "eps_s", "theta_s")):
            if f"l2_{name}" in history and "monitor_wall_s" in history:
                ax.plot(history["monitor_wall_s"], history[f"l2_{name}"], marker=".", label=probes)
    for ax, name in zip(axes, ("u_z", "eps_s", "theta_s")):
        ax.set_yscale("log")
        ax.set_xlabel("training wall time (s)")
        ax.set_title(f"full-field $L_2$ of {figures.LABELS[name]}")
        if ax.lines:
            ax.legend(fontsize=7)
    figures._save(figure, out / f"{stem}.png")
    io.write_bytes_atomic(("\n".join(rows) + "\n").encode(), out / f"{stem}.csv")
    io.write_bytes_atomic(("\n".join(markdown) + f"\n\n![L2 against wall time]({stem}.png)\n").encode(),
                          out / f"{stem}.md")
    stages.say(f"study     wrote        {out / stem}.md, .csv, .png")
    return 0


def main(args: argparse.Namespace) -> int:
    if args.kind == "sparsity":
        return sparsity(args)
    if args.kind == "cost" and getattr(args, "cfd", False):
        from pipeline import cfd_cost

        return cfd_cost.main(args)
    if getattr(args, "cfd", False):
        raise BadInput("pipeline study: --cfd goes with the cost study")
    if args.kind == "cost":
        return cost(args)
    raise BadInput(f"pipeline study: unknown study {args.kind!r}")
