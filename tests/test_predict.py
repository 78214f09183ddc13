"""``pipeline predict``: a trained model.h5 evaluated on any grid or at points; on the
reference grid it reproduces reconstruction.nc exactly; bad points are one line."""

import numpy as np
import pytest

from _synthetic_fields import FakeStages
from pinn import recipes
from pipeline import io, stages
from pipeline.cli import main
from pipeline.predict import load_field


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A real 10-step training on the synthetic pipe_tiny reference."""

    root = tmp_path_factory.mktemp("predict")
    patch = pytest.MonkeyPatch()
    fakes = FakeStages()
    patch.setattr(stages, "run_cfd", fakes.run_cfd)
    patch.setattr(stages, "cfd_is_up_to_date", fakes.cfd_is_up_to_date)
    patch.setitem(recipes.BUDGETS, "test", recipes.Budget(
        "test", "fast", iterations=10, checkpoint_every=10, monitor_seconds=1e9, log_every=5))
    try:
        assert main(["run", "all", "--scene", "pipe_tiny", "--out", str(root), "--budget", "test", "--quiet"]) == 0
    finally:
        patch.undo()
    return root / "pipe_tiny" / "heights8"


def test_on_the_reference_grid_it_is_the_reconstruction(trained, tmp_path):
    out = tmp_path / "same.nc"
    assert main(["predict", str(trained / "model.h5"), "--grid", "20x140", "--out", str(out)]) == 0
    ours, theirs = io.read_field(out), io.read_field(trained / "reconstruction.nc")
    for name in ("u_x", "u_z", "eps_s", "theta_s", "mu_s", "k_s", "gamma_s", "p_kin", "p_col"):
        assert np.array_equal(ours[name].values, theirs[name].values), name


def test_a_finer_grid_and_points_agree_with_the_callable(trained, tmp_path):
    fine = tmp_path / "fine.nc"
    assert main(["predict", str(trained / "model.h5"), "--grid", "40x280", "--out", str(fine)]) == 0
    dataset = io.read_field(fine)
    assert dataset.sizes == {"z": 280, "x": 40}
    points = tmp_path / "points.csv"
    points.write_text("z,x\n0.4,0.0\n0.1,-0.05\n")
    out = tmp_path / "points.nc"
    assert main(["predict", str(trained / "model.h5"), "--points", str(points), "--out", str(out)]) == 0
    at_points = io.open_dataset(out)
    field = load_field(trained / "model.h5")
    direct = field([0.0, -0.05], [0.4, 0.1])
    for name in ("u_z", "theta_s", "p_col"):
        np.testing.assert_array_equal(at_points[name].values, direct[name])


@pytest.mark.parametrize("content, message", [
    ("x,z\n0.2,0.4\n", "lies outside the domain"),
    ("x,z\nnan,0.4\n", "is not finite"),
    ("x,y\n0.0,0.4\n", "must name columns 'x' and 'z'"),
    ("x,z\n0.0\n", "line 2 has 1 columns"),
])
def test_bad_points_are_one_line_and_write_nothing(trained, tmp_path, capsys, content, message):
    points = tmp_path / "bad.csv"
    points.write_text(content)
    out = tmp_path / "out.nc"
    assert main(["predict", str(trained / "model.h5"), "--points", str(points), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_grid_or_points_exactly_one(trained, tmp_path, capsys):
    assert main(["predict", str(trained / "model.h5"), "--out", str(tmp_path / "x.nc")]) == 2
    assert "exactly one of --grid" in capsys.readouterr().err
