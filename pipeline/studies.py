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
- ``cost``: what the accuracy costs in training time: the budgets quick, default and
  long, each with nested autograd, eager jets and compiled jets for the residuals, on
  the case's heights8 probes (:func:`cost`). The CFD's counterpart is ``--cfd``
  (:mod:`pipeline.cfd_cost`).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from cfd.errors import BadInput
from pipeline import io, report, stages
from pipeline.progress import duration_text, eta_text
from pipeline.sample import HEIGHTS, STRATEGIES
from pipeline.score import spread

#: Quantities the study tables show, in order.
SHOWN = io.SCORED
#: The regions each sparsity run is tabulated over.
REGIONS = ("full field", "analysis heights (mean)")
#: The sparsity CSV's column with each run's training key (see :func:`recorded_runs`).
TRAINING_COLUMN = "training_sha256"
#: The paper's headline quantities: the noise summary and the cost study show these.
HEADLINE = ("u_z", "eps_s", "theta_s")


def _studies_dir(case: stages.Case) -> Path:
    return case.results / "studies"


def _run_name(probes: str, seed: int, noise: float) -> str:
    """A case's run-directory name: ``<probes>[_noise<r>][_seed<s>]``."""
    return probes + stages.variant_name(seed, noise)


def _member(case: stages.Case, probes: str, seed: int, noise: float) -> stages.Case:
    """The study's case for one strategy, seed and noise level."""
    return case.with_probes(probes).with_variant(seed, noise)


def run_one(args: argparse.Namespace, probes: str, seed: int = 0, noise: float = 0.0, *,
            progress: bool = False) -> str:
    """One case's stages (in a dask worker or here); returns its run directory's name.
    ``progress``: the training's bar or log lines (:func:`_run_tasks` turns it on here)."""
    case = _member(stages.case_from_args(args), probes, seed, noise)
    stages.run_case(case, budget=args.budget, device=args.device, seed=seed, noise=noise,
                    progress=progress, report=False, validate=getattr(args, "validate", None))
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
    sharing one process would serialise on the GIL and on torch's thread pool.

    The workers start without the ``MALLOC_TRIM_THRESHOLD_=65536`` that dask's nanny
    sets by default (``distributed.nanny.pre-spawn-environ``): with it set, glibc stops
    adapting its mmap threshold, so every tensor of a training step is mapped and
    faulted in afresh. Measured with ``pipeline bench pinn --threads 1`` (compiled jets,
    idle 2-core machine): 43.8 ms a step without it, 78.7 ms with it, which pushed a
    default-budget training on two workers into the budget's wall-time guard. Workers
    of a ``--scheduler`` are started by their owner, who should unset it there (the
    README's note on ``--workers`` says how)."""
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
    import dask

    with dask.config.set({f"distributed.nanny.pre-spawn-environ.{MALLOC_TRIM}": None}):
        cluster = distributed.LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                                           dashboard_address=":0")
    return distributed.Client(cluster), cluster


#: The glibc setting dask's nanny gives every worker, which slows a training 1.8x
#: (:func:`cluster_client`).
MALLOC_TRIM = "MALLOC_TRIM_THRESHOLD_"


def run_cases(args: argparse.Namespace, case: stages.Case, cases, ready=(), on_done=None) -> None:
    """Bring every (strategy, seed, noise) case up to date: here, on a LocalCluster,
    or on a dask scheduler. ``ready``: the cases already up to date (no pace for them);
    ``on_done(item)``: called here as each case is done."""
    _run_tasks(args, run_one, cases, label=lambda item: _run_name(*item), unpack=True,
               outcome=lambda item: trained_steps(_member(case, *item), args.budget), ready=ready,
               on_done=on_done)


def trained_steps(case: stages.Case, budget: str) -> str:
    """What a finished case's training did, for the study's log: its steps and wall
    time, and a warning when a time cap (``--max-minutes`` or its alias
    ``$GRANULAR_PINN_WALL_GUARD_S``) stopped it short of the budget's steps: the table
    names such a run too, but a study of many hours should say so when it happens."""
    from pinn.recipes import BUDGETS

    scores = json.loads(case.scores_path.read_text())
    steps, wall_s = scores.get("iterations"), scores.get("wall_s")
    if steps is None or wall_s is None:
        return ""
    text = f" ({steps} steps, {wall_s:.0f} s of training)"
    if not _short_of_budget(steps, budget):
        return text
    cap = recorded_cap_minutes(case)
    why = f"a time cap of {cap:g} min stopped it" if cap is not None else "it stopped"
    return text + (f" SHORT: {why} at {steps} of {BUDGETS[budget].iterations} steps, so its error is not the "
                   f"budget's; to train it in full, rerun without --max-minutes (and without "
                   f"$GRANULAR_PINN_WALL_GUARD_S) (its row in the study's CSV does not stand for it)")


def recorded_cap_minutes(case: stages.Case) -> float | None:
    """The time cap in minutes the run's reconstruction records (``max_minutes``); None
    for an uncapped run or an unreadable file."""
    try:
        value = io.open_dataset(case.reconstruction_path).attrs.get("max_minutes")
    except BadInput:
        return None
    return None if value is None else float(value)


def _short_of_budget(steps: int | None, budget: str) -> bool:
    """Whether a training stopped before its budget's steps (a time cap): its error is
    then not the budget's."""
    from pinn.recipes import BUDGETS

    return budget in BUDGETS and steps is not None and steps < BUDGETS[budget].iterations


class StudyPace:
    """The study's own progress line, for a log of many hours: after each case that had
    work to do, how many of those are done and the wall time left at the pace so far
    (cases done per second of the study, so it holds for parallel workers too). Cases
    already up to date take seconds and count for nothing."""

    def __init__(self, items, ready=(), clock=time.monotonic):
        self.ready = set(ready)
        self.total = sum(1 for item in items if item not in self.ready)
        self.done, self.clock = 0, clock
        self.started = clock()

    def line(self, item) -> str | None:
        if item in self.ready:
            return None
        self.done += 1
        elapsed = self.clock() - self.started
        left = "none left" if self.done >= self.total else f"ETA {eta_text(self.done, self.total, elapsed)}"
        return (f"study     pace         {self.done} of {self.total} cases to run done in "
                f"{duration_text(elapsed)}, {left}")


def _run_tasks(args: argparse.Namespace, function, items, *, label, unpack: bool = False,
               outcome=None, ready=(), on_done=None) -> None:
    """``function(args, item)`` (``function(args, *item)`` with ``unpack``) for every
    item: here in turn, or as one dask task each on a LocalCluster (``--workers``) or a
    scheduler (``--scheduler``). A line says when each item is done, with
    ``outcome(item)`` after its label when given, and a :class:`StudyPace` line after
    each item not in ``ready``, then ``on_done(item)`` when given. Here, each item's own
    progress (the training's bar, or its lines in a log) is on unless ``--quiet``; a
    worker's stderr is not this log, so there it stays off.

    The ``ready`` items go first, and on a cluster they are all done before any other is
    submitted: their up-to-date checks take seconds each, but beside a training they
    take its CPU, which the wall-time guard counts."""
    def call(item):
        return (args, *item) if unpack else (args, item)

    ready = set(ready)
    batches = ([item for item in items if item in ready], [item for item in items if item not in ready])
    items = [*batches[0], *batches[1]]
    pace = StudyPace(items, ready)

    def done(item) -> None:
        stages.say(f"study     done         {label(item)}{outcome(item) if outcome else ''}")
        line = pace.line(item)
        if line is not None:
            stages.say(line)
        if on_done is not None:
            on_done(item)

    client, cluster = cluster_client(args)
    if client is None:
        progress = stages.progress_wanted(args)
        for number, item in enumerate(items, 1):
            stages.say(f"study     ---          {label(item)} (case {number} of {len(items)})")
            function(*call(item), progress=progress)
            done(item)
        return
    try:
        stages.say(f"study     dask         {len(items)} cases on {client.scheduler.address}; "
                   f"dashboard {client.dashboard_link}")
        for batch in batches:
            pending = {client.submit(function, *call(item), pure=False): item for item in batch}
            for future in _dask().as_completed(pending):
                future.result()
                done(pending[future])
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _mean_over_heights(scores: dict, name: str) -> float | None:
    values = [per_height.get(name) for per_height in scores["heights"].values()]
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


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
    """Run (or with ``--tabulate-only`` only read) every strategy x seed x noise case,
    then the table, the CSV and the figure. ``--tabulate-only`` tabulates the cases that
    are scored and up to date (:func:`pipeline.stages.is_scored`) and names the rest, so a
    long study can be read while it runs: medians then are over the seeds that exist,
    and the table says how many. Either way a case whose run directory holds no scored
    training but whose row in the study's own CSV is still the training it would make
    (:func:`recorded_runs`) is read from that row, not trained again. The outputs are
    rewritten as each case is done, so a study stopped part way (a killed session, a
    crash) keeps the rows of its finished cases, and a rerun, on this machine or a
    clone that keeps only the CSV and each run's ``probes.nc`` and ``run.json``, trains
    only the rest. ``--validate [points|pairs]`` adds each case's held-out probe
    validation (``validation.json``): a case is then done only with an up-to-date one,
    and one without it runs (its training, where up to date, is not repeated)."""
    case = stages.case_from_args(args)
    code = report.code_commit()  # the code this process runs, for every rewrite of the table
    count = int(getattr(args, "seeds", 1))
    if count < 1:
        raise BadInput(f"--seeds {count}: must be at least 1")
    seeds = list(range(count))
    noises = parse_noise(getattr(args, "noise_levels", None))
    cases = [(probes, seed, noise) for noise in noises for probes in STRATEGIES for seed in seeds]
    out = _studies_dir(case)
    stem = f"sparsity_{case.name}"
    tabulate_only = getattr(args, "tabulate_only", False)
    split = getattr(args, "validate", None)
    if split == "height":  # before hours of training, not at the first strategy it cannot split
        unsplit = [probes for probes in STRATEGIES if len(HEIGHTS.get(probes, ())) < 3]
        raise BadInput(f"--validate height: {', '.join(unsplit)} have no interior probe height to hold out; "
                       f"a study validates every strategy, so use --validate points or pairs")
    if not tabulate_only:  # once, before any worker reads it
        stages.stage_reference(case, resume=True, progress=False)
    scored = [item for item in cases
              if stages.is_scored(_member(case, *item), args.budget, args.device, item[1])]
    recorded = recorded_runs(case, args, [item for item in cases if item not in scored], out / f"{stem}.csv")
    if split and not tabulate_only:
        # a case is ready only with its held-out validation too; one without it runs
        # (its training, when up to date, is skipped there). Only the cases that would
        # otherwise be skipped need the check.
        def validated(item) -> bool:
            return stages.is_validated(_member(case, *item), args.budget, args.device, item[1], split)

        scored = [item for item in scored if validated(item)]
        recorded = {item: row for item, row in recorded.items() if validated(item)}
    if tabulate_only:
        if not scored and not recorded:
            raise BadInput(f"--tabulate-only: none of the {len(cases)} cases is scored and up to date "
                           f"under {case.case_dir}; run the study without --tabulate-only")
    runs = dict(recorded)

    def tabulate() -> list[str]:
        ordered = {item: runs[item] for item in cases if item in runs}
        return write_sparsity_outputs(case, args.budget, seeds, noises, ordered, out, stem, recorded=len(recorded),
                                      code=code)

    def finished(item) -> None:
        runs[item] = scored_run(_member(case, *item))
        if item not in scored:  # a scored case is in the table from the start
            tabulate()

    # the cases already scored are in the table from the start (and are checked before
    # any training starts: _run_tasks)
    runs.update({item: scored_run(_member(case, *item)) for item in scored})
    if not tabulate_only:
        run_cases(args, case, [item for item in cases if item not in recorded], ready=scored, on_done=finished)
    missing = tabulate()
    if not tabulate_only and stages.scored_runs(case):
        stages.stage_report(case)
    stages.say(f"study     wrote        {out / stem}.md, .csv, .png"
               + (f" ({len(recorded)} of {len(cases)} cases read from its CSV)" if recorded else "")
               + (f" ({len(missing)} of {len(cases)} cases not run yet)" if missing else ""))
    return 0


def scored_run(member: stages.Case) -> tuple:
    """A scored case's entry of the study: (points, {region: {quantity: L2}}, (steps,
    wall s), training key), from its ``scores.json`` and ``probes.nc``."""
    full, heights = REGIONS
    scores = json.loads(member.scores_path.read_text())
    points = io.open_dataset(member.probes_path).sizes[io.PROBE]
    return (points, {full: scores["full_field"], heights: {n: _mean_over_heights(scores, n) for n in SHOWN}},
            (scores.get("iterations"), scores.get("wall_s")), stages.trained_key(member))


def recorded_runs(case: stages.Case, args: argparse.Namespace, items, csv_path: Path) -> dict:
    """The items whose row in an earlier sparsity CSV still stands: (strategy, seed,
    noise) -> (points, {region: {quantity: L2}}, (steps, wall s), training key).

    A study's run directories are caches: the committed repository keeps only each noisy
    run's ``probes.nc`` and ``run.json`` (a trained run is about 5 MB), and its CSV row,
    which carries the training's key (:data:`TRAINING_COLUMN`, the ``settings_sha256``
    its ``reconstruction.nc`` recorded). A row stands when the run's ``probes.nc`` is up
    to date with the reference, seed and noise, and the training this case would make now
    from that reference and those probes (:func:`pipeline.stages.training_key`: scene,
    budget, preset, device, seed) has the same key: the study then would train exactly
    the run whose scores the row holds, so a study resumes on a fresh clone or another
    machine. A row without a key (an older CSV) never stands, nor one that trained fewer
    than the budget's steps (:func:`_short_of_budget`: the guard stopped it on a slow or
    loaded machine, so its error is not the budget's, and the study trains it again)."""
    import csv

    if not (csv_path.is_file() and case.reference_path.is_file()):
        return {}
    with csv_path.open(newline="") as stream:
        rows = [row for row in csv.DictReader(stream) if row.get(TRAINING_COLUMN)]
    previous = {}
    for row in rows:
        item = (row["strategy"], int(row["seed"]), float(row["noise"]))
        steps, wall_s = row.get("iterations"), row.get("train_wall_s")
        entry = previous.setdefault(item, (int(row["points"]), {}, (int(steps) if steps else None,
                                                                    float(wall_s) if wall_s else None),
                                           row[TRAINING_COLUMN]))
        entry[1][row["region"]] = {name: float(row[name]) if row.get(name) else None for name in SHOWN}
    standing = {}
    for item in items:
        entry = previous.get(item)
        member = _member(case, *item)
        if entry is None or set(entry[1]) != set(REGIONS) or not stages.is_sampled(member, item[1], item[2]):
            continue
        if (stages.training_key(member, args.budget, args.device, item[1]) == entry[3]
                and not _short_of_budget(entry[2][0], args.budget)):
            standing[item] = entry
    return standing


def write_sparsity_outputs(case: stages.Case, budget: str, seeds: list[int], noises: list[float],
                           runs: dict, out: Path, stem: str, recorded: int = 0, code: str | None = None) -> list[str]:
    """``<stem>.csv`` (a row per run and region), ``.md`` (median and min-max over the
    seeds of each strategy and noise level, and the cases not run) and ``.png`` from
    ``runs``: (strategy, seed, noise) -> (probe points, {region: {quantity: L2}},
    (training steps, training wall s), training key or None), over the cases that have
    run, ``recorded`` of them read from the CSV's earlier rows (:func:`recorded_runs`);
    returns the names of those that have not. A run that trained fewer than the budget's
    steps (its wall-time guard stops a run early on a slower or loaded machine) is named
    under the table: its error is not the budget's. ``code``: the code the study runs
    (:func:`pipeline.report.code_commit` when it started; now if None)."""
    from pinn.recipes import BUDGETS

    rows = ["strategy,points,noise,seed,region," + ",".join(SHOWN) + f",iterations,train_wall_s,{TRAINING_COLUMN}"]
    for (probes, seed, noise), (points, regions, (steps, wall_s), key) in runs.items():
        for region, values in regions.items():
            rows.append(f"{probes},{points},{noise:g},{seed},{region}," + ",".join(
                "" if values[n] is None else f"{values[n]:.6e}" for n in SHOWN)
                + f",{'' if steps is None else steps},{'' if wall_s is None else f'{wall_s:.1f}'},{key or ''}")
    markdown = [f"# Sparsity study: `{case.name}`, budget `{budget}`", "",
                f"L2 relative error (SPEC section 5), full field and mean over the four analysis heights: "
                f"median over the seeds that have run (column `seeds`; of {len(seeds)}: 0 .. {len(seeds) - 1}), "
                f"[min, max] when more than one. "
                f"Noise is relative Gaussian noise on every probe value. Made by `pipeline study sparsity` "
                f"(code {code or report.code_commit()}); each run's directory is `<results>/{case.name}/<strategy>"
                f"[_noise<r>][_seed<s>]/`, its `run.json` saying when and where it trained"
                + (f"; {recorded} of the {len(runs)} runs are read from this study's CSV: their directories here "
                   f"keep only `probes.nc` and `run.json`, and the training key each row carries is the key "
                   f"their training would have today" if recorded else "") + ".", ""]
    table = ["| strategy | noise | seeds | region | " + " | ".join(f"`{n}`" for n in SHOWN) + " |",
             "|---|---|---|---|" + "---|" * len(SHOWN)]
    summary, counts = {}, {}
    for noise in noises:
        for probes in STRATEGIES:
            done = [seed for seed in seeds if (probes, seed, noise) in runs]
            counts[(probes, noise)] = len(done)
            label = f"`{probes}` ({runs[(probes, done[0], noise)][0]} points)" if done else f"`{probes}`"
            for region in REGIONS:
                cells = []
                for name in SHOWN:
                    median, low, high = spread([runs[(probes, seed, noise)][1][region][name] for seed in done])
                    summary[(probes, noise, region, name)] = (median, low, high)
                    if median is None:
                        cells.append("not run" if not done else "n/a")
                    elif len(done) > 1:
                        cells.append(f"{median:.2e} [{low:.1e}, {high:.1e}]")
                    else:
                        cells.append(f"{median:.2e}")
                table.append(f"| {label} | {noise:g} | {len(done)} of {len(seeds)} | {region} | "
                             + " | ".join(cells) + " |")
    markdown += _noise_summary(summary, counts, noises, len(seeds)) + table
    missing = [f"`{_run_name(probes, seed, noise)}`" for noise in noises for probes in STRATEGIES
               for seed in seeds if (probes, seed, noise) not in runs]
    short = [f"`{_run_name(*key)}` ({steps} steps)" for key, (_, _, (steps, _), _) in runs.items()
             if _short_of_budget(steps, budget)]
    if short:
        markdown += ["", f"Trained fewer than the budget's {BUDGETS[budget].iterations} steps ({len(short)} of "
                     f"{len(runs)}; the budget's wall-time guard stops a run early on a slower or loaded machine, "
                     f"so these errors are not the budget's): " + ", ".join(short) + "."]
    if missing:
        markdown += ["", f"Not run yet ({len(missing)} of {len(missing) + len(runs)}; tabulated while the study runs, "
                     f"or with `--tabulate-only`): "
                     + ", ".join(missing) + "."]
    io.write_bytes_atomic(("\n".join(rows) + "\n").encode(), out / f"{stem}.csv")
    io.write_bytes_atomic(("\n".join(markdown) + f"\n\n![L2 by strategy]({stem}.png)\n").encode(),
                          out / f"{stem}.md")
    over = f"{len(seeds)} seed(s)" if not missing else f"the seeds run so far of {len(seeds)}"
    _sparsity_plot(summary, noises, out / f"{stem}.png",
                   f"{case.name}, budget {budget}, median and min-max over {over}")
    return missing


def _noise_summary(summary: dict, counts: dict, noises: list[float], seeds: int) -> list[str]:
    """The table a reader looks at first: full-field L2 of u_z / eps_s / theta_s (median
    over the seeds), a row per strategy and a column per noise level, so how the error
    grows with sparsity (down) and with noise (across) reads at a glance."""
    lines = ["Full-field L2 of " + " / ".join(f"`{n}`" for n in HEADLINE) + f", median over the seeds "
             f"(of {seeds} unless the cell says fewer):", "",
             "| strategy | " + " | ".join(f"noise {noise:g}" for noise in noises) + " |",
             "|---|" + "---|" * len(noises)]
    for probes in STRATEGIES:
        cells = []
        for noise in noises:
            medians = [summary[(probes, noise, "full field", n)][0] for n in HEADLINE]
            done = counts[(probes, noise)]
            if not done:
                cells.append("not run")
                continue
            cells.append(" / ".join("n/a" if m is None else f"{m:.2e}" for m in medians)
                         + ("" if done == seeds else f" ({done} of {seeds} seeds)"))
        lines.append(f"| `{probes}` | " + " | ".join(cells) + " |")
    return lines + ["", "Every quantity, full field and mean over the analysis heights, median [min, max]:", ""]


def _medians_and_extent(triples) -> tuple[np.ndarray, list[np.ndarray]]:
    """Medians and the (below, above) error-bar lengths of (median, min, max) triples,
    NaN where a case has not run (matplotlib leaves those out)."""
    median = np.array([np.nan if m is None else m for m, _, _ in triples])
    low = np.array([np.nan if m is None else m - lo for m, lo, _ in triples])
    high = np.array([np.nan if m is None else hi - m for m, _, hi in triples])
    return median, [low, high]


def _sparsity_plot(summary: dict, noises: list[float], path: Path, title: str) -> None:
    """With more than one noise level, a first row of u_z, eps_s, theta_s against the
    noise level (a line per strategy, median and min-max over the seeds); then a bar
    panel per noise level of every quantity, all on one error axis so that panels compare."""
    from pipeline import figures

    plt = figures.plt
    trend = len(noises) > 1
    figure = plt.figure(figsize=(9, 3.6 * (len(noises) + trend)), constrained_layout=True)
    grid = figure.add_gridspec(len(noises) + trend, len(HEADLINE))
    colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(STRATEGIES)))
    if trend:
        positions = np.arange(len(noises))
        for column, name in enumerate(HEADLINE):
            ax = figure.add_subplot(grid[0, column])
            for index, (probes, colour) in enumerate(zip(STRATEGIES, colours)):
                median, extent = _medians_and_extent([summary[(probes, noise, "full field", name)]
                                                      for noise in noises])
                shift = (index - (len(STRATEGIES) - 1) / 2) * 0.06
                ax.errorbar(positions + shift, median, yerr=extent, color=colour, marker="o", ms=4,
                            capsize=2, lw=1.2, elinewidth=0.8, label=probes)
            ax.set_yscale("log")
            ax.set_xticks(positions, [f"{100 * noise:g} %" for noise in noises])
            ax.set_xlabel("probe noise")
            ax.set_title(f"{figures.LABELS[name]}: full-field $L_2$", fontsize=10)
            ax.grid(which="both", alpha=0.3)
            if column == 0:
                ax.set_ylabel(r"$L_2$ relative error")
                ax.legend(fontsize=7, loc="upper left")
    width = 0.8 / len(STRATEGIES)
    first = figure.add_subplot(grid[trend, :])
    axes = [first] + [figure.add_subplot(grid[row + trend, :], sharey=first) for row in range(1, len(noises))]
    for ax, noise in zip(axes, noises):
        for index, (probes, colour) in enumerate(zip(STRATEGIES, colours)):
            median, extent = _medians_and_extent([summary[(probes, noise, "full field", n)] for n in SHOWN])
            ax.bar(np.arange(len(SHOWN)) + (index - (len(STRATEGIES) - 1) / 2) * width, median, width=width,
                   color=colour, label=probes, yerr=extent, capsize=2, error_kw={"elinewidth": 0.8})
        ax.set_yscale("log")
        ax.set_xticks(range(len(SHOWN)), [figures.LABELS[n] for n in SHOWN])
        ax.set_ylabel(r"full-field $L_2$ relative error")
        ax.set_title(f"Sparsity study: {title}; probe noise {noise:g}", fontsize=10)
        ax.legend(fontsize=8, ncol=3, loc="upper left")
        ax.grid(axis="y", which="both", alpha=0.3)
    figures._save(figure, path)


#: The cost study's budgets and residual engines (``--budgets``, ``--engines``).
COST_BUDGETS = ("quick", "default", "long")
COST_ENGINES = ("autograd", "jets", "jets-compiled")
COST_PROBES = "heights8"


def cost_case(case: stages.Case, budget: str) -> stages.Case:
    """Where the cost study's run of ``budget`` lives: the case's own heights8 run for the
    budget ``run all`` trains (``default``), else ``<results>/studies/cost_runs/<budget>/``
    with the case's reference linked in, so the main results are never retrained."""
    if budget == "default":
        return case.with_probes(COST_PROBES)
    root = case.results / "studies" / "cost_runs" / budget
    if case.external_reference is not None:
        return stages.Case(case.scene, root, COST_PROBES, case.external_reference, case.name_map)
    return stages.linked_case(case.scene, root, COST_PROBES, case.reference_path)


def run_cost_one(args: argparse.Namespace, budget: str, *, progress: bool = False) -> str:
    """One budget-engine run's stages (in a dask worker or here); returns the budget."""
    case = cost_case(stages.case_from_args(args), budget)
    stages.run_case(case, budget=budget, device=args.device, progress=progress, report=False)
    return budget


def _cost_grid(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """(budget, engine, the budget that runs it) for every pair asked for."""
    from pinn.recipes import BUDGETS, ENGINES, engine_budget

    budgets = [b for b in (args.budgets or ",".join(COST_BUDGETS)).split(",") if b]
    engines = [e for e in (args.engines or ",".join(COST_ENGINES)).split(",") if e]
    for name in budgets:
        if name not in BUDGETS or "@" in name:
            raise BadInput(f"--budgets: unknown budget {name!r} (known: {', '.join(b for b in BUDGETS if '@' not in b)})")
    for engine in engines:
        if engine not in ENGINES:
            raise BadInput(f"--engines: unknown engine {engine!r} (known: {', '.join(ENGINES)})")
    return [(name, engine, engine_budget(name, engine)) for name in budgets for engine in engines]


def cost(args: argparse.Namespace) -> int:
    """``pipeline study cost``: what the PINN's accuracy costs in training time. Every
    budget of ``--budgets`` (quick, default, long) with every residual engine of
    ``--engines`` (nested autograd, eager jets, compiled jets) is trained on the case's
    heights8 probes, seed 0 (each an ordinary run of the stages: skipped when up to date,
    resumed after an interruption), here or on dask workers (:func:`run_cases`' rules);
    then, from each run's model.h5, the full-field L2 of u_z, eps_s, theta_s at every
    monitor point against the training wall time: ``cost_<case>.csv`` (every point),
    ``.md`` (the end of each run) and ``.png`` (log-log, one curve per run)."""
    case = stages.case_from_args(args)
    grid = _cost_grid(args)
    stages.stage_reference(case, resume=True, progress=False)
    runs = [budget for _, _, budget in grid]
    _run_tasks(args, run_cost_one, runs, label=lambda budget: budget)
    out = _studies_dir(case)
    stem = f"cost_{case.name}"
    write_cost_outputs(case, grid, out, stem)
    stages.say(f"study     wrote        {out / stem}.md, .csv, .png")
    return 0


def cost_points(model_path: Path) -> dict[str, np.ndarray]:
    """step, wall_s and the full-field L2 of u_z, eps_s, theta_s at every monitor point."""
    from pipeline.figures import read_history

    history = read_history(model_path)
    points = {"step": history.get("monitor_step"), "wall_s": history.get("monitor_wall_s"),
              **{name: history.get(f"l2_{name}") for name in HEADLINE}}
    if any(values is None for values in points.values()):
        raise BadInput(f"{model_path}: no full-field L2 record in its history (a model.h5 from before it "
                       f"was kept); retrain it")
    return {key: np.asarray(values, dtype=float) for key, values in points.items()}


def write_cost_outputs(case: stages.Case, grid, out: Path, stem: str) -> None:
    from pinn.recipes import BUDGETS
    from pipeline import figures
    from pipeline.score import PAPER_FULL_FIELD

    rows = ["budget,engine,step,wall_s," + ",".join(f"l2_{name}" for name in HEADLINE) + ",final"]
    paper = PAPER_FULL_FIELD.get(COST_PROBES, {})
    markdown = [f"# What the PINN's accuracy costs: `{stem}`", "",
                f"Scene `{case.name}`, `{COST_PROBES}` probes, seed 0, on this project's machine "
                f"({os.cpu_count()} cores, no GPU); each budget with each way of evaluating the residuals "
                "(`autograd`: nested reverse-mode autograd; `jets`: forward Taylor jets, eager; "
                "`jets-compiled`: the jets through torch.compile, what the budgets use). Full-field L2 "
                "relative error (SPEC section 5) at the end of each run; the CSV has every monitor point. "
                "Each row names the machine it trained on (its `run.json`): rows from different machines "
                "do not compare in time. Made by `pipeline study cost`.", "",
                "| budget | engine | iterations | training wall (s) | ms per iteration | L2 u_z | L2 eps_s | L2 theta_s "
                "| machine |",
                "|---|---|---|---|---|---|---|---|---|"]
    plt = figures.plt
    figure, axes = plt.subplots(1, 3, figsize=(14, 4.0), constrained_layout=True)
    colours = {"autograd": "tab:red", "jets": "tab:blue", "jets-compiled": "tab:green"}
    styles = {"quick": ":", "default": "-", "long": "--"}
    for name, engine, budget in grid:
        member = cost_case(case, budget)
        points = cost_points(member.model_path)
        last = len(points["step"]) - 1
        for index in range(len(points["step"])):
            rows.append(f"{name},{engine},{int(points['step'][index])},{points['wall_s'][index]:.3f},"
                        + ",".join(f"{points[q][index]:.6e}" for q in HEADLINE) + f",{int(index == last)}")
        steps, wall = int(points["step"][last]), float(points["wall_s"][last])
        planned = BUDGETS[budget].iterations
        per = 1e3 * wall / steps if steps else float("nan")
        machine = stages.read_log(member).get("machine", "n/a")
        markdown.append(f"| `{name}` | `{engine}` | {steps} of {planned} | {wall:.0f} | {per:.1f} | "
                        + " | ".join(f"{points[q][last]:.2e}" for q in HEADLINE) + f" | {machine} |")
        keep = points["wall_s"] > 0.0
        for ax, quantity in zip(axes, HEADLINE):
            ax.plot(points["wall_s"][keep], points[quantity][keep], color=colours.get(engine),
                    ls=styles.get(name, "-"), marker=".", ms=3, lw=1.2, label=f"{name}, {engine}")
            ax.plot(points["wall_s"][last], points[quantity][last], color=colours.get(engine), marker="o")
    for ax, quantity in zip(axes, HEADLINE):
        if quantity in paper:
            ax.axhline(paper[quantity], color="grey", lw=0.8, ls="-.", label="paper")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training wall time (s)")
        ax.set_title(f"full-field $L_2$ of {figures.LABELS[quantity]}", fontsize=9)
        ax.grid(which="both", alpha=0.3)
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    figure.suptitle(f"What the PINN's accuracy costs: {case.name}, {COST_PROBES}", fontsize=10)
    figures._save(figure, out / f"{stem}.png")
    io.write_bytes_atomic(("\n".join(rows) + "\n").encode(), out / f"{stem}.csv")
    markdown += ["", f"![L2 against training wall time]({stem}.png)", ""]
    io.write_bytes_atomic("\n".join(markdown).encode(), out / f"{stem}.md")


def main(args: argparse.Namespace) -> int:
    if args.kind == "sparsity":
        return sparsity(args)
    if args.kind == "cost" and getattr(args, "cfd", False):
        from pipeline import cfd_cost

        return cfd_cost.main(args)
    if getattr(args, "cfd", False):
        raise BadInput("pipeline study: --cfd goes with the cost study")
    if args.kind == "cost":
        if getattr(args, "tabulate_only", False):
            raise BadInput("pipeline study cost: --tabulate-only goes with --cfd (the PINN cost study "
                           "skips every run that is up to date, so a second call only tabulates)")
        return cost(args)
    raise BadInput(f"pipeline study: unknown study {args.kind!r}")
