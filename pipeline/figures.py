"""The paper's figure set, as PNG files (matplotlib, Agg backend).

- ``contours_<q>.png`` for q in u_x, u_z, eps_s, theta_s: CFD, PINN and |PINN - CFD|
  side by side, with the probe rows (dashed) or points drawn on, and the z = 0.15 m
  line that separates the inlet-development section (paper Figs. 3, 9).
- ``profiles.png``: radial profiles at the four analysis heights for u_z, eps_s,
  theta_s (log), mu_s, k_s, gamma_s, p_kin, p_col, PINN against CFD (paper Fig. 4).
- ``l2_full_field.png`` and ``l2_heights.png``: the L2 relative errors (paper Figs. 5, 6).
- ``training_history.png``: loss terms, w_data, and full-field L2 against wall time,
  from the ``history`` group of ``model.h5``.

Plotting only: every number drawn comes from the files and ``scores.json``; derived
fields come from the shared closures through :func:`pipeline.score.scored_fields`.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from cfd.scene import Material  # noqa: E402
from pipeline import io  # noqa: E402
from pipeline.sample import ANALYSIS_HEIGHTS, RANDOM_SPLIT_Z, cell_faces, nearest_rows  # noqa: E402
from pipeline.score import scored_fields  # noqa: E402

CONTOURED = ("u_x", "u_z", "eps_s", "theta_s")
PROFILED = ("u_z", "eps_s", "theta_s", "mu_s", "k_s", "gamma_s", "p_kin", "p_col")
#: Symbols for titles and axes.
LABELS = {
    "u_x": r"$u_x$", "u_z": r"$u_z$", "eps_s": r"$\varepsilon_s$", "theta_s": r"$\Theta_s$",
    "mu_s": r"$\mu_s$", "k_s": r"$k_s$", "gamma_s": r"$\gamma_s$", "p_kin": r"$p_{s,kin}$",
    "p_col": r"$p_{s,col}$",
}
DPI = 130


def _label(name: str) -> str:
    return f"{LABELS.get(name, name)} ({io.VARIABLES[name][0]})"


def _wants_log(*arrays: np.ndarray) -> bool:
    """Log scale for a positive quantity that spans more than two decades."""
    values = np.concatenate([np.ravel(a) for a in arrays])
    return bool(np.all(values > 0) and values.max() / values.min() > 100.0)


def _save(figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.tmp.png")
    figure.savefig(temporary, dpi=DPI, bbox_inches="tight")
    plt.close(figure)
    temporary.replace(path)


def _draw_probes(ax, probes: xr.Dataset) -> None:
    heights = np.asarray(probes.attrs.get("row_heights", []), dtype=np.float64).ravel()
    if heights.size:
        for height in heights:
            ax.axhline(height, color="white", lw=0.8, ls="--")
            ax.axhline(height, color="black", lw=0.3, ls="--")
    else:
        ax.scatter(probes[io.X].values, probes[io.Z].values, s=1.5, c="white", edgecolors="black",
                   linewidths=0.2)
    ax.axhline(RANDOM_SPLIT_Z, color="black", lw=0.8, ls=":")


def contour_figure(name: str, reference: xr.Dataset, reconstruction: xr.Dataset, probes: xr.Dataset,
                   title: str, path: Path) -> None:
    """CFD | PINN | absolute error of one primary quantity over the whole domain."""
    x = reference[io.X].values
    z = reference[io.Z].values
    truth = reference[name].transpose(io.Z, io.X).values
    predicted = reconstruction[name].transpose(io.Z, io.X).values
    error = np.abs(predicted - truth)
    height_ratio = (z[-1] - z[0]) / (x[-1] - x[0])
    figure, axes = plt.subplots(1, 3, figsize=(7.2, min(10.0, 1.0 + 0.95 * height_ratio)),
                                sharey=True, constrained_layout=True)
    if name == "theta_s" and truth.min() > 0:
        norm = LogNorm(vmin=truth.min(), vmax=truth.max())
        shown = (truth, np.clip(predicted, truth.min(), None))
    else:
        low, high = truth.min(), truth.max()
        if low == high:
            low, high = low - 1.0, high + 1.0
        norm = plt.Normalize(vmin=low, vmax=high)
        shown = (truth, predicted)
    for ax, values, heading in zip(axes[:2], shown, ("CFD", "PINN")):
        mesh = ax.pcolormesh(x, z, values, norm=norm, cmap="jet", shading="nearest", rasterized=True)
        ax.set_title(heading)
    figure.colorbar(mesh, ax=axes[:2], shrink=0.6, label=_label(name))
    mesh = axes[2].pcolormesh(x, z, error, cmap="viridis", shading="nearest", rasterized=True)
    axes[2].set_title("|PINN - CFD|")
    figure.colorbar(mesh, ax=axes[2], shrink=0.6, label=f"|error| ({io.VARIABLES[name][0]})")
    for ax in axes:
        _draw_probes(ax, probes)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_xlim(*cell_faces(x))
        ax.set_ylim(*cell_faces(z))
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("z (m)")
    figure.suptitle(f"{LABELS[name]}: {title}", fontsize=10)
    _save(figure, path)


def profiles_figure(reference: xr.Dataset, reconstruction: xr.Dataset, material: Material,
                    title: str, path: Path) -> None:
    """Radial profiles at the analysis heights, PINN (dashed) against CFD (solid)."""
    truth = scored_fields(reference, material)
    predicted = scored_fields(reconstruction, material)
    x = reference[io.X].values
    rows = nearest_rows(reference[io.Z].values, ANALYSIS_HEIGHTS, "reference")
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, len(rows)))
    figure, axes = plt.subplots(2, 4, figsize=(13, 6.2), constrained_layout=True)
    for ax, name in zip(axes.ravel(), PROFILED):
        for row, height, colour in zip(rows, ANALYSIS_HEIGHTS, colours):
            ax.plot(x, truth[name][row], color=colour, lw=1.6, label=f"z = {height} m")
            ax.plot(x, predicted[name][row], color=colour, lw=1.0, ls="--", marker="o", ms=2.0,
                    markevery=max(1, x.size // 20))
        if name == "theta_s" or _wants_log(*(truth[name][row] for row in rows)):
            ax.set_yscale("log")
        ax.set_title(LABELS[name])
        ax.set_xlabel("x (m)")
        ax.set_ylabel(_label(name), fontsize=8)
        ax.tick_params(labelsize=7)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles += [plt.Line2D([], [], color="grey", lw=1.6), plt.Line2D([], [], color="grey", ls="--", marker="o", ms=2)]
    labels += ["CFD", "PINN"]
    figure.legend(handles, labels, loc="outside lower center", ncol=6, fontsize=8)
    figure.suptitle(f"Radial profiles at the analysis heights (not supervised): {title}", fontsize=10)
    _save(figure, path)


def _bars(ax, values: list[float | None], offset: float, width: float, colour, label: str) -> None:
    positions = np.arange(len(values)) + offset
    heights = [np.nan if v is None else v for v in values]
    ax.bar(positions, heights, width=width, color=colour, label=label)


def l2_figures(scores: dict, title: str, full_path: Path, heights_path: Path) -> None:
    """Bar charts of the L2 relative errors: full field, and per analysis height."""
    names = list(io.SCORED)
    ticks = [LABELS[n] for n in names]
    figure, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
    full = [scores["full_field"].get(n) for n in names]
    _bars(ax, full, 0.0, 0.6, "tab:blue", "full field")
    for position, value in enumerate(full):
        if value is not None:
            ax.text(position, value, f"{value:.2g}", ha="center", va="bottom", fontsize=7)
    ax.set_yscale("log")
    ax.set_xticks(range(len(names)), ticks)
    ax.set_ylabel(r"$L_2$ relative error")
    ax.set_title(f"Full-field $L_2$ relative error: {title}", fontsize=10)
    ax.grid(axis="y", which="both", alpha=0.3)
    _save(figure, full_path)

    figure, ax = plt.subplots(figsize=(8.5, 3.8), constrained_layout=True)
    heights = list(scores["heights"])
    width = 0.8 / max(1, len(heights))
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, len(heights)))
    for index, (height, colour) in enumerate(zip(heights, colours)):
        _bars(ax, [scores["heights"][height].get(n) for n in names], (index - (len(heights) - 1) / 2) * width,
              width, colour, f"z = {height} m")
    ax.set_yscale("log")
    ax.set_xticks(range(len(names)), ticks)
    ax.set_ylabel(r"$L_2$ relative error")
    ax.set_title(f"$L_2$ relative error at the analysis heights: {title}", fontsize=10)
    ax.legend(fontsize=8, ncol=2)
    ax.grid(axis="y", which="both", alpha=0.3)
    _save(figure, heights_path)


def _log_maps(x: np.ndarray, z: np.ndarray, maps: dict[str, np.ndarray], titles: dict[str, str], decorate,
              colour_label: str, title: str, path: Path, extra_panel=None) -> None:
    """One panel per map on the grid, |values| on a log scale from 1e-4 to 1; each
    panel's title from ``titles``, ``decorate(ax)`` drawing what it marks;
    ``extra_panel(ax)``, when given, draws one more panel at the right, twice as wide,
    over the same z range and as tall."""
    if extra_panel is None:
        figure, axes = plt.subplots(1, len(maps), figsize=(2.6 * len(maps), 7.2), sharey=True,
                                    constrained_layout=True)
        axes = np.atleast_1d(axes)
    else:
        # twice a map's width, as tall as the maps (whose aspect is the domain's)
        figure, axes = plt.subplots(1, len(maps) + 1, figsize=(2.6 * (len(maps) + 2), 7.2),
                                    gridspec_kw={"width_ratios": [1] * len(maps) + [2]}, constrained_layout=True)
        for ax in axes[1:-1]:
            ax.sharey(axes[0])
            ax.tick_params(labelleft=False)
        (x_low, x_high), (z_low, z_high) = cell_faces(x), cell_faces(z)
        axes[-1].set_box_aspect((z_high - z_low) / (x_high - x_low) / 2.0)
        axes[-1].set_ylim(z_low, z_high)
        extra_panel(axes[-1])
        axes = axes[:-1]
    norm = LogNorm(vmin=1e-4, vmax=1.0)
    for ax, (name, values) in zip(axes, maps.items()):
        mesh = ax.pcolormesh(x, z, np.maximum(np.abs(values), 1e-12), norm=norm, cmap="magma",
                             shading="nearest")
        decorate(ax)
        ax.set_title(titles[name], fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_xticks(cell_faces(x))              # the two walls
        ax.tick_params(axis="x", labelsize=8)
        ax.set_aspect("equal")
    axes[0].set_ylabel("z (m)")
    figure.colorbar(mesh, ax=axes, shrink=0.6, label=colour_label)
    figure.suptitle(title, fontsize=10)
    _save(figure, path)


def residual_map_figure(x: np.ndarray, z: np.ndarray, maps: dict[str, np.ndarray], region: np.ndarray,
                        figures: dict, title: str, path: Path) -> None:
    """``pipeline check --residual --plot``: |residual| of each equation over the RMS
    of its largest term in the developed region (log scale, 1e-4 to 1), the developed
    region (``region``, a mask) outlined, its RMS figures in each panel's title; with
    ``figures["bands"]``, a last panel of each equation's figure per z-band."""
    def outline(ax):
        ax.contour(x, z, region.astype(float), levels=[0.5], colors="c", linestyles="--", linewidths=0.8)

    titles = {equation: f"{equation}\ndeveloped {figures['developed'][equation]:.3g}, "
                        f"whole {figures['whole'][equation]:.3g}" for equation in maps}
    bands = figures.get("bands")
    _log_maps(x, z, maps, titles, outline, "|residual| / RMS of the largest term (developed)", title, path,
              extra_panel=None if not bands else lambda ax: _band_panel(ax, bands, list(maps), figures))


def _band_panel(ax, bands: list[dict], equations: list[str], figures: dict) -> None:
    """Each equation's band figure (:func:`pinn.consistency.band_residuals`) against z,
    a step over each band, log scale; the developed region's start dashed."""
    edges = [band["z_from"] for band in bands] + [bands[-1]["z_to"]]
    for equation in equations:
        values = [max(band[equation], 1e-12) for band in bands]
        ax.stairs(values, edges, orientation="horizontal", label=equation, baseline=None, lw=1.4)
    ax.axhline(figures["developed_from_z"], color="c", ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("band RMS residual /\nRMS of its largest term")
    ax.set_title("per z-band", fontsize=9)
    ax.grid(which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")


def seed_spread_figure(x: np.ndarray, z: np.ndarray, maps: dict[str, np.ndarray], figures: dict[str, float],
                       probes: xr.Dataset, seeds: int, title: str, path: Path) -> None:
    """Where the seeds' reconstructions part (:func:`pipeline.score.seed_disagreement`):
    per cell, the standard deviation over the seeds over the RMS of their mean (log
    scale, 1e-4 to 1), the probes drawn, each field's RMS figure in its panel's title.
    Read from the reconstructions alone; agreement is no proof of being right."""
    titles = {name: f"{name}\nRMS {figures[name]:.3g}" for name in maps}
    _log_maps(x, z, maps, titles, lambda ax: _draw_probes(ax, probes),
              f"standard deviation over {seeds} seeds / RMS of their mean", title, path)


def _encoded_children(group, named: bool) -> dict:
    """The children of a group written by ``pipeline.train_stage``, by key: members named
    by their keys (model.h5 v2, ``named``) or ``k0, k1, ...`` (v1), the keys in ``__keys__``."""
    import json

    names = json.loads(group.attrs.get("__keys__", "[]"))
    children = {}
    for index, (_, key) in enumerate(names):
        slot = io.hdf5_member_name(key) if named else f"k{index}"
        if slot in group:
            children[str(key)] = group[slot]
    return children


def read_history(model_path: Path) -> dict[str, np.ndarray]:
    """The training history in ``model.h5`` as flat 1-D arrays: ``iteration``,
    ``wall_s``, ``w_data``, the loss terms (``loss*``) per logged step, and the
    full-field ``l2_<q>`` with their own ``monitor_wall_s``. Reads the training
    stage's checkpoint layout (``state/history/log`` and ``state/history/monitor``)
    and a plain ``history`` group of 1-D datasets; ``{}`` when neither is there."""
    model_path = Path(model_path)
    if not model_path.is_file():
        return {}
    import h5py

    def arrays(group) -> dict[str, np.ndarray]:
        return {name: np.asarray(item[()]) for name, item in group.items()
                if isinstance(item, h5py.Dataset) and item.ndim == 1}

    try:
        with h5py.File(model_path, "r") as handle:
            if "state" in handle:
                named = handle.attrs.get("format") != io.MODEL_H5_FORMAT_V1

                def children(group):
                    return _encoded_children(group, named)

                state = children(handle["state"])
                history = children(state["history"]) if "history" in state else {}
                log = {k: np.asarray(v[()]) for k, v in children(history["log"]).items()
                       if isinstance(v, h5py.Dataset)} if "log" in history else {}
                monitor = {k: np.asarray(v[()]) for k, v in children(history["monitor"]).items()
                           if isinstance(v, h5py.Dataset)} if "monitor" in history else {}
                if "step" not in log:
                    return {}
                flat = {"iteration": log.pop("step"), **log}
                if "wall_s" in monitor:
                    flat["monitor_wall_s"] = monitor.pop("wall_s")
                    if "step" in monitor:
                        flat["monitor_step"] = monitor.pop("step")
                    flat.update({k: v for k, v in monitor.items() if k.startswith("l2_")})
                return flat
            group = handle.get("history")
            return {} if group is None else arrays(group)
    except (OSError, KeyError, ValueError):
        return {}


def _history_key(history: dict, *candidates: str) -> str | None:
    for name in candidates:
        if name in history:
            return name
    return None


def history_figure(model_path: Path, title: str, path: Path) -> str:
    """Loss terms and w_data against iteration, and full-field L2 against wall time.
    Returns a note: "ok", or why the history could not be drawn (a figure that says so
    is written instead, so the report never points at a missing file)."""
    history = read_history(model_path)
    step = _history_key(history, "iteration", "iterations", "step", "epoch")
    if not history or step is None:
        why = (f"{model_path.name}: no training history (group 'history' with an 'iteration' "
               f"dataset) was found")
        figure, ax = plt.subplots(figsize=(6, 2))
        ax.text(0.5, 0.5, why, ha="center", va="center", wrap=True)
        ax.set_axis_off()
        _save(figure, path)
        return why
    iterations = history[step]
    wall = history.get(_history_key(history, "wall_s", "wall_time", "time_s") or "", None)
    losses = [n for n in history if n.startswith("loss") or n.startswith("L_")]
    weights = [n for n in ("w_data", "w_phy") if n in history]
    errors = [n for n in history if n.lower().startswith("l2")]
    figure, axes = plt.subplots(1, 3, figsize=(15, 3.8), constrained_layout=True)
    for name in losses:
        values = history[name]
        if values.shape == iterations.shape and np.any(values > 0):
            style = {"lw": 0.8, "ls": "--"} if name.startswith("loss_data_") else {"lw": 1.2}
            if name == "loss":
                style = {"lw": 1.8, "color": "black"}
            axes[0].plot(iterations, np.where(values > 0, values, np.nan), label=name, **style)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("iteration")
    axes[0].set_title("loss terms")
    axes[0].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    for name in weights:
        axes[1].plot(iterations, history[name], label=name)
    axes[1].set_xlabel("iteration")
    axes[1].set_ylim(0.0, 1.05)  # a data warm-up sits at w_data = 1
    axes[1].set_title("global weights")
    axes[1].legend(fontsize=8)
    for name in errors:
        values = history[name]
        abscissa = history.get("monitor_wall_s", wall)
        if abscissa is None or abscissa.shape != values.shape:
            continue
        axes[2].plot(abscissa, values, marker=".", lw=1.0, label=name.removeprefix("l2_"))
    axes[2].set_yscale("log")
    axes[2].set_xlabel("wall time (s)")
    axes[2].set_title(r"full-field $L_2$ relative error")
    if errors:
        axes[2].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    figure.suptitle(f"Training history: {title}", fontsize=10)
    _save(figure, path)
    return "ok"


def make_figures(*, reference: xr.Dataset, reconstruction: xr.Dataset, probes: xr.Dataset, scores: dict,
                 model_path: Path, out_dir: Path, material: Material, title: str,
                 seed_maps: dict[str, np.ndarray] | None = None) -> list[str]:
    """Every figure of one run into ``out_dir``; returns the file names written.
    ``seed_maps``: a seed-0 run's per-cell disagreement with the seeds beside it
    (:func:`pipeline.score.seed_disagreement`), drawn as ``seed_spread.png``."""
    out_dir = Path(out_dir)
    names = []
    for name in CONTOURED:
        contour_figure(name, reference, reconstruction, probes, title, out_dir / f"contours_{name}.png")
        names.append(f"contours_{name}.png")
    profiles_figure(reference, reconstruction, material, title, out_dir / "profiles.png")
    l2_figures(scores, title, out_dir / "l2_full_field.png", out_dir / "l2_heights.png")
    history_figure(model_path, title, out_dir / "training_history.png")
    names += ["profiles.png", "l2_full_field.png", "l2_heights.png", "training_history.png"]
    if seed_maps:
        seeds = scores["seeds"]
        count = len(seeds["seeds"])
        seed_spread_figure(reconstruction[io.X].values, reconstruction[io.Z].values, seed_maps,
                           seeds["disagreement"], probes, count,
                           f"{title}: where {count} seeds' reconstructions part", out_dir / "seed_spread.png")
        names.append("seed_spread.png")
    return names
