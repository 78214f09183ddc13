"""``pipeline study sparsity|cost``: the paper's supplementary studies, into
``results/studies/``.

- ``sparsity`` (paper S1, S2): every probe strategy (heights8, heights6, heights4,
  heights2, random640), for every seed (``--seeds N``: 0 .. N-1) and noise level
  (``--noise 0,0.01,0.05``), through sample, train and score, each one reusing what is
  up to date, then one table (median and min-max over the seeds) and one bar chart
  with error bars of the L2 errors, full field and mean over the analysis heights.
- Where the cases run: in this process by default; ``--workers N`` starts a dask
  LocalCluster of N worker processes; ``--scheduler ADDRESS`` connects to a running
  dask.distributed scheduler whose workers share this file system (the optional
  ``[distributed]`` extra). Each task is one case (scene, reference, strategy, seed,
  noise, budget) through the ordinary stages, so on every worker a case that is up to
  date is skipped, an interrupted one resumes from its checkpoint, and every output is
  written atomically: a worker killed mid-task leaves no half file, and dask (or a
  rerun) repeats only what is missing.
- ``cost``: what the accuracy costs: for every strategy of the case that has been
  trained (heights8 is run first if it has not), the training wall time, the
  iterations, the time per iteration and the CFD reference's wall time where the file
  records one, with the full-field L2 against training wall time from ``model.h5``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cfd.errors import BadInput
from pipeline import io, stages
from pipeline.sample import STRATEGIES
from pipeline.score import spread

#: Quantities the study tables show, in order.
SHOWN = io.SCORED


def _studies_dir(case: stages.Case) -> Path:
    return case.results / "studies"


def run_one(args: argparse.Namespace, probes: str, seed: int = 0, noise: float = 0.0) -> str:
    """One case's stages (in a dask worker or here); returns its run directory's name."""
    case = stages.case_from_args(args).with_probes(probes).with_variant(seed, noise)
    stages.run_case(case, budget=args.budget, device=args.device, seed=seed, noise=noise,
                    progress=False, report=False)
    return case.run_dir.name


def _dask():
    try:
        from dask import distributed
    except ImportError:
        raise BadInput("--workers/--scheduler: need dask.distributed, which is not installed "
                       "(pip install 'granular-pinn[distributed]'), or leave both out") from None
    return distributed


def cluster_client(args: argparse.Namespace):
    """(client, cluster or None) for ``--scheduler`` or ``--workers N > 1``; (None, None)
    to run here. LocalCluster workers are processes with one thread each: a training
    sets its own torch threads, the CFD solver pins BLAS to one, and Python threads
    sharing one process would serialise on the GIL and on torch's thread pool."""
    if args.workers < 1:
        raise BadInput(f"--workers {args.workers}: must be at least 1")
    if args.scheduler:
        distributed = _dask()
        try:
            client = distributed.Client(args.scheduler, timeout=10)
        except (OSError, TimeoutError) as error:
            raise BadInput(f"--scheduler {args.scheduler}: cannot reach the scheduler ({error})") from None
        return client, None
    if args.workers == 1:
        return None, None
    distributed = _dask()
    cluster = distributed.LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                                       dashboard_address=":0")
    return distributed.Client(cluster), cluster


def run_cases(args: argparse.Namespace, case: stages.Case, cases) -> None:
    """Bring every (strategy, seed, noise) case up to date: here, on a LocalCluster,
    or on a dask scheduler."""
    client, cluster = cluster_client(args)
    stages.stage_reference(case, resume=True, progress=False)  # once, before any worker reads it
    if client is None:
        for probes, seed, noise in cases:
            stages.say(f"study     ---          {probes}{stages.variant_name(seed, noise)}")
            run_one(args, probes, seed, noise)
        return
    try:
        stages.say(f"study     dask         {len(cases)} cases on {client.scheduler.address}; "
                   f"dashboard {client.dashboard_link}")
        futures = [client.submit(run_one, args, probes, seed, noise, pure=False) for probes, seed, noise in cases]
        for future in _dask().as_completed(futures):
            stages.say(f"study     done         {future.result()}")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_strategies(args: argparse.Namespace, case: stages.Case, strategies) -> None:
    """Every strategy for seed 0 without noise (see :func:`run_cases`)."""
    run_cases(args, case, [(probes, 0, 0.0) for probes in strategies])


def _mean_over_heights(scores: dict, name: str) -> float | None:
    values = [per_height.get(name) for per_height in scores["heights"].values()]
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _format(value) -> str:
    return "n/a" if value is None else f"{value:.2e}"


def parse_noise(text: str | None) -> list[float]:
    """``--noise 0,0.01,0.05`` to [0.0, 0.01, 0.05]; each in [0, 0.25]."""
    if text is None or text == "":
        return [0.0]
    levels = []
    for item in str(text).split(","):
        try:
            level = float(item)
        except ValueError:
            raise BadInput(f"--noise {text}: '{item}' is not a number") from None
        if not 0.0 <= level <= 0.25:
            raise BadInput(f"--noise {text}: {level} must lie in [0, 0.25]")
        levels.append(level)
    return sorted(set(levels))


def sparsity(args: argparse.Namespace) -> int:
    case = stages.case_from_args(args)
    count = int(getattr(args, "seeds", 1))
    if count < 1:
        raise BadInput(f"--seeds {count}: must be at least 1")
    seeds = list(range(count))
    noises = parse_noise(getattr(args, "noise_levels", None))
    cases = [(probes, seed, noise) for noise in noises for probes in STRATEGIES for seed in seeds]
    run_cases(args, case, cases)
    runs = {}
    for probes, seed, noise in cases:
        member = case.with_probes(probes).with_variant(seed, noise)
        scores = json.loads(member.scores_path.read_text())
        points = io.open_dataset(member.probes_path).sizes[io.PROBE]
        runs[(probes, seed, noise)] = (points, {
            "full field": scores["full_field"],
            "analysis heights (mean)": {n: _mean_over_heights(scores, n) for n in SHOWN}})
    out = _studies_dir(case)
    stem = f"sparsity_{case.name}"
    rows = ["strategy,points,noise,seed,region," + ",".join(SHOWN)]
    for (probes, seed, noise), (points, regions) in runs.items():
        for region, values in regions.items():
            rows.append(f"{probes},{points},{noise:g},{seed},{region}," + ",".join(
                "" if values[n] is None else f"{values[n]:.6e}" for n in SHOWN))
    markdown = [f"# Sparsity study: `{case.name}`, budget `{args.budget}`", "",
                f"L2 relative error (SPEC section 5), full field and mean over the four analysis heights: "
                f"median over {len(seeds)} seed(s) (0 .. {len(seeds) - 1}), [min, max] when more than one. "
                f"Noise is relative Gaussian noise on every probe value. Made by `pipeline study sparsity`.", "",
                "| strategy | noise | region | " + " | ".join(f"`{n}`" for n in SHOWN) + " |",
                "|---|---|---|" + "---|" * len(SHOWN)]
    summary = {}
    for noise in noises:
        for probes in STRATEGIES:
            points = runs[(probes, seeds[0], noise)][0]
            for region in ("full field", "analysis heights (mean)"):
                cells = []
                for name in SHOWN:
                    median, low, high = spread([runs[(probes, seed, noise)][1][region][name] for seed in seeds])
                    summary[(probes, noise, region, name)] = (median, low, high)
                    if median is None:
                        cells.append("n/a")
                    elif len(seeds) > 1:
                        cells.append(f"{median:.2e} [{low:.1e}, {high:.1e}]")
                    else:
                        cells.append(f"{median:.2e}")
                markdown.append(f"| `{probes}` ({points} points) | {noise:g} | {region} | " + " | ".join(cells) + " |")
    io.write_bytes_atomic(("\n".join(rows) + "\n").encode(), out / f"{stem}.csv")
    io.write_bytes_atomic(("\n".join(markdown) + f"\n\n![L2 by strategy]({stem}.png)\n").encode(),
                          out / f"{stem}.md")
    _sparsity_plot(summary, noises, out / f"{stem}.png",
                   f"{case.name}, budget {args.budget}, median and min-max over {len(seeds)} seed(s)")
    stages.stage_report(case)
    stages.say(f"study     wrote        {out / stem}.md, .csv, .png")
    return 0


def _sparsity_plot(summary: dict, noises: list[float], path: Path, title: str) -> None:
    from pipeline import figures

    plt = figures.plt
    figure, axes = plt.subplots(len(noises), 1, figsize=(9, 3.6 * len(noises)), constrained_layout=True,
                                squeeze=False)
    width = 0.8 / len(STRATEGIES)
    colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(STRATEGIES)))
    for ax, noise in zip(axes[:, 0], noises):
        for index, (probes, colour) in enumerate(zip(STRATEGIES, colours)):
            triples = [summary[(probes, noise, "full field", n)] for n in SHOWN]
            median = np.array([np.nan if m is None else m for m, _, _ in triples])
            low = np.array([np.nan if m is None else m - lo for m, lo, _ in triples])
            high = np.array([np.nan if m is None else hi - m for m, _, hi in triples])
            ax.bar(np.arange(len(SHOWN)) + (index - (len(STRATEGIES) - 1) / 2) * width, median, width=width,
                   color=colour, label=probes, yerr=[low, high], capsize=2, error_kw={"elinewidth": 0.8})
        ax.set_yscale("log")
        ax.set_xticks(range(len(SHOWN)), [figures.LABELS[n] for n in SHOWN])
        ax.set_ylabel(r"full-field $L_2$ relative error")
        ax.set_title(f"Sparsity study: {title}; probe noise {noise:g}", fontsize=10)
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
