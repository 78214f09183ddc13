"""The stages a user runs and the rule that skips them (SPEC section 7).

Data flows one way: scene -> CFD reference (or a user's ``--reference`` file) ->
probes -> PINN training -> reconstruction -> scores -> figures and report. Each stage
writes its output atomically and records, in the output itself, the SHA-256 of its
inputs and settings (``inputs_sha256``). A stage is up to date when its output exists
and carries the key its inputs and settings give now; ``run all`` runs only the stages
that are not, so a second call does nothing and says so, and a call that was
interrupted picks up at the first stage whose output is missing (the CFD and training
stages also resume from their own checkpoints).

Where results go, for a case called ``<case>`` (the scene's name, or the stem of the
``--reference`` file when one is given, so an external field never replaces the
scene's own results):

- ``<out>/reference/<scene>.nc``: the scene's CFD reference;
- ``<out>/<case>/reference.nc``: a ``--reference`` file brought to the contract form;
- ``<out>/<case>/<probes>/``: ``probes.nc``, ``reconstruction.nc``, ``model.h5``,
  ``scores.json``, ``figures/*.png``, ``run.json`` (what ran, when, how long, where);
- ``<out>/<case>/report.md``; ``<out>/studies/``: the studies' tables and plots.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import time
from pathlib import Path

from cfd.errors import BadInput
from cfd.scene import Scene
from pipeline import io
from pipeline.case import Case, case_from_args, linked_case, seed_parent, seed_siblings, variant_name  # noqa: F401

#: Key written into every output this module makes, and read back to decide skipping.
KEY = "inputs_sha256"
#: Bumped when pipeline/figures.py changes what it draws, so old figures are redrawn.
FIGURES_VERSION = 3


def machine_description() -> str:
    """CPU model, core count and OS of this machine, for the report."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def say(message: str) -> None:
    print(message, flush=True)


# ---------------------------------------------------------------------------------
# The CFD and training stages belong to their own modules; these adapters are the
# only calls into them (tests replace them with fakes).
# ---------------------------------------------------------------------------------

def run_cfd(scene: Scene, results: Path, resume: bool, progress: bool) -> Path:
    from pipeline import cfd_stage

    return cfd_stage.run_cfd(scene, results, resume=resume, progress=progress)


def cfd_is_up_to_date(scene: Scene, path: Path) -> bool:
    from pipeline import cfd_stage

    return cfd_stage.is_up_to_date(scene, path)


def run_train(case: Case, budget: str, device: str, resume: bool, progress: bool, seed: int = 0,
              max_minutes: float | None = None) -> Path:
    from pipeline import train_stage

    return train_stage.run_train(case.scene, case.reference_path, case.probes_path, case.run_dir,
                                 budget=budget, device=device, resume=resume, progress=progress,
                                 probes=case.probes, seed=seed, max_minutes=max_minutes)


def train_is_up_to_date(case: Case, budget: str, device: str, seed: int = 0,
                        max_minutes: float | None = None) -> bool:
    from pipeline import train_stage

    return train_stage.is_up_to_date(case.scene, case.reference_path, case.probes_path, case.run_dir,
                                     budget=budget, device=device, probes=case.probes, seed=seed,
                                     max_minutes=max_minutes)


def training_key(case: Case, budget: str, device: str, seed: int = 0) -> str:
    """The key a training of this case would record now (the hash of its scene,
    reference, probes, budget, device and seed): computed without training, so that a
    study can tell whether a run recorded elsewhere is still the one it would make."""
    from pipeline import train_stage

    settings = train_stage.training_settings(case.scene, case.reference_path, case.probes_path,
                                             train_stage.resolve_budget(budget), device, seed, case.probes)
    return io.settings_sha256(settings, compact=False)  # the training's own form (train_stage.run_train)


def trained_key(case: Case) -> str | None:
    """The key the case's ``reconstruction.nc`` records (see :func:`training_key`), or None."""
    return _recorded_key(case.reconstruction_path, "settings_sha256")


# ---------------------------------------------------------------------------------
# Stages. Each returns True when it ran, False when its output was up to date.
# ---------------------------------------------------------------------------------

def _recorded_key(path: Path, name: str = KEY) -> str | None:
    """The ``inputs_sha256`` (or another key ``name``) a NetCDF or JSON output carries, or None."""
    if not path.is_file():
        return None
    try:
        if path.suffix == ".json":
            return json.loads(path.read_text()).get(name)
        if path.suffix == ".md":
            for line in path.read_text().splitlines():
                if line.startswith(f"<!-- {name}:"):
                    return line.split(":", 1)[1].strip(" ->")
            return None
        import netCDF4

        with netCDF4.Dataset(path) as handle:
            return getattr(handle, name, None)
    except Exception:  # an unreadable output is simply not up to date
        return None


def stage_reference(case: Case, resume: bool = True, progress: bool = True) -> bool:
    """The field every later stage reads: the scene's CFD reference, or a
    ``--reference`` file brought to the contract form (checked before anything is
    written, so a bad file leaves ``results/`` as it was)."""
    if case.external_reference is None:
        path = case.reference_path
        memo = lambda: _cfd_memo(case)  # noqa: E731
        check = lambda: cfd_is_up_to_date(case.scene, path)  # noqa: E731
        if path.is_file() and _verified(case, "cfd", memo, check):
            say(f"cfd       up to date   {path}")
            return False
        say(f"cfd       running      scene {case.scene.name} -> {path}")
        run_cfd(case.scene, case.results, resume=resume, progress=progress)
        _verified(case, "cfd", memo, check)
        return True
    source = case.external_reference
    key = io.settings_sha256(dict(stage="reference", file=io.file_sha256(source),
                                  name_map=case.name_map, scene=case.scene.content_hash))
    if _recorded_key(case.reference_path) == key:
        say(f"reference up to date   {case.reference_path} (from {source})")
        return False
    normalised, notes = io.read_any_field(source, case.scene.material, dict(case.name_map))
    _check_sampling(normalised, case, str(source))
    normalised.attrs.update(io.scene_attributes(case.scene))
    normalised.attrs[KEY] = key
    io.write_atomic(normalised, case.reference_path)
    say(f"reference brought to the contract form: {source} -> {case.reference_path}")
    for note in notes:
        say(f"          {note}")
    return True


def _check_sampling(field, case: Case, origin: str) -> None:
    """Stop before anything is written when the probes or the analysis heights do not
    fit the field's grid (a domain too short, a grid too coarse)."""
    from pipeline.sample import ANALYSIS_HEIGHTS, nearest_rows, sample_probes

    sample_probes(field, case.probes, eps_max=case.scene.material.eps_max, origin=origin)
    nearest_rows(field[io.Z].values, ANALYSIS_HEIGHTS, origin)


def _require(path: Path, stage: str) -> None:
    if not path.is_file():
        raise BadInput(f"{path}: not found; run `pipeline run {stage}` (or `pipeline run all`) first")


def sample_key(case: Case, seed: int, noise: float) -> str:
    return io.settings_sha256(dict(stage="sample", reference=io.file_sha256(case.reference_path),
                                   strategy=case.probes, seed=seed, noise=noise))


def is_sampled(case: Case, seed: int = 0, noise: float = 0.0) -> bool:
    """Whether the case's ``probes.nc`` was drawn from its reference with this seed and noise."""
    return _recorded_key(case.probes_path) == sample_key(case, seed, noise)


def stage_sample(case: Case, seed: int = 0, noise: float = 0.0) -> bool:
    """``probes.nc`` from the reference (SPEC section 3)."""
    from pipeline.sample import sample_probes

    _require(case.reference_path, "cfd")
    key = sample_key(case, seed, noise)
    if _recorded_key(case.probes_path) == key:
        say(f"sample    up to date   {case.probes_path}")
        return False
    reference = io.read_field(case.reference_path)
    probes = sample_probes(reference, case.probes, seed=seed, noise=noise,
                           eps_max=case.scene.material.eps_max, origin=str(case.reference_path))
    probes.attrs[KEY] = key
    probes.attrs["reference_file"] = str(case.reference_path)
    io.write_atomic(probes, case.probes_path)
    say(f"sample    wrote        {case.probes_path} ({probes.sizes[io.PROBE]} points, "
        f"{100 * probes.attrs['fraction_sampled']:.2f} % of the grid)")
    return True


def stage_train(case: Case, budget: str = "default", device: str = "cpu", resume: bool = True,
                progress: bool = True, seed: int = 0, max_minutes: float | None = None) -> bool:
    """``reconstruction.nc`` and ``model.h5`` (the training stage's own module); ``seed``
    draws the network's initial weights and the minibatches, as it draws the probes;
    ``max_minutes``: the user's time cap (``--max-minutes``), part of what is up to date."""
    _require(case.reference_path, "cfd")
    _require(case.probes_path, "sample")
    memo = lambda: _train_memo(case, budget, device, seed, max_minutes)  # noqa: E731
    check = lambda: train_is_up_to_date(case, budget, device, seed, max_minutes)  # noqa: E731
    if case.reconstruction_path.is_file() and _verified(case, "train", memo, check):
        say(f"train     up to date   {case.reconstruction_path}")
        return False
    capped = "" if max_minutes is None else f", capped at {max_minutes:g} min"
    say(f"train     running      budget {budget!r} on {device}{capped} -> {case.run_dir}")
    run_train(case, budget, device, resume=resume, progress=progress, seed=seed, max_minutes=max_minutes)
    _verified(case, "train", memo, check)
    return True


def validation_key(case: Case, budget: str = "default", device: str = "cpu", seed: int = 0,
                   split: str = "points") -> str:
    """The key ``validation.json`` records: everything its held-out errors rest on."""
    from pipeline import validation
    from pipeline.train_stage import budget_for, resolve_budget

    # the budget's settings for these probes (its preset's every value), not only its
    # name: a recipe changed under the same budget name is another validation
    return io.settings_sha256(dict(stage="validate", version=validation.VALIDATION_VERSION,
                                   scene=case.scene.content_hash, reference=io.file_sha256(case.reference_path),
                                   probes=io.file_sha256(case.probes_path), budget=budget, device=device, seed=seed,
                                   settings=budget_for(resolve_budget(budget), case.probes_path).settings(),
                                   **({"split": split} if split != "points" else {})))


def is_validated(case: Case, budget: str = "default", device: str = "cpu", seed: int = 0,
                 split: str = "points") -> bool:
    """True when the case's ``validation.json`` is the one :func:`stage_validate` would
    write now (for ``pipeline study sparsity --validate``: nothing runs)."""
    if not (case.validation_path.is_file() and case.reference_path.is_file() and case.probes_path.is_file()):
        return False
    return _recorded_key(case.validation_path) == validation_key(case, budget, device, seed, split)


def stage_validate(case: Case, budget: str = "default", device: str = "cpu", seed: int = 0,
                   progress: bool = True, split: str = "points") -> bool:
    """``validation.json``: held-out probe errors of a PINN trained on the other probes
    (:mod:`pipeline.validation`; no reference field enters it)."""
    from pipeline import validation

    _require(case.reference_path, "cfd")
    _require(case.probes_path, "sample")
    key = validation_key(case, budget, device, seed, split)
    if _recorded_key(case.validation_path) == key:
        say(f"validate  up to date   {case.validation_path}")
        return False
    held = {"points": "1/8 of the probes", "height": "one probe height",
            "pairs": "1/8 of the probes' mirror pairs"}.get(split, split)
    say(f"validate  running      budget {budget!r}, {held} held out -> {case.run_dir / 'validation'}")
    result = validation.validate(case.scene, case.reference_path, case.probes_path, case.run_dir, budget=budget,
                                 device=device, seed=seed, probes=case.probes, progress=progress, split=split)
    validation.write(result, case.validation_path, key)
    held = result["held_out_l2"]
    say(f"validate  wrote        {case.validation_path} (held-out probe L2: "
        + ", ".join(f"{name} {held[name]:.3g}" for name in ("u_z", "eps_s", "theta_s") if held[name] is not None)
        + ")")
    return True


# The CFD and training stages decide for themselves whether their output is up to date,
# but asking them means importing FiPy and torch (seconds). Once they have said yes, the
# answer is remembered in run.json under a key of everything it rests on -- the input
# and output files' bytes, the settings and the source of the code that decides -- so
# an unchanged second call answers from the key alone and stays fast.
_ROOT = Path(__file__).resolve().parent.parent
#: pipeline.io and the modules it gathers, through which both stages read and write.
_IO_MODULES = ("pipeline/io.py", "pipeline/contract.py", "pipeline/files.py", "pipeline/foreign.py")


def _code_sha256(paths) -> str:
    files = sorted(p for pattern in paths for p in _ROOT.glob(pattern) if p.is_file())
    return io.settings_sha256(dict(code=[[str(p.relative_to(_ROOT)), io.file_sha256(p)] for p in files]))


def _cfd_memo(case: Case) -> str:
    return io.settings_sha256(dict(stage="cfd", scene=case.scene.content_hash,
                                   reference=io.file_sha256(case.reference_path),
                                   code=_code_sha256(["cfd/*.py", "pipeline/cfd_stage.py", *_IO_MODULES])))


def _train_memo(case: Case, budget: str, device: str, seed: int = 0, max_minutes: float | None = None) -> str:
    files = [case.reference_path, case.probes_path, case.reconstruction_path, case.model_path]
    return io.settings_sha256(dict(stage="train", scene=case.scene.content_hash, budget=budget, device=device,
                                   **({"seed": seed} if seed else {}),
                                   **({"max_minutes": max_minutes} if max_minutes is not None else {}),
                                   probes=case.probes,
                                   files=[io.file_sha256(p) if p.is_file() else None for p in files],
                                   code=_code_sha256(["pinn/*.py", "cfd/*.py", "pipeline/train_stage.py",
                                                      *_IO_MODULES])))


def read_log(case: Case) -> dict:
    """The case's ``run.json`` (what ran, when, how long, where); {} when missing or unreadable."""
    try:
        return json.loads(case.run_log_path.read_text()) if case.run_log_path.is_file() else {}
    except ValueError:
        return {}


def _verified(case: Case, stage: str, memo, check) -> bool:
    """True when the stage's own ``check`` says its output is up to date, asked only
    when the remembered key ``memo()`` has changed; a yes is remembered."""
    key = memo()
    log = read_log(case)
    if log.get("verified", {}).get(stage) == key:
        return True
    if not check():
        return False
    log.setdefault("verified", {})[stage] = memo()
    io.write_bytes_atomic((json.dumps(log, indent=2) + "\n").encode(), case.run_log_path)
    return True


def _score_key(case: Case, siblings: dict[int, Case]) -> str:
    # layout 2: scores.json carries time_to_paper_s, read from model.h5's monitor record;
    # layout 3: and, for a seed-0 run with other seeds beside it, their spread;
    # layout 4: and how far apart their reconstructions lie (seed_disagreement);
    # layout 5: and the probes interpolated alone, with no physics (baseline);
    # layout 6: and the reference's own error against the scene's fine field (pipeline.fine)
    from pipeline.fine import fine_path

    fine = fine_path(case.scene, case.results)
    return io.settings_sha256(dict(
        stage="score", layout=6, reference=io.file_sha256(case.reference_path),
        fine=io.file_sha256(fine) if fine.is_file() and case.external_reference is None else None,
        reconstruction=io.file_sha256(case.reconstruction_path),
        probes=io.file_sha256(case.probes_path) if case.probes_path.is_file() else None,
        seeds={seed: io.file_sha256(member.scores_path) for seed, member in siblings.items()},
        fields={seed: io.file_sha256(member.reconstruction_path)
                for seed, member in siblings.items() if member.reconstruction_path.is_file()}))


def seed_fields(case: Case, siblings: dict[int, Case]) -> list[dict] | None:
    """The reconstructions of a seed-0 run and of the seeds beside it, {name: values}
    each, for :func:`pipeline.score.seed_disagreement`; None without other seeds, or
    where one of them keeps no ``reconstruction.nc`` (a noisy study run on a clone)."""
    from pipeline.score import DISAGREEING

    members = [case, *siblings.values()]
    if not siblings or not all(member.reconstruction_path.is_file() for member in members):
        return None
    fields = []
    for member in members:
        dataset = io.read_field(member.reconstruction_path)
        fields.append({name: dataset[name].values for name in DISAGREEING})
    return fields


def is_scored(case: Case, budget: str = "default", device: str = "cpu", seed: int = 0) -> bool:
    """True when the case's ``scores.json`` scores its current reconstruction, and its
    ``run.json`` remembers that training as verified against the inputs, settings and
    code it has now (the cheap half of the up-to-date test, :func:`_verified`: no check
    runs, nothing is written). What ``pipeline study sparsity --tabulate-only`` trusts."""
    if not (case.scores_path.is_file() and case.reconstruction_path.is_file() and case.reference_path.is_file()):
        return False
    if read_log(case).get("verified", {}).get("train") != _train_memo(case, budget, device, seed):
        return False
    return _recorded_key(case.scores_path) == _score_key(case, seed_siblings(case))


def stage_score(case: Case) -> bool:
    """``scores.json`` (SPEC sections 5 and 7)."""
    from pipeline.baseline import baseline_fields
    from pipeline.figures import read_history
    from pipeline.fine import fine_scores
    from pipeline.score import baseline_scores, score, seed_disagreement, seed_spread, time_to_paper

    _require(case.reference_path, "cfd")
    _require(case.reconstruction_path, "train")
    _require(case.probes_path, "sample")
    siblings = seed_siblings(case)
    key = _score_key(case, siblings)
    if _recorded_key(case.scores_path) == key:
        say(f"score     up to date   {case.scores_path}")
        return False
    reconstruction = io.read_field(case.reconstruction_path)
    reference = io.read_field(case.reference_path)
    scores = score(reconstruction, reference, case.scene.material)
    baseline = baseline_fields(io.read_probes(case.probes_path), reference, case.scene.material,
                               origin=str(case.probes_path))
    scores["baseline"] = baseline_scores(baseline, reference, case.scene.material)
    scores.update(fine_scores(case, reference, reconstruction))
    history = read_history(case.model_path)
    scores["time_to_paper_s"] = time_to_paper(
        history.get("monitor_wall_s"), {name: history.get(f"l2_{name}") for name in ("u_z", "eps_s", "theta_s")},
        case.probes)
    if scores["wall_s"] is None or scores["iterations"] is None:
        if scores["wall_s"] is None and history.get("wall_s") is not None:
            scores["wall_s"] = float(history["wall_s"][-1])
        if scores["iterations"] is None and history.get("iteration") is not None:
            scores["iterations"] = int(history["iteration"][-1])
    if "max_minutes" in reconstruction.attrs:
        # a run stopped on purpose (--max-minutes): said beside its scores, never hidden
        scores["capped"] = {"max_minutes": float(reconstruction.attrs["max_minutes"]),
                            "iterations": int(reconstruction.attrs.get("iterations", -1)),
                            "iterations_planned": reconstruction.attrs.get("iterations_planned")}
    if siblings:
        scores["seeds"] = seed_spread({0: scores, **{seed: json.loads(member.scores_path.read_text())
                                                     for seed, member in siblings.items()}})
        fields = seed_fields(case, siblings)
        if fields is not None:
            scores["seeds"]["disagreement"] = seed_disagreement(fields)[0]
    scores.update({"scene": case.scene.name, "probes": case.probes, KEY: key})
    io.write_bytes_atomic((json.dumps(scores, indent=2) + "\n").encode(), case.scores_path)
    full, alone = scores["full_field"], scores["baseline"]["full_field"]
    say(f"score     wrote        {case.scores_path} (full field L2: u_z {full['u_z']:.3g}, "
        f"eps_s {full['eps_s']:.3g}, theta_s {full['theta_s']:.3g}; probes alone: u_z {alone['u_z']:.3g}, "
        f"eps_s {alone['eps_s']:.3g}, theta_s {alone['theta_s']:.3g})")
    return True


def seed_maps(case: Case) -> dict | None:
    """The per-cell disagreement of a seed-0 run with the seeds beside it, for its
    figures; None where its scores record none (:func:`stage_score`)."""
    from pipeline.score import seed_disagreement

    if "disagreement" not in (json.loads(case.scores_path.read_text()).get("seeds") or {}):
        return None
    fields = seed_fields(case, seed_siblings(case))
    return None if fields is None else seed_disagreement(fields)[1]


def figures_key(case: Case) -> str:
    files = (case.reference_path, case.probes_path, case.reconstruction_path, case.scores_path)
    model = io.file_sha256(case.model_path) if case.model_path.is_file() else None
    return io.settings_sha256(dict(stage="figures", files=[io.file_sha256(p) for p in files], model=model,
                                   version=FIGURES_VERSION))


def stage_figures(case: Case) -> bool:
    """``figures/*.png`` for one probe strategy (:mod:`pipeline.figures`)."""
    for path, stage in ((case.reference_path, "cfd"), (case.probes_path, "sample"),
                        (case.reconstruction_path, "train"), (case.scores_path, "score")):
        _require(path, stage)
    key = figures_key(case)
    manifest_path = case.figures_dir / "manifest.json"
    if _recorded_key(manifest_path) == key:
        manifest = json.loads(manifest_path.read_text())
        if all((case.figures_dir / name).is_file() for name in manifest.get("figures", [])):
            say(f"figures   up to date   {case.figures_dir}")
            return False
    from pipeline import figures

    started = time.perf_counter()
    names = figures.make_figures(
        reference=io.read_field(case.reference_path),
        reconstruction=io.read_field(case.reconstruction_path),
        probes=io.read_probes(case.probes_path),
        scores=json.loads(case.scores_path.read_text()),
        model_path=case.model_path,
        out_dir=case.figures_dir,
        material=case.scene.material,
        title=f"{case.name}, {case.probes}",
        seed_maps=seed_maps(case),
    )
    manifest = {KEY: key, "figures": names, "wall_s": time.perf_counter() - started}
    io.write_bytes_atomic((json.dumps(manifest, indent=2) + "\n").encode(), manifest_path)
    say(f"figures   wrote        {len(names)} PNGs in {case.figures_dir}")
    return True


def scored_strategies(case: Case) -> list[str]:
    """The probe strategies of this case that have a ``scores.json``, in study order."""
    from pipeline.sample import STRATEGIES

    return [probes for probes in STRATEGIES if case.with_probes(probes).scores_path.is_file()]


def scored_runs(case: Case) -> list[Case]:
    """The seed-0 runs of this case that have a ``scores.json``: each probe strategy in
    study order, noise-free first, then its noisy runs (``<probes>_noise<r>``) by noise."""
    from pipeline.sample import STRATEGIES

    runs = []
    for probes in STRATEGIES:
        member = case.with_probes(probes).with_variant(0, 0.0)
        noisy = []
        if case.case_dir.is_dir():
            for path in case.case_dir.glob(f"{probes}_noise*"):
                match = re.fullmatch(re.escape(probes) + r"_noise([0-9.e+-]+)", path.name)
                if match and (path / "scores.json").is_file():
                    noisy.append(float(match.group(1)))
        runs += [run for run in [member] + [member.with_variant(0, noise) for noise in sorted(noisy)]
                 if run.scores_path.is_file()]
    return runs


def stage_report(case: Case) -> bool:
    """``<case>/report.md``, over every seed-0 run of the case that has scores."""
    from pipeline import report

    members = scored_runs(case)
    if not members:
        raise BadInput(f"{case.scores_path}: not found; run `pipeline run score` (or `pipeline run all`) first")
    parts = []
    for member in members:
        manifest = member.figures_dir / "manifest.json"
        parts.append([member.run_dir.name, io.file_sha256(member.scores_path),
                      io.file_sha256(manifest) if manifest.is_file() else None,
                      io.file_sha256(member.validation_path) if member.validation_path.is_file() else None,
                      # what ran and when, not the remembered checks, which change without a run
                      io.settings_sha256(dict(stages=read_log(member).get("stages", {})))])
    key = io.settings_sha256(dict(stage="report", parts=parts, version=report.REPORT_VERSION))
    if _recorded_key(case.report_path) == key:
        say(f"report    up to date   {case.report_path}")
        return False
    text = report.render_report(case, members)
    io.write_bytes_atomic((text + f"\n<!-- {KEY}: {key} -->\n").encode(), case.report_path)
    say(f"report    wrote        {case.report_path}")
    return True


def _log_stage(case: Case, stage: str, wall_s: float, extra: dict | None = None) -> None:
    """Record in ``run.json`` that ``stage`` ran, how long it took and where."""
    log = read_log(case)
    log.setdefault("stages", {})[stage] = {"wall_s": round(wall_s, 3), "finished": io.now_utc(), **(extra or {})}
    log.update({"scene": case.scene.name, "case": case.name, "probes": case.probes,
                "machine": machine_description()})
    io.write_bytes_atomic((json.dumps(log, indent=2) + "\n").encode(), case.run_log_path)


def run_case(case: Case, *, budget: str = "default", device: str = "cpu", seed: int = 0,
             noise: float = 0.0, progress: bool = True, report: bool = True,
             validate: bool | str | None = False, max_minutes: float | None = None) -> int:
    """Every stage of one case that is not up to date; the count of stages that ran.
    ``validate`` (True or a split of :data:`pipeline.validation.SPLITS`) adds the
    held-out probe validation after the score."""
    split = validate if isinstance(validate, str) else "points"
    ran = 0
    timed = [
        ("cfd", lambda: stage_reference(case, resume=True, progress=progress), {}),
        ("sample", lambda: stage_sample(case, seed=seed, noise=noise), {"seed": seed, "noise": noise}),
        ("train", lambda: stage_train(case, budget=budget, device=device, resume=True, progress=progress,
                                      seed=seed, max_minutes=max_minutes),
         {"budget": budget, "device": device, **({"max_minutes": max_minutes} if max_minutes else {})}),
        ("score", lambda: stage_score(case), {}),
        ("figures", lambda: stage_figures(case), {}),
    ]
    if validate:
        timed.append(("validate", lambda: stage_validate(case, budget=budget, device=device, seed=seed,
                                                         progress=progress, split=split),
                      {"budget": budget, "split": split}))
    for stage, action, extra in timed:
        started = time.perf_counter()
        if action():
            ran += 1
            _log_stage(case, stage, time.perf_counter() - started, extra)
    # a new score of seed N changes the spread its seed-0 run records: rescore that run
    # (its figures follow its scores), so the report never reads a stale spread
    parent = seed_parent(case)
    if parent is not None and parent.scores_path.is_file() and parent.reconstruction_path.is_file():
        if stage_score(parent):
            stage_figures(parent)
            ran += 1
    # the report covers the seed-0 runs (with the other seeds' spread): none yet, none to write
    if report and scored_runs(case) and stage_report(case):
        ran += 1
    return ran


# ---------------------------------------------------------------------------------
# Commands.
# ---------------------------------------------------------------------------------

def headline(case: Case) -> list[str]:
    """The case's full-field L2 of u_z, eps_s, theta_s beside the paper's figures, and
    where the report is: what ``run all`` ends with, run or up to date."""
    from pipeline.score import PAPER_FULL_FIELD

    if not case.scores_path.is_file():
        return [f"report: {case.report_path}"]
    scores = json.loads(case.scores_path.read_text())
    full, alone = scores["full_field"], (scores.get("baseline") or {}).get("full_field", {})
    paper = PAPER_FULL_FIELD.get(case.probes, {})
    lines = [f"full-field L2 relative error, {case.name}/{case.run_dir.name}:",
             f"  {'':<8} {'this run':>9} {'paper':>8} {'probes alone':>12}"]
    for name in ("u_z", "eps_s", "theta_s"):
        ours = "n/a" if full.get(name) is None else f"{full[name]:.2e}"
        theirs = f"{paper[name]:.1e}" if name in paper else "n/a"
        interpolated = "n/a" if alone.get(name) is None else f"{alone[name]:.2e}"
        lines.append(f"  {name:<8} {ours:>9} {theirs:>8} {interpolated:>12}")
    lines.append(f"report: {case.report_path}")
    return lines


def progress_wanted(args: argparse.Namespace | None = None) -> bool:
    """Progress on unless ``--quiet``: a bar on a terminal, lines in a log."""
    return not getattr(args, "quiet", False)


def main(args: argparse.Namespace) -> int:
    """Entry point of ``pipeline run cfd|sample|train|score|report|all`` and ``check``
    (see :mod:`pipeline.cli`, which dispatches ``study`` to :mod:`pipeline.studies`)."""
    if args.command == "check":
        from pipeline.check import check_main

        return check_main(args)
    if args.command != "run":
        raise BadInput(f"pipeline: unknown command {args.command!r}")
    case = case_from_args(args)
    started = time.perf_counter()
    if args.stage == "cfd":
        if case.external_reference is not None:
            raise BadInput("pipeline run cfd: --reference replaces the CFD stage; use it with sample, train or all")
        if getattr(args, "fine", False):
            from pipeline.fine import run_fine

            run_fine(case.scene, case.results, progress=progress_wanted(args))
            return 0
        path = case.reference_path
        if not args.resume and path.is_file() and cfd_is_up_to_date(case.scene, path):
            say(f"cfd       up to date   {path}; nothing to do")
            return 0
        run_cfd(case.scene, case.results, resume=args.resume, progress=progress_wanted(args))
        return 0
    if args.stage == "sample":
        if case.external_reference is not None:
            stage_reference(case)
        stage_sample(case, seed=args.seed, noise=args.noise)
        return 0
    if args.stage == "train":
        if case.external_reference is not None:
            stage_reference(case)
        stage_train(case, budget=args.budget, device=args.device, resume=args.resume,
                    progress=progress_wanted(args), seed=int(getattr(args, "seed", 0) or 0),
                    max_minutes=getattr(args, "max_minutes", None))
        if getattr(args, "validate", None):
            stage_validate(case, budget=args.budget, device=args.device, seed=int(getattr(args, "seed", 0) or 0),
                           progress=progress_wanted(args), split=args.validate)
        return 0
    if args.stage == "score":
        stage_score(case)
        return 0
    if args.stage == "report":
        for member in scored_runs(case):
            stage_figures(member)
        stage_report(case)
        return 0
    if args.stage == "all":
        # another seed or noise level is another run: results/<case>/<probes>_noise0.05_seed1/
        case = case.with_variant(args.seed, args.noise)
        ran = run_case(case, budget=args.budget, device=args.device, seed=args.seed, noise=args.noise,
                       progress=progress_wanted(args), validate=getattr(args, "validate", None),
                       max_minutes=getattr(args, "max_minutes", None))
        elapsed = time.perf_counter() - started
        if ran == 0:
            say(f"pipeline: everything is up to date for {case.name}/{case.probes}; nothing to do "
                f"({elapsed:.1f} s)")
        else:
            say(f"pipeline: {ran} stage(s) ran in {elapsed:.1f} s")
        for line in headline(case):
            say(line)
        return 0
    raise BadInput(f"pipeline run: unknown stage {args.stage!r}")
