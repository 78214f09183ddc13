"""The truth's own error: a scene's reference beside the same physics on a finer grid.

The fine field of a scene is the scene on a grid refined by :data:`FACTOR` in both
directions with the bounded second-order scheme (a rung of ``pipeline study cost
--cfd``, :func:`pipeline.cfd_cost.rung_scene`), averaged conservatively onto the
scene's own grid (each coarse cell the mean of the fine cells it covers,
:func:`pipeline.compare.coarsened`) and kept as ``results/reference/<scene>_fine.nc``.
Against it every score gains two figures: how far the reference itself lies from the
grid-converged field (``reference_error``), and the reconstruction's error against the
finer field (``against_fine``). The averaged file carries its provenance: the fine
grid, the scheme, the wall time, and the fine scene's text and hash.

``pipeline run cfd --fine`` makes it (the fine run resumes from its checkpoint, so it
can span sessions); a scene without one says so in its scores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from cfd.scene import Scene
from pipeline import io

#: How many times finer the fine grid is in each direction.
FACTOR = 2
#: The convection scheme of the fine run: the bounded second-order one.
SCHEME = "van_leer"


def fine_path(scene: Scene, results: Path) -> Path:
    return Path(results) / "reference" / f"{scene.name}_fine.nc"


def fine_scene(scene: Scene) -> Scene:
    """``scene`` on the grid :data:`FACTOR` times finer, with :data:`SCHEME`."""
    from pipeline.cfd_cost import rung_scene

    return rung_scene(scene, FACTOR * scene.grid.nx, FACTOR * scene.grid.nz, SCHEME)


def averaged(fine: xr.Dataset, scene: Scene, source: Path) -> xr.Dataset:
    """The fine field ``fine`` averaged onto ``scene``'s grid, derived quantities from the
    averaged primary ones through the shared closures, with its provenance."""
    from pipeline.compare import coarsened

    nz, nx = fine.sizes[io.Z], fine.sizes[io.X]
    if (nz, nx) != (FACTOR * scene.grid.nz, FACTOR * scene.grid.nx):
        raise BadInput(f"{source}: a {nx}x{nz} grid is not {FACTOR}x finer than scene {scene.name}'s "
                       f"{scene.grid.nx}x{scene.grid.nz}")
    primary = {name: coarsened(np.asarray(fine[name].transpose(io.Z, io.X).values, dtype=np.float64), FACTOR)
               for name in io.PRIMARY}
    fields = io.add_derived(primary, scene.material)
    kept = ("scene", "scene_sha256", "scene_toml", "cfd_solver_version", "convection_scheme", "wall_time_s",
            "steps", "sweeps_total", "simulated_time_s", "averaging_window_start_s", "averaging_window_end_s")
    attrs = {f"fine_{key}": fine.attrs[key] for key in kept if key in fine.attrs}
    attrs.update({
        **io.scene_attributes(scene),
        "fine_grid": f"{nx}x{nz}",
        "averaged_onto": f"{scene.grid.nx}x{scene.grid.nz}",
        "averaging_onto_grid": f"conservative: each cell the mean of the {FACTOR} x {FACTOR} fine cells it covers; "
                               "derived quantities from the averaged primary fields",
        "fine_sha256": io.file_sha256(source),
    })
    return io.field_dataset(
        scene.x_centres, scene.z_centres, fields,
        title=f"KTGF scene {scene.name} on a {nx} x {nz} grid ({fine.attrs.get('convection_scheme', SCHEME)}), "
              f"averaged onto its {scene.grid.nx} x {scene.grid.nz} grid",
        source=str(fine.attrs.get("source", "granular-pinn cfd solver")),
        history=f"pipeline run cfd --scene {scene.name} --fine",
        attrs=attrs,
    )


def is_fine_of(path: Path, scene: Scene) -> bool:
    """Whether ``path`` is the fine field of ``scene`` as it is now (the fine scene's
    hash it records is that of :func:`fine_scene`)."""
    if not Path(path).is_file():
        return False
    try:
        recorded = io.open_dataset(path).attrs.get("fine_scene_sha256")
    except BadInput:
        return False
    return recorded == fine_scene(scene).content_hash


def run_fine(scene: Scene, results: Path, progress: bool = True) -> Path:
    """Make (or resume) the fine run under ``results/studies/cfd_ladder`` and write the
    averaged field; returns its path. Nothing runs when it is up to date."""
    from pipeline import cfd_stage, stages

    out = fine_path(scene, results)
    if is_fine_of(out, scene):
        stages.say(f"cfd       up to date   {out}")
        return out
    rung = fine_scene(scene)
    root = Path(results) / "studies" / "cfd_ladder"
    rung_path = cfd_stage.reference_path(rung, root)
    if not cfd_stage.is_up_to_date(rung, rung_path):
        stages.say(f"cfd       running      {rung.name} -> {rung_path}")
        cfd_stage.run_cfd(rung, root, resume=True, progress=progress)
    io.write_atomic(averaged(io.read_field(rung_path), scene, rung_path), out)
    stages.say(f"cfd       wrote        {out} ({rung.grid.nx}x{rung.grid.nz} averaged onto "
               f"{scene.grid.nx}x{scene.grid.nz})")
    return out


def fine_scores(case, reference: xr.Dataset, reconstruction: xr.Dataset) -> dict:
    """``reference_error`` and ``against_fine`` of ``scores.json`` (SPEC section 7) for a
    case: {"reference_error": {full_field, heights}, "against_fine": {full_field,
    heights}, "fine_field": path}, or, where the scene has no fine field (or an external
    reference stands in for the CFD), {"reference_error": None, "fine_field_note": why}."""
    from pipeline.score import score

    path = fine_path(case.scene, case.results)
    if case.external_reference is not None:
        return {"reference_error": None, "fine_field_note": "an external reference: no finer field of it"}
    if not is_fine_of(path, case.scene):
        return {"reference_error": None,
                "fine_field_note": f"scene {case.scene.name} has no fine field ({path}; `pipeline run cfd --fine`)"}
    fine = io.read_field(path)
    own = score(reference, fine, case.scene.material)
    against = score(reconstruction, fine, case.scene.material)
    return {"reference_error": {"full_field": own["full_field"], "heights": own["heights"]},
            "against_fine": {"full_field": against["full_field"], "heights": against["heights"]},
            "fine_field": str(path), "fine_grid": str(fine.attrs.get("fine_grid"))}
