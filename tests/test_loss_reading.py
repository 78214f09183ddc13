"""The loss reading of trained networks (experiments.loss_reading): its bands, its
chunked physics against the training's own loss over all points at once, and a clear
error for a missing input."""

import numpy as np
import pytest
import torch

from cfd.scene import load_scene
from pinn.recipes import PRESETS
from pinn.losses import TrainingProblem, physics_losses
from pinn.training import build_model
from experiments import loss_reading


def grid_points(scene):
    x = -scene.geometry.width / 2 + (np.arange(scene.grid.nx) + 0.5) * scene.geometry.width / scene.grid.nx
    z = (np.arange(scene.grid.nz) + 0.5) * scene.geometry.height / scene.grid.nz
    xx, zz = np.meshgrid(x, z)
    return np.stack([xx.ravel(), zz.ravel()], axis=1)


def test_each_height_lies_in_one_band_and_the_top_band_is_closed():
    z = np.array([0.0, 0.005, 0.01, 0.0199, 0.3, 0.5, 0.84, 2.0])
    assert loss_reading.band_index(z).tolist() == [0, 0, 1, 1, 5, 6, 6, 6]


def test_the_reading_is_the_training_loss_over_every_grid_point(monkeypatch):
    """With chunks smaller than the grid, the physics per equation equals
    physics_losses over all points at once (what training's loss is, on a draw of them);
    the bands partition the grid, so their count-weighted means give back the whole."""
    monkeypatch.setattr(loss_reading, "CHUNK", 97)
    scene = load_scene("pipe_tiny")
    points = grid_points(scene)
    probe_points = points[::37]
    probe_values = np.tile([0.0, 1.0, 0.1, 0.01], (len(probe_points), 1))
    model = build_model(scene, PRESETS["fast"], generator=torch.Generator().manual_seed(3)).double()
    reading = loss_reading.read_loss(model, scene, points, probe_points, probe_values)
    problem = TrainingProblem.from_arrays(scene, points, probe_points, probe_values, dtype=torch.float64)
    whole = physics_losses(model, problem.collocation, scene)
    for name, value in whole.items():
        assert reading[f"physics_{name.removeprefix('loss_')}"] == pytest.approx(float(value.detach()), rel=1e-10)
    counts = np.array(reading["band_counts"])
    assert counts.sum() == len(points)
    bands = np.nan_to_num(np.array(reading["bands"]))
    assert float((bands * counts).sum() / counts.sum()) == pytest.approx(reading["physics"], rel=1e-10)
    assert np.isfinite(reading["loss_data"]) and reading["loss_data"] > 0.0


def test_a_missing_input_file_is_named_without_a_traceback(tmp_path, capsys):
    status = loss_reading.main([str(tmp_path / "nothere.h5"), "--scene", "pipe_tiny",
                                "--reference", str(tmp_path / "none.nc"), "--probes", str(tmp_path / "p.nc")])
    assert status == 2
    assert "none.nc" in capsys.readouterr().err
