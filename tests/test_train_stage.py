"""The train stage: model.h5 round trip, reconstruction.nc, resume, up-to-date checks."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import xarray as xr

from pinn import recipes
from cfd.errors import BadInput
from cfd.scene import load_scene
from pinn.network import GranularPINN
from pinn.recipes import Budget, PRESETS
from pinn.losses import TrainingProblem
from pinn.training import make_optimizer, train
from pipeline import io, train_stage

SCENE = load_scene("pipe_tiny")
BUDGET = Budget("test", "test_fast", iterations=16, checkpoint_every=8, monitor_seconds=0.0, log_every=4)


@pytest.fixture(autouse=True)
def test_preset(monkeypatch):
    """The fast recipe without its data warm-up, so that a few steps exercise the physics."""

    monkeypatch.setitem(recipes.PRESETS, "test_fast",
                        dataclasses.replace(recipes.PRESETS["fast"], data_warmup=0, warmup=5))


def synthetic_reference(path):
    """A smooth pipe-like field on the pipe_tiny grid, in the SPEC section 6 form."""
    x, z = SCENE.x_centres, SCENE.z_centres
    xx, zz = np.meshgrid(x, z)
    s, zeta = xx / 0.06, zz / 0.84
    fields = {
        "u_x": -0.05 * s * (1 - s * s) / (1 + 3 * zeta),
        "u_z": 2.0 * (1 - 0.5 * s * s) * (1 + 0.1 * zeta),
        "eps_s": 0.1 + 0.2 * (1 - s * s) * zeta / (0.2 + zeta),
        "theta_s": 1e-3 * (1 + 4 * s * s) / (1 + 2 * zeta),
    }
    dataset = io.field_dataset(x, z, io.add_derived(fields, SCENE.material), title="synthetic reference",
                               source="tests", history="made by a test", attrs=io.scene_attributes(SCENE))
    return io.write_atomic(dataset, path)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return synthetic_reference(tmp_path_factory.mktemp("reference") / "pipe_tiny.nc")


def small_state():
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(0), hidden_layers=2,
                                   hidden_width=8).double()
    rng = np.random.default_rng(0)
    points = np.stack([rng.uniform(-0.06, 0.06, 50), rng.uniform(0, 0.84, 50)], axis=1)
    values = np.stack([np.zeros(20), np.full(20, 2.0), np.full(20, 0.2), np.full(20, 1e-3)], axis=1)
    problem = TrainingProblem.from_arrays(SCENE, points, points[:20], values, dtype=torch.float64)
    budget = Budget("t", "test_fast", iterations=6, checkpoint_every=3, monitor_seconds=0.0, log_every=2)
    result = train(model, problem, budget, progress=False, monitor=lambda m: {"l2_u_z": 0.25})
    return copy.deepcopy(result.state)


def test_checkpoint_round_trip_without_pickle(tmp_path):
    state = small_state()
    settings = {"stage": "test", "seed": 0}
    path = train_stage.write_checkpoint(state, tmp_path / "model.h5", settings, complete=True)
    loaded, attrs = train_stage.read_checkpoint(path)
    # the training key is sha256 of json.dumps(sort_keys=True) with its default separators,
    # the form every committed run records
    legacy = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()
    assert attrs["complete"] and attrs["settings_sha256"] == legacy == io.settings_sha256(settings, compact=False)
    for key, tensor in state["model"].items():
        assert torch.equal(loaded["model"][key], tensor) and loaded["model"][key].dtype == tensor.dtype
    assert torch.equal(loaded["generator"], state["generator"])
    assert loaded["history"] == state["history"]
    assert {k: loaded[k] for k in ("step", "lr_factor", "seed", "budget")} == \
        {k: state[k] for k in ("step", "lr_factor", "seed", "budget")}
    model = GranularPINN.for_scene(SCENE, hidden_layers=2, hidden_width=8).double()
    model.load_state_dict(loaded["model"])
    optimizer = make_optimizer(model, PRESETS["fast"])
    optimizer.load_state_dict(loaded["optimizer"])
    original, restored = state["optimizer"], optimizer.state_dict()
    assert restored["param_groups"] == original["param_groups"]
    for index, entry in original["state"].items():
        for name, value in entry.items():
            assert torch.equal(restored["state"][index][name], value)
    generator = torch.Generator()
    generator.set_state(loaded["generator"])
    # nothing in the file is an opaque or object blob that would need unpickling
    with h5py.File(path, "r") as file:
        kinds = []
        file.visititems(lambda name, item: kinds.append(item.dtype.kind) if isinstance(item, h5py.Dataset) else None)
    assert set(kinds) <= set("fiub")


def _as_format_v1(path: Path) -> None:
    """Rename every member of a model.h5 to v1's anonymous k0, k1, ... (key order)."""
    def rename(group):
        keys = json.loads(group.attrs["__keys__"])
        for index, (_, key) in enumerate(keys):
            name = io.hdf5_member_name(key)
            if name in group:
                if isinstance(group[name], h5py.Group):
                    rename(group[name])
                group.move(name, f"k{index}")
            elif name in group.attrs:
                group.attrs[f"k{index}"] = group.attrs[name]
                del group.attrs[name]

    with h5py.File(path, "r+") as file:
        rename(file["state"])
        file.attrs["format"] = "granular-pinn model.h5 v1"


def test_model_h5_members_carry_their_names_and_old_files_still_read(tmp_path):
    """h5ls -r shows state/model/layers.0.weight and state/history/log/loss_mass; a file
    of the anonymous v1 layout reads back to the same state and history."""
    from pipeline.figures import read_history

    state = small_state()
    path = train_stage.write_checkpoint(state, tmp_path / "model.h5", {"stage": "test"})
    with h5py.File(path, "r") as file:
        names = []
        file.visit(names.append)
    assert {"state/model/layers.0.weight", "state/history/log/loss_mass", "state/optimizer/state/0/exp_avg"} \
        <= set(names)
    history = read_history(path)
    old = tmp_path / "old.h5"
    old.write_bytes(path.read_bytes())
    _as_format_v1(old)
    with h5py.File(old, "r") as file:
        assert "state/k0" in file and "state/model" not in file
    loaded, _ = train_stage.read_checkpoint(old)
    assert all(torch.equal(loaded["model"][key], value) for key, value in state["model"].items())
    assert loaded["history"] == state["history"]
    old_history = read_history(old)
    assert set(old_history) == set(history) and all(np.array_equal(old_history[k], history[k]) for k in history)
    with h5py.File(old, "r+") as file:
        file.attrs["format"] = "granular-pinn model.h5 v9"
    with pytest.raises(BadInput, match="format 'granular-pinn model.h5 v9'; this version reads"):
        train_stage.read_checkpoint(old)


def test_unreadable_checkpoint_is_bad_input(tmp_path):
    path = tmp_path / "model.h5"
    path.write_bytes(b"not hdf5")
    with pytest.raises(BadInput):
        train_stage.read_checkpoint(path)


def test_run_train_writes_the_reconstruction_and_the_history(reference, tmp_path):
    out = tmp_path / "run"
    path = train_stage.run_train(SCENE, reference, None, out, budget=BUDGET, progress=False, threads=1)
    assert path == out / "reconstruction.nc"
    reconstruction = io.read_field(path)
    for name in io.VARIABLES:
        assert name in reconstruction
    attrs = reconstruction.attrs
    assert attrs["probes"] == "heights8" and attrs["preset"] == "test_fast" and attrs["iterations"] == 16
    assert attrs["seed"] == 0 and attrs["wall_s"] > 0 and attrs["complete"] == 1
    state, file_attrs = train_stage.read_checkpoint(out / "model.h5")
    assert file_attrs["complete"]
    monitor = state["history"]["monitor"]
    for name in io.SCORED:
        assert len(monitor[f"l2_{name}"]) == len(monitor["wall_s"]) >= 2
    assert np.allclose(reconstruction["mu_s"].values, io.add_derived(
        {k: reconstruction[k].values for k in io.PRIMARY}, SCENE.material)["mu_s"])
    assert train_stage.is_up_to_date(SCENE, reference, None, out, budget=BUDGET)
    other = Budget("test", "test_fast", iterations=17, checkpoint_every=8, monitor_seconds=0.0, log_every=4)
    assert not train_stage.is_up_to_date(SCENE, reference, None, out, budget=other)
    assert not train_stage.is_up_to_date(SCENE, reference, None, out, budget=BUDGET, seed=1)


def test_stage_resume_equals_uninterrupted(reference, tmp_path):
    straight = train_stage.run_train(SCENE, reference, None, tmp_path / "a", budget=BUDGET, progress=False, threads=1)
    train_stage.run_train(SCENE, reference, None, tmp_path / "b", budget=BUDGET, progress=False, stop_after=8, threads=1)
    state, attrs = train_stage.read_checkpoint(tmp_path / "b" / "model.h5")
    assert state["step"] == 8 and not attrs["complete"]
    resumed = train_stage.run_train(SCENE, reference, None, tmp_path / "b", budget=BUDGET, progress=False,
                                    resume=True, threads=1)
    a, b = io.read_field(straight), io.read_field(resumed)
    for name in io.PRIMARY:
        assert np.array_equal(a[name].values, b[name].values), name


def test_probes_file_is_used_when_present(reference, tmp_path):
    probes = io.open_dataset(reference).isel(z=[3, 60])
    xx, zz = np.meshgrid(probes["x"].values, probes["z"].values)
    dataset = io.probe_dataset(xx.ravel(), zz.ravel(), {k: probes[k].values.ravel() for k in io.PRIMARY},
                               title="probes", source="tests", history="test", attrs={"strategy": "heights2"})
    probes_path = io.write_atomic(dataset, tmp_path / "probes.nc")
    path = train_stage.run_train(SCENE, reference, probes_path, tmp_path / "run",
                                 budget=Budget("test", "test_fast", iterations=2, monitor_seconds=1e9), progress=False, threads=1)
    attrs = io.open_dataset(path).attrs
    assert attrs["probe_count"] == 40 and attrs["probes"] == "heights2"


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_a_gpu_says_so(reference, tmp_path):
    with pytest.raises(BadInput, match="no CUDA device"):
        train_stage.run_train(SCENE, reference, None, tmp_path, budget=BUDGET, device="cuda", progress=False, threads=1)


def test_checkpoint_round_trip_of_the_lbfgs_polish(tmp_path, monkeypatch):

    monkeypatch.setitem(recipes.PRESETS, "polish", recipes.Preset("polish", 1e-3, batch_size=30,
                                                                    polish_iterations=3))
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(0), hidden_layers=2,
                                   hidden_width=8).double()
    rng = np.random.default_rng(1)
    points = np.stack([rng.uniform(-0.06, 0.06, 50), rng.uniform(0, 0.84, 50)], axis=1)
    values = np.stack([np.zeros(20), np.full(20, 2.0), np.full(20, 0.2), np.full(20, 1e-3)], axis=1)
    problem = TrainingProblem.from_arrays(SCENE, points, points[:20], values, dtype=torch.float64)
    budget = Budget("t", "polish", iterations=6, monitor_seconds=1e9)
    state = copy.deepcopy(train(model, problem, budget, progress=False).state)
    path = train_stage.write_checkpoint(state, tmp_path / "model.h5", {"stage": "test"})
    loaded, _ = train_stage.read_checkpoint(path)
    assert torch.equal(loaded["polish_index"], state["polish_index"])
    original = state["polish_optimizer"]["state"][0]
    restored = loaded["polish_optimizer"]["state"][0]
    assert set(restored) == set(original)
    for a, b in zip(original["old_dirs"], restored["old_dirs"]):
        assert torch.equal(a, b)
    polisher = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=1, history_size=50,
                                 line_search_fn="strong_wolfe")
    polisher.load_state_dict(loaded["polish_optimizer"])


def test_threads_follow_the_other_running_processes(monkeypatch):
    """Every core on an otherwise idle machine, one thread beside a busy process, an
    explicit count or $GRANULAR_PINN_THREADS first; the 1-minute load average (which
    counts this process's own finished CFD stage) decides only without /proc."""
    from pipeline import train_stage

    monkeypatch.delenv("GRANULAR_PINN_THREADS", raising=False)
    monkeypatch.setattr(train_stage.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(train_stage.os, "getloadavg", lambda: (1.9, 1.9, 1.9))
    monkeypatch.setattr(train_stage, "other_running_tasks", lambda: 0)
    assert train_stage.pick_threads() == 2
    monkeypatch.setattr(train_stage, "other_running_tasks", lambda: 1)
    assert train_stage.pick_threads() == 1
    monkeypatch.setattr(train_stage, "other_running_tasks", lambda: None)
    assert train_stage.pick_threads() == 1
    assert train_stage.pick_threads(3) == 3
    monkeypatch.setenv("GRANULAR_PINN_THREADS", "2")
    assert train_stage.pick_threads() == 2


def test_other_running_tasks_reads_proc_loadavg(monkeypatch, tmp_path):
    from pipeline import train_stage

    fake = tmp_path / "loadavg"
    fake.write_text("1.50 1.20 0.90 3/412 12345\n")
    real_path = train_stage.Path
    monkeypatch.setattr(train_stage, "Path", lambda p: fake if p == "/proc/loadavg" else real_path(p))
    assert train_stage.other_running_tasks(looks=3, pause=0.0) == 2


def test_the_mirror_is_kept_only_for_a_symmetric_case(tmp_path):
    """A mirror-symmetric preset's network is used on the symmetric pipe reference;
    an external field that departs from symmetry, or a scene with gravity across the
    channel, gets the plain network, and the settings say why."""
    from pathlib import Path

    from pipeline.train_stage import MIRROR_TOLERANCE, mirror_asymmetry, training_settings

    reference_path = Path(__file__).resolve().parents[1] / "results" / "reference" / "pipe.nc"
    if not reference_path.is_file():
        pytest.skip("results/reference/pipe.nc not built")
    scene = load_scene("pipe")
    budget = dataclasses.replace(recipes.BUDGETS["default"], name="mirrored", preset="fast+mirror")
    assert recipes.PRESETS[budget.preset].mirror
    reference = io.read_field(reference_path)
    # symmetric to the linear solves' tolerance (pipe.toml's linear_tolerance), far inside the mirror's
    assert mirror_asymmetry(scene, reference)[0] < scene.solver.linear_tolerance < MIRROR_TOLERANCE
    kept = training_settings(scene, reference_path, None, budget, "cpu", 0, "heights8")
    assert kept["preset"]["mirror"] and "mirror_note" not in kept

    tilted = reference.copy(deep=True)
    x = tilted["x"].values
    tilted["eps_s"] = tilted["eps_s"] * (1.0 + 0.05 * x[None, :] / x.max())
    path = tmp_path / "tilted.nc"
    io.write_atomic(tilted, path)
    asymmetry, why = mirror_asymmetry(scene, io.read_field(path))
    assert asymmetry > MIRROR_TOLERANCE and "eps_s" in why
    off = training_settings(scene, path, None, budget, "cpu", 0, "heights8")
    assert off["preset"]["mirror"] is False and "eps_s" in off["mirror_note"]

    sideways = dataclasses.replace(scene, effects=dataclasses.replace(scene.effects, gravity=(1.0, 0.0)))
    assert mirror_asymmetry(sideways, reference)[0] == float("inf")


def test_a_finished_model_h5_keeps_no_lbfgs_memory_and_loads_in_its_own_precision(tmp_path):
    """A float64 finish leaves float64 weights; load_model gives them back unrounded, and
    the finished file drops the L-BFGS memory only a resumed run would need."""
    network = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(1)).double()
    state = {"model": {key: value + 1e-12 for key, value in network.state_dict().items()},
             "polish_optimizer": {"state": {}, "param_groups": []}, "polish_index": torch.arange(4)}
    finished = train_stage.finished_state(state)
    assert not set(train_stage.RESUME_ONLY) & set(finished) and finished["model"] is state["model"]
    path = train_stage.write_checkpoint(finished, tmp_path / "model.h5", {"preset": {}}, complete=True)
    model = train_stage.load_model(path, SCENE)
    assert all(torch.equal(value, state["model"][key]) and value.dtype == torch.float64
               for key, value in model.state_dict().items() if key in state["model"])


def test_the_probes_stated_noise_is_read_and_a_bad_one_named():
    probes = xr.Dataset(attrs={"noise": 0.05})
    assert train_stage.probe_noise(probes, "p.nc") == 0.05
    assert train_stage.probe_noise(xr.Dataset(), "p.nc") == 0.0
    for bad in ("loud", -0.1, float("nan")):
        with pytest.raises(BadInput, match=r"p.nc: attribute 'noise'"):
            train_stage.probe_noise(xr.Dataset(attrs={"noise": bad}), "p.nc")


def test_the_time_cap_is_the_users_and_the_old_variable_is_its_alias_and_a_bad_one_is_named(monkeypatch):
    monkeypatch.delenv(train_stage.WALL_GUARD_VARIABLE, raising=False)
    assert train_stage.time_cap_minutes(None) is None   # a budget alone is its steps
    assert train_stage.time_cap_minutes(12.5) == 12.5
    for text, cap in (("2400", 40.0), (" 1.5e3 ", 25.0), ("none", None), ("None", None)):
        monkeypatch.setenv(train_stage.WALL_GUARD_VARIABLE, text)
        assert train_stage.time_cap_minutes(None) == cap
    assert train_stage.time_cap_minutes(3.0) == 3.0   # --max-minutes wins over the alias
    for text in ("abc", "0", "-60", "inf", "nan"):
        monkeypatch.setenv(train_stage.WALL_GUARD_VARIABLE, text)
        with pytest.raises(BadInput, match=rf"\$GRANULAR_PINN_WALL_GUARD_S='{text}': expected a positive number"):
            train_stage.time_cap_minutes(None)
    with pytest.raises(BadInput, match="--max-minutes -1"):
        train_stage.time_cap_minutes(-1.0)


def test_a_time_cap_stops_the_run_records_it_and_changes_its_key(reference, tmp_path, monkeypatch):
    """--max-minutes stops a training (an event, the run short of its steps, the cap in
    the reconstruction's attributes) and is part of its key: a capped run is never up to
    date for the uncapped command."""
    monkeypatch.delenv(train_stage.WALL_GUARD_VARIABLE, raising=False)
    path = train_stage.run_train(SCENE, reference, None, tmp_path / "run", budget=BUDGET, progress=False,
                                 threads=1, max_minutes=1e-9)
    attrs = io.open_dataset(path).attrs
    assert attrs["iterations"] < BUDGET.iterations and attrs["max_minutes"] == 1e-9
    state, _ = train_stage.read_checkpoint(tmp_path / "run" / "model.h5")
    assert state["history"]["events"]["reason"][0].startswith("--max-minutes: stopped at step")
    settings = train_stage.training_settings(SCENE, reference, None, BUDGET, "cpu", 0, "heights8")
    assert attrs["settings_sha256"] == io.settings_sha256({**settings, "max_minutes": 1e-9}, compact=False)
    assert attrs["settings_sha256"] != io.settings_sha256(settings, compact=False)
    assert train_stage.is_up_to_date(SCENE, reference, None, tmp_path / "run", BUDGET, max_minutes=1e-9)
    assert not train_stage.is_up_to_date(SCENE, reference, None, tmp_path / "run", BUDGET)
