"""``pipeline run train``: train the PINN from probes, write model.h5 and reconstruction.nc.

Inputs: the scene (material, effects, geometry), the reference field file (its grid
gives the collocation points -- every cell centre -- and its fields score the
reconstruction as training goes), and the probes (``probes.nc``: dim ``probe``,
variables ``x``, ``z`` in m and ``u_x``, ``u_z``, ``eps_s``, ``theta_s``). When no probes
file is there yet, the probes are taken straight off the reference (SPEC section 3:
nearest cell-centre rows, no interpolation).

Outputs, in ``results/<scene>/<probes>/``:

* ``model.h5`` (HDF5 via h5py, written atomically every ``checkpoint_every`` steps and
  at the end): weights, optimiser state, RNG state, the loss-term history with weights
  and wall time, the full-field L2 of the nine SPEC section 5 quantities against the
  reference about every ``monitor_seconds`` of wall time, and the settings hash. The
  file holds only arrays, numbers and JSON text; loading it never unpickles anything.
* ``reconstruction.nc``: the four fields and the derived fields (through the shared
  closures) on the reference grid, SPEC section 6, with provenance attributes.

A stage is up to date (:func:`is_up_to_date`) when both files exist and the
reconstruction's ``settings_sha256`` matches the hash of the scene, the reference and
probe file contents, the budget (with its preset), the seed and the device.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import h5py
import numpy as np
import torch
import xarray as xr

from cfd.errors import BadInput
from cfd.scene import Scene, load_scene
from pinn.network import HIDDEN_LAYERS, HIDDEN_WIDTH, GranularPINN
from pinn.losses import TrainingProblem, probe_heights
from pinn.recipes import BUDGETS, ENGINES, PRESETS, Budget, engine_budget
from pinn.training import build_model, predict, recorded_network_options, train
from pipeline import io
from pipeline.score import l2_relative_error

MODEL_FILE = "model.h5"
RECONSTRUCTION_FILE = "reconstruction.nc"
PROBE_VARIABLES = ("u_x", "u_z", "eps_s", "theta_s")
#: Bumped when a change in the code makes old outputs stale.
STAGE_VERSION = "train-1"
CHECKPOINT_FORMAT = "granular-pinn model.h5 v2"
#: The format before members were named by their keys; still read.
CHECKPOINT_FORMAT_V1 = io.MODEL_H5_FORMAT_V1


# -- inputs -------------------------------------------------------------------------------
def resolve_budget(budget: str | Budget) -> Budget:
    if isinstance(budget, Budget):
        return budget
    if budget not in BUDGETS and "@" in budget:
        # <budget>@<engine>: a budget with another residual engine (pinn.training.ENGINES)
        name, engine = budget.split("@", 1)
        if name in BUDGETS and engine in ENGINES:
            return BUDGETS[engine_budget(name, engine)]
        raise BadInput(f"--budget {budget}: expected <budget>@<engine> with a budget of "
                       f"{', '.join(BUDGETS)} and an engine of {', '.join(ENGINES)}")
    if budget not in BUDGETS:
        raise BadInput(f"--budget: unknown budget {budget!r} (known: {', '.join(BUDGETS)}, each also "
                       f"as <budget>@<engine> with an engine of {', '.join(ENGINES)})")
    return BUDGETS[budget]


def resolve_device(device: str) -> torch.device:
    if device == "cuda":
        if not torch.cuda.is_available():
            raise BadInput(f"--device cuda: torch {torch.__version__} sees no CUDA device "
                           f"(built with CUDA: {torch.version.cuda or 'no'}); use --device cpu")
        return torch.device("cuda")
    if device != "cpu":
        raise BadInput(f"--device: expected cpu or cuda, got {device!r}")
    return torch.device("cpu")


#: Retired: the budgets' wall-time guard made a result depend on the machine's speed.
#: A time cap is now ``--max-minutes`` alone; this variable, when set, is its alias.
WALL_GUARD_VARIABLE = "GRANULAR_PINN_WALL_GUARD_S"


def time_cap_minutes(max_minutes: float | None) -> float | None:
    """The user's time cap on a training in minutes: ``max_minutes`` (``--max-minutes``),
    else ``$GRANULAR_PINN_WALL_GUARD_S`` in seconds ("none" or unset: no cap). A bad
    value is named in a BadInput."""
    if max_minutes is not None:
        if not (np.isfinite(max_minutes) and max_minutes > 0.0):
            raise BadInput(f"--max-minutes {max_minutes}: expected a positive number of minutes")
        return float(max_minutes)
    text = os.environ.get(WALL_GUARD_VARIABLE, "").strip()
    if not text or text.lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (np.isfinite(value) and value > 0.0):
        raise BadInput(f"${WALL_GUARD_VARIABLE}={text!r}: expected a positive number of seconds (an alias of "
                       f"--max-minutes), or 'none'")
    return value / 60.0


def pick_threads(threads: int | None = None) -> int:
    """Torch threads for training: ``threads``, else $GRANULAR_PINN_THREADS, else every
    core when no other process is running on the machine, and one when others are.

    Two threads are faster alone and slower beside one busy process, since OpenMP
    threads that share a core spin-wait on each other (docs/cost.md#threads). Others
    are counted from the instantaneous number of running tasks (/proc/loadavg, less
    this process; the median of five looks 0.1 s apart), not from the 1-minute load
    average, which still counts this process's own CFD stage after ``run all`` has
    finished it.
    Where /proc is absent, the load average (>= 1: busy) decides.
    """
    if threads is None:
        threads = int(os.environ.get("GRANULAR_PINN_THREADS", "0")) or None
    if threads is None:
        cores = os.cpu_count() or 1
        others = other_running_tasks()
        if others is None:
            busy = os.getloadavg()[0] >= 1.0
        else:
            busy = others >= max(cores - 1, 1)
        threads = 1 if busy else cores
    return max(1, int(threads))


def other_running_tasks(looks: int = 5, pause: float = 0.1) -> int | None:
    """Runnable tasks on the machine other than this one (median of ``looks``), from
    the fourth field of /proc/loadavg ("running/total"); None without /proc."""
    import statistics
    import time

    counts = []
    for look in range(looks):
        try:
            running = int(Path("/proc/loadavg").read_text().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return None
        counts.append(max(running - 1, 0))
        if look < looks - 1:
            time.sleep(pause)
    return int(statistics.median(counts))


def _probes_from_reference(reference: xr.Dataset, strategy: str, seed: int) -> xr.Dataset:
    """Probes taken off the reference: the sampler's ``sample_probes`` when it exists,
    else the fixed-height sets here (nearest cell-centre row per height, every x)."""
    from pipeline import sample

    if hasattr(sample, "sample_probes"):
        return sample.sample_probes(reference, strategy, seed=seed)
    if strategy not in sample.HEIGHTS:
        raise BadInput(f"--probes {strategy}: no probes file and no sampler for this strategy yet; "
                       f"run `pipeline run sample --probes {strategy}` first")
    z = reference[io.Z].values
    rows = sorted({int(np.argmin(np.abs(z - height))) for height in sample.HEIGHTS[strategy]})
    picked = reference.isel({io.Z: rows})
    xx, zz = np.meshgrid(picked[io.X].values, picked[io.Z].values)
    data = {name: (io.PROBE, picked[name].values.ravel()) for name in PROBE_VARIABLES}
    data["x"] = (io.PROBE, xx.ravel())
    data["z"] = (io.PROBE, zz.ravel())
    return xr.Dataset(data, attrs={"strategy": strategy})


def _read_probes(path: Path) -> xr.Dataset:
    from pipeline import sample

    if hasattr(sample, "read_probes"):
        return sample.read_probes(path)
    probes = io.open_dataset(path)
    for name in ("x", "z", *PROBE_VARIABLES):
        if name not in probes:
            raise BadInput(f"{path}: variable '{name}' is missing from the probes file")
    return probes


def _probe_arrays(probes: xr.Dataset, origin: str) -> tuple[np.ndarray, np.ndarray]:
    points = np.stack([probes["x"].values, probes["z"].values], axis=1).astype(np.float64)
    values = np.stack([probes[name].values for name in PROBE_VARIABLES], axis=1).astype(np.float64)
    if points.shape[0] == 0:
        raise BadInput(f"{origin}: no probe points")
    if not np.all(np.isfinite(values)) or not np.all(np.isfinite(points)):
        raise BadInput(f"{origin}: probe data has NaN or inf values")
    if values[:, 3].min() <= 0.0:
        raise BadInput(f"{origin}: variable 'theta_s' must be positive at every probe "
                       f"(the data weight is u0^2 / theta_s); min {values[:, 3].min():.3g}")
    return points, values


def probe_noise(probes: xr.Dataset, origin: str) -> float:
    """The relative noise the probes state (attribute ``noise``, as ``pipeline run sample
    --noise`` writes it: m = t (1 + R xi)); 0 when they state none."""
    value = probes.attrs.get("noise", 0.0)
    try:
        noise = float(value)
    except (TypeError, ValueError):
        raise BadInput(f"{origin}: attribute 'noise' = {value!r} is not a number (the probes' relative "
                       f"noise R, m = t (1 + R xi))") from None
    if not np.isfinite(noise) or noise < 0.0:
        raise BadInput(f"{origin}: attribute 'noise' = {value!r}: the probes' relative noise must be "
                       f"finite and >= 0")
    return noise


def _probe_label(probes_path: Path | None, default: str) -> str:
    """The probe set's name: the probes file's ``strategy`` attribute when there is one."""
    if probes_path is not None and Path(probes_path).is_file():
        try:
            return str(io.open_dataset(probes_path).attrs.get("strategy", default))
        except BadInput:
            return default
    return default


def collocation_points(reference: xr.Dataset) -> np.ndarray:
    """Every cell centre of the reference grid, row-major: point ``j * nx + i`` is (x_i, z_j)."""
    xx, zz = np.meshgrid(reference[io.X].values, reference[io.Z].values)
    return np.stack([xx.ravel(), zz.ravel()], axis=1)


def reference_scored_fields(reference: xr.Dataset, scene: Scene) -> dict[str, np.ndarray]:
    """The nine scored quantities of the reference; derived fields from the file when it
    has them, else through the shared closures."""
    fields = {name: reference[name].values.astype(np.float64) for name in io.PRIMARY}
    derived = io.add_derived(fields, scene.material)
    return {name: (reference[name].values.astype(np.float64) if name in reference else derived[name])
            for name in io.SCORED}


def full_field_errors(model: GranularPINN, points: torch.Tensor, shape: tuple[int, int],
                      truth: dict[str, np.ndarray], scene: Scene) -> dict[str, float]:
    """Full-field L2 relative error (SPEC section 5) of the nine quantities."""
    predicted = reconstructed_fields(model, points, shape, scene)
    return {f"l2_{name}": l2_relative_error(predicted[name], truth[name]) for name in io.SCORED}


def reconstructed_fields(model: GranularPINN, points: torch.Tensor, shape: tuple[int, int],
                         scene: Scene) -> dict[str, np.ndarray]:
    values = predict(model, points)
    primary = {name: values[name].reshape(shape) for name in io.PRIMARY}
    return io.add_derived(primary, scene.material)


# -- settings and up-to-date --------------------------------------------------------------
#: Largest relative departure from mirror symmetry about x = 0 (u_x odd, the others
#: even) of a reference for which a mirror-symmetric network is used: the project's
#: own references are symmetric to 3e-14; a solver's tolerance is far above that.
MIRROR_TOLERANCE = 1e-3


def mirror_asymmetry(scene: Scene, reference) -> tuple[float, str]:
    """How far the case is from mirror symmetry about x = 0, and why: inf when the
    scene itself is asymmetric (gravity or an inlet velocity across the channel) or the
    grid is not symmetric, else the largest relative L2 difference between a field
    and its mirror image (u_x against -u_x(-x), measured on the scale of u_z)."""
    if scene.effects.gravity[0] != 0.0 or scene.inlet.u_x != 0.0:
        return float("inf"), "the scene has gravity or an inflow across the channel"
    x = reference[io.X].values
    if not np.allclose(x, -x[::-1], rtol=0.0, atol=1e-9 * max(float(np.abs(x).max()), 1e-30)):
        return float("inf"), "the grid is not symmetric about x = 0"
    worst, name_of = 0.0, ""
    scale_u = float(np.sqrt(np.mean(reference["u_z"].values ** 2)))
    for name, parity in (("u_x", -1.0), ("u_z", 1.0), ("eps_s", 1.0), ("theta_s", 1.0)):
        values = reference[name].values
        scale = scale_u if name == "u_x" else float(np.sqrt(np.mean(values ** 2)))
        departure = float(np.sqrt(np.mean((values - parity * values[:, ::-1]) ** 2))) / max(scale, 1e-30)
        if departure > worst:
            worst, name_of = departure, name
    return worst, f"{name_of} departs from mirror symmetry by {worst:.2g}"


def training_settings(scene: Scene, reference_path: Path, probes_path: Path | None, budget: Budget,
                      device: str, seed: int, probes: str, max_minutes: float | None = None) -> dict:
    """Everything the result depends on; its hash is the stage's cache key. A preset
    with ``mirror`` keeps it only where the scene and the reference are symmetric
    (:func:`mirror_asymmetry` within :data:`MIRROR_TOLERANCE`); the recorded preset says
    what was used, and ``mirror_note`` why it was switched off. The budget is the one it
    is for these probes (:meth:`Budget.for_probes`: noisy probes may have their own preset).
    A time cap (``max_minutes``) is recorded only when set, so uncapped keys stay as they were."""
    has_probes_file = probes_path is not None and Path(probes_path).is_file()
    probes = _probe_label(probes_path, probes)
    chosen = budget_for(budget, probes_path, probes).settings()
    if chosen["preset"].get("mirror"):
        asymmetry, why = mirror_asymmetry(scene, io.read_field(Path(reference_path)))
        if asymmetry > MIRROR_TOLERANCE:
            chosen["preset"]["mirror"] = False
            chosen["mirror_note"] = f"mirror symmetry off: {why} (tolerance {MIRROR_TOLERANCE:g})"
    return {
        "stage": STAGE_VERSION,
        "scene_sha256": scene.content_hash,
        "reference_sha256": io.file_sha256(Path(reference_path)),
        "probes": probes,
        "probes_sha256": io.file_sha256(Path(probes_path)) if has_probes_file else f"from reference: {probes}",
        "network": {"hidden_layers": HIDDEN_LAYERS, "hidden_width": HIDDEN_WIDTH},
        **chosen,
        "device": device,
        "seed": seed,
        **({"max_minutes": float(max_minutes)} if max_minutes is not None else {}),
    }


def layout_heights(probes: xr.Dataset) -> int:
    """How many distinct heights the probes' layout has: the ``layout_heights`` attribute
    where a subset states its whole layout's (:mod:`pipeline.validation`'s fit probes),
    else the count of their distinct z."""
    if "layout_heights" in probes.attrs:
        return int(probes.attrs["layout_heights"])
    return probe_heights(probes[io.Z].values)


def budget_for(budget: Budget, probes_path: Path | None, strategy: str | None = None) -> Budget:
    """``budget`` as it trains the probes of ``probes_path`` (:meth:`Budget.for_probes` of
    the noise they state and of their layout's heights); probes taken off the reference
    (no file) have no noise, and the heights of ``strategy`` where it is a heights set."""
    from pipeline import sample

    if probes_path is None or not Path(probes_path).is_file():
        heights = sample.HEIGHTS.get(strategy)
        return budget.for_probes(0.0, None if heights is None else len(set(heights)))
    probes = _read_probes(Path(probes_path))
    return budget.for_probes(probe_noise(probes, str(probes_path)), layout_heights(probes))


def is_up_to_date(scene: Scene | str, reference_path: Path, probes_path: Path | None, out_dir: Path,
                  budget: str | Budget = "default", device: str = "cpu", *, seed: int = 0,
                  probes: str = "heights8", max_minutes: float | None = None) -> bool:
    """True when model.h5 and reconstruction.nc exist in ``out_dir`` and were made from
    the same scene, reference, probes, budget, device and seed."""
    scene = load_scene(scene) if isinstance(scene, str) else scene
    out_dir = Path(out_dir)
    reconstruction = out_dir / RECONSTRUCTION_FILE
    if not (reconstruction.is_file() and (out_dir / MODEL_FILE).is_file() and Path(reference_path).is_file()):
        return False
    try:
        recorded = io.open_dataset(reconstruction).attrs.get("settings_sha256")
    except BadInput:
        return False
    wanted = io.settings_sha256(training_settings(scene, Path(reference_path), probes_path,
                                                  resolve_budget(budget), device, seed, probes,
                                                  time_cap_minutes(max_minutes)), compact=False)
    return recorded == wanted


# -- model.h5: a pickle-free tree of groups, datasets and JSON attributes -----------------
# Format v2 names every group and dataset by its key (``state/model/layers.0.weight``,
# ``state/history/log/loss_mass``), so ``h5ls -r`` or HDFView shows what is inside; a
# key's type and the order of keys are in the group's ``__keys__`` attribute. Format v1
# (anonymous ``k0``, ``k1``, ... members) is still read.
def _encode(group: h5py.Group, tree: dict) -> None:
    group.attrs["__kind__"] = "dict"
    keys = []
    for key, value in tree.items():
        name = io.hdf5_member_name(key)
        keys.append([type(key).__name__, key])
        if isinstance(value, torch.Tensor):
            array = value.detach().cpu()
            dataset = group.create_dataset(name, data=array.numpy())
            dataset.attrs["__kind__"] = "tensor"
            dataset.attrs["dtype"] = str(array.dtype).removeprefix("torch.")
        elif isinstance(value, np.ndarray):
            dataset = group.create_dataset(name, data=value)
            dataset.attrs["__kind__"] = "ndarray"
        elif isinstance(value, dict):
            _encode(group.create_group(name), value)
        elif isinstance(value, (list, tuple)) and value and all(
                isinstance(item, (int, float)) and not isinstance(item, bool) for item in value):
            integer = all(isinstance(item, int) for item in value)
            dataset = group.create_dataset(name, data=np.asarray(value, dtype=np.int64 if integer else np.float64))
            dataset.attrs["__kind__"] = "tuple" if isinstance(value, tuple) else "list"
        elif isinstance(value, (list, tuple)) and any(isinstance(item, (dict, torch.Tensor)) for item in value):
            sub = group.create_group(name)
            _encode(sub, {index: item for index, item in enumerate(value)})
            sub.attrs["__kind__"] = "tuple" if isinstance(value, tuple) else "list"
        else:
            group.attrs[name] = json.dumps(_jsonable(value))
    group.attrs["__keys__"] = json.dumps(keys)


def _jsonable(value):
    if isinstance(value, tuple):
        return {"__tuple__": [_jsonable(item) for item in value]}
    if isinstance(value, list):
        return [_jsonable(item) for item in value]
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    return value


def _unjson(value):
    if isinstance(value, dict) and set(value) == {"__tuple__"}:
        return tuple(_unjson(item) for item in value["__tuple__"])
    if isinstance(value, list):
        return [_unjson(item) for item in value]
    return value


def _decode(group: h5py.Group, named: bool = True):
    """The tree of :func:`_encode`; ``named``: format v2 member names, else v1's ``k<i>``."""
    keys = json.loads(group.attrs["__keys__"])
    tree = {}
    for index, (key_type, key) in enumerate(keys):
        name = io.hdf5_member_name(key) if named else f"k{index}"
        key = int(key) if key_type == "int" else key
        if name in group:
            item = group[name]
            kind = item.attrs["__kind__"]
            if isinstance(item, h5py.Group):
                value = _decode(item, named)
            elif kind == "tensor":
                value = torch.from_numpy(np.array(item[()])).to(getattr(torch, item.attrs["dtype"]))
            elif kind == "ndarray":
                value = np.array(item[()])
            else:
                value = item[()].tolist()
                value = tuple(value) if kind == "tuple" else value
        else:
            value = _unjson(json.loads(group.attrs[name]))
        tree[key] = value
    kind = group.attrs["__kind__"]
    if kind in ("list", "tuple"):
        items = [tree[index] for index in range(len(tree))]
        return tuple(items) if kind == "tuple" else items
    return tree


def write_checkpoint(state: dict, path: Path, settings: dict, complete: bool = False) -> Path:
    """Write a training state to ``path`` atomically (temporary file, then rename)."""
    with io.atomic_output(path) as temporary:
        with h5py.File(temporary, "w") as file:
            file.attrs["format"] = CHECKPOINT_FORMAT
            file.attrs["settings_json"] = json.dumps(settings, sort_keys=True)
            file.attrs["settings_sha256"] = io.settings_sha256(settings, compact=False)
            file.attrs["complete"] = bool(complete)
            file.attrs["written"] = io.now_utc()
            _encode(file.create_group("state"), state)
    return Path(path)


#: What only a run that goes on needs: the L-BFGS finish's memory (50 float64 pairs of
#: the weights' size, 12 MB of a 13 MB model.h5) and its collocation draw.
RESUME_ONLY = ("polish_optimizer", "polish_index")


def finished_state(state: dict) -> dict:
    """The state a finished run keeps: everything but :data:`RESUME_ONLY` (a finished
    run never resumes; a longer budget has other settings and starts again)."""
    return {key: value for key, value in state.items() if key not in RESUME_ONLY}


def read_checkpoint(path: Path) -> tuple[dict, dict]:
    """(state, file attributes) from a model.h5; arrays and JSON only, nothing unpickled."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as file:
            found = file.attrs.get("format")
            if found not in (CHECKPOINT_FORMAT, CHECKPOINT_FORMAT_V1):
                raise BadInput(f"{path}: not a granular-pinn model.h5 (format {found!r}; this version reads "
                               f"{CHECKPOINT_FORMAT!r} and {CHECKPOINT_FORMAT_V1!r})")
            attrs = {key: (value.item() if isinstance(value, np.generic) else value)
                     for key, value in file.attrs.items()}
            state = _decode(file["state"], named=found == CHECKPOINT_FORMAT)
    except OSError as error:
        raise BadInput(f"{path}: not a readable HDF5 file ({error})") from None
    return state, attrs


def load_model(path: Path, scene: Scene) -> GranularPINN:
    """The trained network from a model.h5, with the network options (mirror symmetry)
    its recorded preset chose; a preset recorded without them is the paper's network."""
    state, attrs = read_checkpoint(path)
    preset = json.loads(attrs.get("settings_json") or "{}").get("preset", {})
    model = GranularPINN.for_scene(scene, **recorded_network_options(preset))
    # in the weights' own precision (float64 after a float64 L-BFGS finish), not rounded
    dtype = next(iter(state["model"].values())).dtype
    model.to(dtype).load_state_dict(state["model"])
    return model


# -- the stage ----------------------------------------------------------------------------
def run_train(
    scene: Scene | str,
    reference_path: Path,
    probes_path: Path | None,
    out_dir: Path,
    budget: str | Budget = "default",
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    *,
    seed: int = 0,
    probes: str = "heights8",
    stop_after: int | None = None,
    threads: int | None = None,
    held_out: tuple[np.ndarray, dict[str, np.ndarray]] | None = None,
    max_minutes: float | None = None,
) -> Path:
    """Train and write ``out_dir/model.h5`` and ``out_dir/reconstruction.nc``; returns
    the reconstruction's path. ``probes`` names the probe set (and is the strategy used
    when ``probes_path`` is None or missing); ``stop_after`` interrupts after that many
    steps, leaving a resumable checkpoint; ``threads``: see :func:`pick_threads`;
    ``held_out``: (points (n, 2), {quantity: measured}) of probes kept out of training,
    whose L2 relative error the monitor records beside the full-field one
    (``held_out_<quantity>``; it only reads the network, so training is unchanged);
    ``max_minutes``: the user's time cap (:func:`time_cap_minutes`), part of the key, so a
    capped run is never up to date for the uncapped command."""
    scene = load_scene(scene) if isinstance(scene, str) else scene
    threads = pick_threads(threads)
    torch.set_num_threads(threads)
    budget = resolve_budget(budget)
    torch_device = resolve_device(device)
    reference_path, out_dir = Path(reference_path), Path(out_dir)
    reference = io.read_field(reference_path)

    if probes_path is not None and Path(probes_path).is_file():
        probe_data = _read_probes(Path(probes_path))
        probes_origin = str(probes_path)
        probes = str(probe_data.attrs.get("strategy", probes))
    else:
        probe_data = _probes_from_reference(reference, probes, seed)
        probes_origin = f"{reference_path} ({probes}, taken off the reference)"
    probe_points, probe_values = _probe_arrays(probe_data, probes_origin)
    noise = probe_noise(probe_data, probes_origin)
    budget = budget_for(budget, probes_path, probes)

    cap = time_cap_minutes(max_minutes)
    settings = training_settings(scene, reference_path, probes_path, budget, device, seed, probes, cap)
    # json's default separators: the key every committed run records (io.settings_sha256)
    digest = io.settings_sha256(settings, compact=False)
    model_path = out_dir / MODEL_FILE

    collocation = collocation_points(reference)
    shape = (reference.sizes[io.Z], reference.sizes[io.X])
    problem = TrainingProblem.from_arrays(scene, collocation, probe_points, probe_values, device=torch_device,
                                          probe_noise=noise)
    truth = reference_scored_fields(reference, scene)
    generator = torch.Generator().manual_seed(seed)
    preset = dataclasses.replace(PRESETS[budget.preset], mirror=settings["preset"]["mirror"])
    if "mirror_note" in settings:
        print(f"pipeline: {settings['mirror_note']}", file=sys.stderr)
    model = build_model(scene, preset, generator=generator).to(torch_device)

    state = None
    if resume and model_path.is_file():
        state, attrs = read_checkpoint(model_path)
        if attrs.get("settings_sha256") != digest:
            print(f"pipeline: {model_path} was made with other settings; training from the start",
                  file=sys.stderr)
            state = None
        else:
            state["model"] = {k: v.to(torch_device) for k, v in state["model"].items()}

    def checkpoint(training_state: dict) -> None:
        complete = training_state["step"] >= budget.iterations
        if complete:
            training_state = finished_state(training_state)
        write_checkpoint(training_state, model_path, settings, complete=complete)

    if held_out is not None:
        held_points = torch.as_tensor(held_out[0], dtype=torch.float64, device=torch_device)

    def monitor(network: GranularPINN) -> dict[str, float]:
        numbers = full_field_errors(network, problem.collocation, shape, truth, scene)
        if held_out is not None:
            predicted = predict(network, held_points)
            for name, measured in held_out[1].items():
                # the L2 of SPEC section 5 over the held-out probes (float64 both), undefined
                # where they all measure 0; validation.relative_rms is the same figure
                numbers[f"held_out_{name}"] = (l2_relative_error(predicted[name], measured) if np.any(measured)
                                               else float("nan"))
        return numbers

    result = train(model, problem, budget, seed=seed, state=state, checkpoint=checkpoint,
                   monitor=monitor, progress=progress, stop_after=stop_after,
                   max_wall_s=None if cap is None else 60.0 * cap, label=str(out_dir))

    fields = reconstructed_fields(model, problem.collocation, shape, scene)
    errors = {name: result.state["history"]["monitor"][f"l2_{name}"][-1] for name in io.SCORED}
    dataset = io.field_dataset(
        reference[io.X].values, reference[io.Z].values, fields,
        title=f"PINN reconstruction of scene {scene.name} from {probes} probes",
        source=f"granular-pinn {io.project_version()} pinn ({HIDDEN_LAYERS}x{HIDDEN_WIDTH} tanh MLP, "
               f"forward Taylor-jet residuals)",
        history=f"pipeline run train --budget {budget.name} --probes {probes} "
                f"({result.iterations} of {budget.iterations} iterations)",
        attrs={
            **io.scene_attributes(scene),
            "reference": str(reference_path),
            "reference_sha256": settings["reference_sha256"],
            "probes": probes,
            "probes_source": probes_origin,
            "probe_count": int(probe_points.shape[0]),
            "budget": budget.name,
            "preset": budget.preset,
            "iterations": int(result.iterations),
            "iterations_planned": int(budget.iterations),
            "complete": int(result.iterations >= budget.iterations),
            **({"max_minutes": float(cap)} if cap is not None else {}),
            "wall_s": float(result.wall_s),
            "seed": int(seed),
            "device": device,
            "threads": int(threads),
            "settings_json": json.dumps(settings, sort_keys=True),
            "settings_sha256": digest,
            **{f"full_field_l2_{name}": float(value) for name, value in errors.items()},
        },
    )
    out_path = io.write_atomic(dataset, out_dir / RECONSTRUCTION_FILE)
    return out_path


def main(args) -> int:
    """Adapter for ``pipeline run train`` (args: scene, out, reference, probes, budget,
    device, resume)."""
    scene = load_scene(args.scene)
    out_root = Path(getattr(args, "out", None) or "results")
    reference = args.reference or out_root / "reference" / f"{scene.name}.nc"
    if not Path(reference).is_file():
        raise BadInput(f"{reference}: reference field not found; run `pipeline run cfd --scene {args.scene}` "
                       f"or give --reference")
    probes = getattr(args, "probes", None) or "heights8"
    out_dir = out_root / scene.name / probes
    path = run_train(scene, Path(reference), out_dir / "probes.nc", out_dir, budget=args.budget,
                     device=args.device, resume=bool(getattr(args, "resume", False)),
                     progress=True, seed=int(getattr(args, "seed", 0) or 0), probes=probes)
    attrs = io.open_dataset(path).attrs
    print(f"{path}: {attrs['iterations']} iterations in {attrs['wall_s']:.0f} s; full-field L2 "
          + ", ".join(f"{name} {attrs[f'full_field_l2_{name}']:.2e}" for name in ("u_z", "eps_s", "theta_s")))
    return 0
