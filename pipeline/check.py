"""``pipeline check FILE.nc``: can this file be a reference, and how well does it
satisfy the scene's steady KTGF equations (``--residual``, whole, developed region and
per z-band; SPEC section 7)?"""

from __future__ import annotations

import argparse
import json

from cfd.errors import BadInput
from cfd.scene import Scene, load_scene, parse_scene
from pipeline import io
from pipeline.stages import say


def check_main(args: argparse.Namespace) -> int:
    """``pipeline check FILE.nc [--var NAME=SOURCE ...] [--residual [--json]]``: can
    this file be a reference, and how well does it satisfy the scene's equations?"""
    name_map = io.parse_name_map(args.var)
    raw = io.open_dataset(args.file)
    scene = _check_scene(args, raw)
    if getattr(args, "residual", False):
        return _check_residual(args, scene, name_map)
    if (getattr(args, "json", False) or getattr(args, "developed_from", None) is not None
            or getattr(args, "plot", None) is not None or getattr(args, "bands", None) is not None):
        raise BadInput("pipeline check: --json, --developed-from, --bands and --plot go with --residual")
    try:
        io.validate_field(raw, str(args.file), scene.material.eps_max)
        form = "already in the contract form (SPEC section 6)"
    except Exception:  # whatever is wrong, the normalisation below names it
        form = "can be brought to the contract form (SPEC section 6)"
    normalised, notes = io.read_any_field(args.file, scene.material, name_map)
    x, z = normalised[io.X].values, normalised[io.Z].values
    say(f"{args.file}: ok, {form}")
    say(f"  grid     {x.size} x {z.size} cell centres, x in [{x[0]:.6g}, {x[-1]:.6g}] m, "
        f"z in [{z[0]:.6g}, {z[-1]:.6g}] m")
    for note in notes:
        say(f"  {note}")
    return 0


def _check_scene(args: argparse.Namespace, raw) -> Scene:
    return field_scene(raw, args.file, getattr(args, "scene", None))


def field_scene(raw, origin, requested: str | None = None) -> Scene:
    """``requested`` (a ``--scene``) when given; else the scene a project file
    records; else ``pipe``."""
    if requested:
        return load_scene(requested)
    recorded = raw.attrs.get("scene_toml")
    if isinstance(recorded, str) and recorded.strip():
        return parse_scene(recorded, origin=f"{origin} (its scene_toml attribute)",
                           default_name=str(raw.attrs.get("scene", "scene")))
    return load_scene("pipe")


#: ``check --residual`` and ``compare``: equal z-bands unless ``--bands`` says otherwise.
DEFAULT_BANDS = 8


def band_count(args: argparse.Namespace) -> int:
    """``--bands N`` (DEFAULT_BANDS when not given); N must be 1 or more."""
    count = getattr(args, "bands", None)
    if count is None:
        return DEFAULT_BANDS
    if count < 1:
        raise BadInput(f"--bands {count}: the number of z-bands must be 1 or more")
    return count


def _check_residual(args: argparse.Namespace, scene: Scene, name_map: dict[str, str]) -> int:
    """``check --residual``: the steady-KTGF consistency figures (SPEC section 7)."""
    from pinn.consistency import band_regions, consistency_maps

    plot = getattr(args, "plot", None)
    if plot is not None and plot.suffix.lower() != ".png":
        raise BadInput(f"--plot {plot}: the residual map is written as PNG; name a .png file")
    normalised, _ = io.read_any_field(args.file, scene.material, name_map)
    x, z = normalised[io.X].values, normalised[io.Z].values
    if x.size < 5 or z.size < 5:
        raise BadInput(f"{args.file}: a {x.size} x {z.size} grid is too small for the residual "
                       f"(5 x 5 cells at least)")
    fields = {name: normalised[name].values for name in ("u_x", "u_z", "eps_s", "theta_s")}
    developed_from = args.developed_from
    if developed_from is not None and not z[0] < developed_from < z[-1]:
        raise BadInput(f"--developed-from {developed_from}: must lie inside the field's z range "
                       f"({z[0]:.6g}, {z[-1]:.6g}) m")
    bands = band_count(args)
    try:
        band_regions(x, z, bands)
    except ValueError as error:  # more bands than the grid has rows for
        raise BadInput(f"{args.file}: --bands {bands}: {error}") from None
    figures, maps, developed = consistency_maps(x, z, fields, scene, developed_from, bands)
    if plot is not None:
        from pipeline.figures import residual_map_figure

        residual_map_figure(x, z, maps, developed, figures,
                            f"{args.file.name}: steady-KTGF residual, scene {scene.name}", plot)
    if args.json:
        print(json.dumps(figures), flush=True)
        return 0
    say(f"{args.file}: steady-KTGF residual of scene {scene.name} (RMS residual / RMS of the "
        f"equation's largest term)")
    say(f"  {'equation':<12} {'developed':>10} {'whole':>10}")
    for equation in figures["developed"]:
        say(f"  {equation:<12} {figures['developed'][equation]:>10.3g} {figures['whole'][equation]:>10.3g}")
    say(f"  developed region: z > {figures['developed_from_z']:.4g} m, two cells off the walls and the outlet")
    say("  per z-band (cells two off the walls, the inlet and the outlet; each relative to its band's "
        "largest term):")
    say(f"  {'z (m)':<15} " + " ".join(f"{equation:>10}" for equation in figures["developed"]))
    for band in figures["bands"]:
        where = f"{band['z_from']:.4g} - {band['z_to']:.4g}"
        say(f"  {where:<15} " + " ".join(f"{band[equation]:>10.3g}" for equation in figures["developed"])
            + ("  developed" if band["z_from"] >= figures["developed_from_z"] - 1e-12 else ""))
    if plot is not None:
        say(f"  residual maps: {plot}")
    return 0
