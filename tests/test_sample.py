"""Probe sampling exactly as SPEC section 3 fixes it, on the paper's grid and on any
other: nearest cell-centre rows, distinct seeded random points, recorded noise."""

import numpy as np
import pytest

from _synthetic_fields import synthetic_reference
from cfd.errors import BadInput
from cfd.scene import load_scene
from pipeline import io
from pipeline.sample import ANALYSIS_HEIGHTS, HEIGHTS, nearest_rows, read_probes, sample_probes

PIPE = load_scene("pipe")


@pytest.fixture(scope="module")
def pipe_reference():
    return synthetic_reference(PIPE)


def test_heights8_on_the_papers_grid_is_640_points_at_the_exact_heights(pipe_reference):
    probes = sample_probes(pipe_reference, "heights8")
    assert probes.sizes["probe"] == 640
    assert probes.attrs["fraction_sampled"] == pytest.approx(640 / 44800)
    assert round(100 * probes.attrs["fraction_sampled"], 2) == 1.43
    np.testing.assert_allclose(np.unique(probes.z.values), HEIGHTS["heights8"], atol=1e-12)
    np.testing.assert_allclose(probes.attrs["row_heights"], HEIGHTS["heights8"], atol=1e-12)
    row = probes.z.values == probes.z.values[0]
    np.testing.assert_allclose(probes.x.values[row], PIPE.x_centres)
    for name in io.PRIMARY:  # values are the reference's own, not interpolated
        expected = pipe_reference[name].sel(z=probes.z, x=probes.x, method="nearest").values
        np.testing.assert_array_equal(probes[name].values, expected)
    assert probes.attrs["strategy"] == "heights8" and probes.attrs["seed"] == 0 and probes.attrs["noise"] == 0.0


@pytest.mark.parametrize("strategy, count", [("heights6", 6), ("heights4", 4), ("heights2", 2)])
def test_fewer_heights(pipe_reference, strategy, count):
    probes = sample_probes(pipe_reference, strategy)
    assert probes.sizes["probe"] == 80 * count
    np.testing.assert_allclose(np.unique(probes.z.values), HEIGHTS[strategy], atol=1e-12)
    assert set(HEIGHTS[strategy]) <= set(HEIGHTS["heights8"])
    assert not set(HEIGHTS[strategy]) & set(ANALYSIS_HEIGHTS)


def test_random640_is_distinct_half_below_015_and_seeded(pipe_reference):
    probes = sample_probes(pipe_reference, "random640", seed=7)
    points = set(zip(probes.x.values.round(9), probes.z.values.round(9)))
    assert len(points) == 640
    assert np.count_nonzero(probes.z.values <= 0.15) == 320
    assert set(probes.x.values.round(9)) <= set(PIPE.x_centres.round(9))
    assert set(probes.z.values.round(9)) <= set(PIPE.z_centres.round(9))
    again = sample_probes(pipe_reference, "random640", seed=7)
    np.testing.assert_array_equal(again.x.values, probes.x.values)
    np.testing.assert_array_equal(again.z.values, probes.z.values)
    other = sample_probes(pipe_reference, "random640", seed=8)
    assert not np.array_equal(other.z.values, probes.z.values)
    assert probes.attrs["seed"] == 7


def test_nearest_rows_on_a_stretched_grid():
    faces = np.concatenate([[0.0], np.cumsum(np.geomspace(1e-3, 2e-2, 60))])
    faces *= 0.84 / faces[-1]
    centres = 0.5 * (faces[1:] + faces[:-1])
    rows = nearest_rows(centres, HEIGHTS["heights8"])
    for height, row in zip(HEIGHTS["heights8"], rows):
        assert np.abs(centres[row] - height) == np.abs(centres - height).min()
    reference = synthetic_reference(x=PIPE.x_centres[::4], z=centres)
    probes = sample_probes(reference, "heights8")
    np.testing.assert_allclose(probes.attrs["row_heights"], centres[rows])


def test_a_height_outside_the_domain_is_an_error():
    short = synthetic_reference(z=(np.arange(50) + 0.5) * 0.01)  # a 0.5 m channel
    with pytest.raises(BadInput, match=r"height z = 0.63375 m lies outside the domain \[0, 0.5\]"):
        sample_probes(short, "heights8")


def test_a_grid_too_coarse_for_the_heights_or_the_random_points():
    coarse = synthetic_reference(x=np.array([-0.03, 0.03]), z=(np.arange(14) + 0.5) * 0.06)
    with pytest.raises(BadInput, match="two heights fall on the same cell row"):
        sample_probes(coarse, "heights8")
    with pytest.raises(BadInput, match="random640 needs 320"):
        sample_probes(coarse, "random640")


def test_noise_is_relative_seeded_and_recorded(pipe_reference):
    clean = sample_probes(pipe_reference, "heights8")
    noisy = sample_probes(pipe_reference, "heights8", seed=3, noise=0.05)
    relative = noisy.u_z.values / clean.u_z.values - 1.0
    assert 0.04 < relative.std() < 0.06 and abs(relative.mean()) < 0.01
    assert noisy.attrs["noise"] == 0.05 and noisy.attrs["seed"] == 3
    np.testing.assert_array_equal(noisy.z.values, clean.z.values)
    again = sample_probes(pipe_reference, "heights8", seed=3, noise=0.05)
    np.testing.assert_array_equal(again.theta_s.values, noisy.theta_s.values)
    assert noisy.theta_s.values.min() >= 0 and noisy.eps_s.values.max() < 0.63
    with pytest.raises(BadInput, match="--noise 0.5"):
        sample_probes(pipe_reference, "heights8", noise=0.5)


def test_probe_file_round_trip(tmp_path, pipe_reference):
    probes = sample_probes(pipe_reference, "random640", seed=1)
    io.write_atomic(probes, tmp_path / "probes.nc")
    back = read_probes(tmp_path / "probes.nc")
    for name in ("x", "z", *io.PRIMARY):
        np.testing.assert_array_equal(back[name].values, probes[name].values)
        assert back[name].dims == ("probe",)
    assert back.attrs["strategy"] == "random640"
    broken = back.drop_vars("eps_s")
    broken.to_netcdf(tmp_path / "broken.nc")
    with pytest.raises(BadInput, match="broken.nc: variable 'eps_s' is missing"):
        read_probes(tmp_path / "broken.nc")


def test_unknown_strategy():
    with pytest.raises(BadInput, match="unknown strategy"):
        sample_probes(synthetic_reference(), "heights3")
