"""Issue 2 item 9: the hard cases end with finite, bounded fields, or stop with a named
error and no output; never a NaN in a file."""

import dataclasses

import numpy as np
import pytest

from cfd.errors import SolverFailure
from cfd.scene import builtin_scene_names, load_scene
from pipeline import cfd_stage

STABILITY = [name for name in builtin_scene_names() if name.startswith("stability_")]


def test_the_suite_covers_item_9():
    assert {name.removeprefix("stability_") for name in STABILITY} >= {
        "dense_inlet", "near_packing", "inelastic", "nearly_elastic", "cold_inlet", "fast_inlet",
        "large_first_step", "gravity_against"}


def _check(name, tmp_path, end):
    scene = load_scene(name)
    scene = dataclasses.replace(scene, time=dataclasses.replace(scene.time, end=end, average_start=end / 2,
                                                                average_end=end))
    try:
        path = cfd_stage.run_cfd(scene, tmp_path, progress=False)
    except SolverFailure as failure:
        message = str(failure)
        assert name in message and "t = " in message and "variable" in message
        assert not (tmp_path / "reference" / f"{name}.nc").exists()
        return
    from pipeline import io

    dataset = io.read_field(path)
    eps, theta = dataset["eps_s"].values, dataset["theta_s"].values
    assert np.all(np.isfinite(eps)) and np.all(np.isfinite(theta))
    assert 0.0 <= eps.min() and eps.max() < scene.material.eps_max and theta.min() > 0.0
    for clip in ("clip_eps_low", "clip_eps_high", "clip_theta_low"):
        assert clip in dataset.attrs


@pytest.mark.parametrize("name", STABILITY)
def test_hard_case_stays_finite_or_fails_by_name(name, tmp_path):
    _check(name, tmp_path, end=0.1)


@pytest.mark.slow
@pytest.mark.parametrize("name", STABILITY)
def test_hard_case_over_its_whole_run(name, tmp_path):
    _check(name, tmp_path, end=load_scene(name).time.end)
