"""A case: one scene (perhaps with an external reference) and one probe strategy, with
the paths of everything made for it (SPEC section 7's layout), its seeds' siblings,
and the case a command line names."""

from __future__ import annotations

import argparse
import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

from cfd.errors import BadInput
from cfd.scene import Scene, load_scene
from pipeline import io


@dataclass(frozen=True)
class Case:
    """One scene (and perhaps one external reference) with one probe strategy, and the
    paths of everything made for it."""

    scene: Scene
    results: Path
    probes: str = "heights8"
    external_reference: Path | None = None
    name_map: tuple[tuple[str, str], ...] = ()
    #: a study's seed and noise beside the strategy: "" for seed 0 without noise,
    #: else "_noise0.05", "_seed1", "_noise0.05_seed1" (see :func:`variant_name`)
    variant: str = ""

    @property
    def name(self) -> str:
        return self.external_reference.stem if self.external_reference else self.scene.name

    @property
    def case_dir(self) -> Path:
        return self.results / self.name

    @property
    def reference_path(self) -> Path:
        if self.external_reference:
            return self.case_dir / "reference.nc"
        return self.results / "reference" / f"{self.scene.name}.nc"

    @property
    def run_dir(self) -> Path:
        return self.case_dir / f"{self.probes}{self.variant}"

    @property
    def probes_path(self) -> Path:
        return self.run_dir / "probes.nc"

    @property
    def reconstruction_path(self) -> Path:
        return self.run_dir / "reconstruction.nc"

    @property
    def model_path(self) -> Path:
        return self.run_dir / "model.h5"

    @property
    def scores_path(self) -> Path:
        return self.run_dir / "scores.json"

    @property
    def validation_path(self) -> Path:
        return self.run_dir / "validation.json"

    @property
    def figures_dir(self) -> Path:
        return self.run_dir / "figures"

    @property
    def run_log_path(self) -> Path:
        return self.run_dir / "run.json"

    @property
    def report_path(self) -> Path:
        return self.case_dir / "report.md"

    def with_probes(self, probes: str) -> "Case":
        return dataclasses.replace(self, probes=probes)

    def with_variant(self, seed: int, noise: float) -> "Case":
        return dataclasses.replace(self, variant=variant_name(seed, noise))


def linked_case(scene: Scene, results: Path, probes: str, reference: Path) -> Case:
    """A case in its own results tree ``results`` whose scene reference is the existing
    file ``reference``, linked in (not copied, not recomputed): the ablation's rows and the
    cost study's runs, which must not touch the main results tree."""
    case = Case(scene, Path(results), probes)
    case.reference_path.parent.mkdir(parents=True, exist_ok=True)
    if not case.reference_path.exists():
        case.reference_path.symlink_to(Path(reference).resolve())
    return case


def variant_name(seed: int, noise: float) -> str:
    """The run-directory suffix of a seed and a noise level (none for 0 and 0)."""
    return (f"_noise{noise:g}" if noise else "") + (f"_seed{seed}" if seed else "")


def seed_siblings(case: Case) -> dict[int, Case]:
    """The other seeds of a seed-0 run that have been scored: seed -> its case (run
    directories ``<probes>[_noise<r>]_seed<N>`` beside this one); none for a run that is
    itself another seed's."""
    if "_seed" in case.variant or not case.case_dir.is_dir():
        return {}
    pattern = re.compile(re.escape(case.run_dir.name) + r"_seed([1-9][0-9]*)")
    found = {}
    for path in case.case_dir.iterdir():
        match = pattern.fullmatch(path.name)
        if match and (path / "scores.json").is_file():
            found[int(match.group(1))] = dataclasses.replace(case, variant=f"{case.variant}_seed{match.group(1)}")
    return dict(sorted(found.items()))


def seed_parent(case: Case) -> Case | None:
    """The seed-0 run whose ``scores.json`` records this run's seed among its spread
    (see :func:`seed_siblings`); None for a seed-0 run."""
    match = re.fullmatch(r"(.*)_seed[1-9][0-9]*", case.variant)
    if match is None:
        return None
    return dataclasses.replace(case, variant=match.group(1))


def case_from_args(args: argparse.Namespace) -> Case:
    """The case a command line names: ``--scene``, ``--out``, ``--probes``, ``--reference``."""
    scene = load_scene(getattr(args, "scene", "pipe"))
    reference = getattr(args, "reference", None)
    name_map = io.parse_name_map(getattr(args, "var", None))
    results = Path(getattr(args, "out", "results"))
    if reference is not None:
        reference = Path(reference)
        if not reference.is_file():
            raise BadInput(f"{reference}: file not found (--reference)")
        own = results / "reference" / f"{scene.name}.nc"
        if own.is_file() and own.resolve() == reference.resolve() and not name_map:
            reference = None  # the scene's own reference: the ordinary case, not an external one
    return Case(scene, results, getattr(args, "probes", "heights8"),
                reference, tuple(sorted(name_map.items())))
