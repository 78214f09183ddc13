"""``pipeline run cfd`` on a small scene: a valid SPEC section 6 file with its
provenance, up-to-date detection, and no file at all when the solver fails."""

import dataclasses

import numpy as np
import pytest

from cfd import solver
from cfd.errors import SolverFailure
from cfd.scene import load_scene
from pipeline import cfd_stage, io


def shortened(scene, end, **solver_settings):
    scene = dataclasses.replace(scene, time=dataclasses.replace(scene.time, end=end, average_start=end / 2,
                                                                average_end=end))
    return dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, **solver_settings))


def test_run_cfd_writes_a_valid_reference_with_provenance(tmp_path, capsys):
    scene = shortened(load_scene("pipe_tiny"), end=0.2)
    path = cfd_stage.run_cfd(scene, tmp_path, progress=False)
    assert path == tmp_path / "reference" / "pipe_tiny.nc"
    dataset = io.read_field(path)
    for name in ("mu_s", "lambda_s", "k_s", "gamma_s", "p_kin", "p_col", "g0", "eps_s_temporal_std"):
        assert name in dataset and "units" in dataset[name].attrs and "long_name" in dataset[name].attrs
    attrs = dataset.attrs
    assert attrs["Conventions"] == "CF-1.10"
    assert attrs["scene_sha256"] == scene.content_hash and attrs["scene_toml"] == scene.source_text
    assert attrs["averaging_window_start_s"] == 0.1 and attrs["averaging_window_end_s"] == 0.2
    assert attrs["averaging_samples"] > 0 and attrs["steps"] > 0 and attrs["wall_time_s"] > 0
    assert "energy: dissipation" in attrs["assembled_terms"]
    for key in ("fipy_version", "project_version", "dt_min_s", "dt_max_s", "clip_eps_low", "clip_theta_low",
                "mass_balance_relative", "symmetry_relative", "steadiness_relative"):
        assert key in attrs, key
    assert np.all(np.isfinite(dataset["theta_s"].values))
    out = capsys.readouterr().out
    assert "mass balance" in out and "symmetry" in out and "steadiness" in out
    assert cfd_stage.is_up_to_date(scene, path)
    changed = dataclasses.replace(scene, source_text=scene.source_text + "\n# edited\n")
    assert not cfd_stage.is_up_to_date(changed, path)
    assert not cfd_stage.is_up_to_date(scene, tmp_path / "missing.nc")


def test_a_divergence_that_dt_cannot_cure_names_itself_and_writes_nothing(tmp_path):
    # sweeps that can never reach the tolerance, and no room to cut dt
    scene = shortened(load_scene("pipe_tiny"), end=0.05, dt_initial=1e-3, dt_min=1e-3, dt_max=1e-3,
                      tolerance=1e-14, max_sweeps=3)
    with pytest.raises(SolverFailure) as failure:
        cfd_stage.run_cfd(scene, tmp_path, progress=False)
    message = str(failure.value)
    assert "pipe_tiny" in message and "t = 0" in message and "dt_min" in message
    assert not (tmp_path / "reference" / "pipe_tiny.nc").exists()


def test_checkpoint_round_trip_is_exact(tmp_path):
    scene = shortened(load_scene("pipe_tiny"), end=0.02)
    state = solver.run(scene).state
    path = cfd_stage.save_checkpoint(state, scene, tmp_path / "c.h5")
    loaded = cfd_stage.load_checkpoint(scene, path)
    assert (loaded.t, loaded.dt, loaded.step, loaded.samples) == (state.t, state.dt, state.step, state.samples)
    for name in solver.PRIMARY:
        assert np.array_equal(loaded.fields[name], state.fields[name])
        assert np.array_equal(loaded.sums[name], state.sums[name])
    assert loaded.counters == pytest.approx(state.counters)


def test_a_checkpoint_of_an_older_solver_is_not_resumed_but_started_over(tmp_path, capsys):
    """run all and the studies always resume; a checkpoint made by another solver
    version says so and the run starts from t = 0, giving the fresh run's field."""
    import h5py

    scene = shortened(load_scene("pipe_tiny"), end=0.02)
    fresh = io.read_field(cfd_stage.run_cfd(scene, tmp_path / "fresh", progress=False))
    checkpoint = cfd_stage.checkpoint_path(scene, tmp_path / "old")
    checkpoint.parent.mkdir(parents=True)
    cfd_stage.save_checkpoint(solver.run(shortened(scene, end=0.01)).state, scene, checkpoint)
    with h5py.File(checkpoint, "r+") as store:
        store.attrs[cfd_stage.SOLVER_VERSION_ATTR] = "0"
    capsys.readouterr()
    path = cfd_stage.run_cfd(scene, tmp_path / "old", resume=True, progress=False)
    assert "solver version 0" in capsys.readouterr().err
    np.testing.assert_array_equal(io.read_field(path)["eps_s"].values, fresh["eps_s"].values)
    with pytest.raises(Exception, match="solver version 0"):
        with h5py.File(checkpoint, "r+") as store:
            store.attrs[cfd_stage.SOLVER_VERSION_ATTR] = "0"
        cfd_stage.load_checkpoint(scene, checkpoint)


def test_the_bench_tolerance_scene_differs_from_its_base_in_linear_tolerance_alone():
    """``bench cfd``'s second pipe_coarse run: parsed from the scene's TOML text with
    the one setting added (or, where the text has it, replaced), everything else equal."""
    base = load_scene(cfd_stage.TOLERANCE_BENCH_SCENE)
    loose = cfd_stage.linear_tolerance_scene(base, cfd_stage.LOOSE_LINEAR_TOLERANCE)
    assert loose.solver.linear_tolerance == 1.0e-6 != base.solver.linear_tolerance
    assert loose == dataclasses.replace(base, solver=dataclasses.replace(base.solver, linear_tolerance=1.0e-6))
    assert loose.content_hash != base.content_hash
    again = cfd_stage.linear_tolerance_scene(loose, 1.0e-8)
    assert again.solver.linear_tolerance == 1.0e-8
    assert again.source_text.count("linear_tolerance") == 1
