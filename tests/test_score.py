"""The score (SPEC section 5): paper eq. 32 over the full field and along each
analysis height, nine quantities, derived ones from the shared closures, in the
scores.json form of SPEC section 7."""

import json

import numpy as np
import pytest

from _synthetic_fields import SCENE, perturbed, synthetic_reference
from cfd import closures
from cfd.errors import BadInput
from pipeline import io
from pipeline.sample import ANALYSIS_HEIGHTS
from pipeline.score import l2_relative_error, score, time_to_paper


@pytest.fixture(scope="module")
def reference():
    return synthetic_reference()


def _scaled(reference, name, factor):
    fields = {n: reference[n].values.copy() for n in io.PRIMARY}
    fields[name] = fields[name] * factor
    return io.field_dataset(reference.x.values, reference.z.values, io.add_derived(fields, SCENE.material),
                            title="t", source="t", history="t", attrs=dict(reference.attrs))


def test_l2_relative_error_is_eq_32():
    y = np.array([1.0, 2.0, 3.0])
    y_hat = np.array([1.1, 1.9, 3.3])
    expected = np.sqrt(np.mean((y_hat - y) ** 2)) / np.sqrt(np.mean(y ** 2))
    assert l2_relative_error(y_hat, y) == pytest.approx(expected, rel=1e-15)
    assert l2_relative_error(2 * y, y) == pytest.approx(1.0)


def test_scores_json_form(reference):
    scores = score(perturbed(reference), reference)
    assert set(scores["full_field"]) == set(io.SCORED) == {
        "u_x", "u_z", "eps_s", "theta_s", "mu_s", "k_s", "gamma_s", "p_kin", "p_col"}
    assert list(scores["heights"]) == ["0.37425", "0.48825", "0.68475", "0.74925"]
    for per_height in scores["heights"].values():
        assert set(per_height) == set(io.SCORED)
    assert scores["wall_s"] == 1.5 and scores["iterations"] == 10
    json.dumps(scores, allow_nan=False)


def test_a_perfect_reconstruction_scores_zero(reference):
    scores = score(reference, reference)
    assert all(value == 0.0 for value in scores["full_field"].values())


def test_a_uniform_scaling_scores_its_size(reference):
    scores = score(_scaled(reference, "u_z", 1.01), reference)
    assert scores["full_field"]["u_z"] == pytest.approx(0.01, rel=1e-10)
    assert scores["full_field"]["eps_s"] == 0.0 and scores["full_field"]["mu_s"] == 0.0
    for height in scores["heights"].values():
        assert height["u_z"] == pytest.approx(0.01, rel=1e-10)


def test_per_height_scores_use_the_nearest_row(reference):
    recon = perturbed(reference)
    scores = score(recon, reference)
    for height in ANALYSIS_HEIGHTS:
        row = int(np.argmin(np.abs(reference.z.values - height)))
        assert scores["row_heights"][repr(height)] == reference.z.values[row]
        expected = l2_relative_error(recon.theta_s.values[row], reference.theta_s.values[row])
        assert scores["heights"][repr(height)]["theta_s"] == pytest.approx(expected, rel=1e-12)


def test_derived_scores_come_from_the_closures_not_the_file(reference):
    recon = perturbed(reference)
    honest = score(recon, reference)
    tampered = recon.copy()
    tampered["mu_s"] = tampered["mu_s"] * 3.0
    assert score(tampered, reference) == honest
    theta_hat, eps_hat = recon.theta_s.values, recon.eps_s.values
    expected = l2_relative_error(closures.dissipation(eps_hat, theta_hat, SCENE.material),
                                 closures.dissipation(reference.eps_s.values, reference.theta_s.values,
                                                      SCENE.material))
    assert honest["full_field"]["gamma_s"] == pytest.approx(expected, rel=1e-12)


def test_a_zero_reference_gives_null_not_nan(reference):
    zero = _scaled(reference, "u_x", 0.0)
    scores = score(zero, zero)
    assert scores["full_field"]["u_x"] is None
    json.dumps(scores, allow_nan=False)


def test_grids_must_match(reference):
    other = synthetic_reference(x=reference.x.values[::2])
    with pytest.raises(BadInput, match="coordinate 'x' .* does not match"):
        score(other, reference)


def test_time_to_paper_is_the_first_monitor_point_at_or_below_the_papers_figure():
    """heights8: the paper's 1.1e-2 / 1.6e-2 / 3.7e-2 (SPEC section 5). u_z first
    reaches it at the third monitor point (30 s), eps_s touches it exactly at 20 s and
    then rises again (the first time counts), theta_s never does."""
    wall = np.array([10.0, 20.0, 30.0, 40.0])
    history = {"u_z": np.array([5e-2, 2e-2, 1.0e-2, 9e-3]),
               "eps_s": np.array([3e-2, 1.6e-2, 1.7e-2, 1.5e-2]),
               "theta_s": np.array([1.0, 0.5, 0.1, 0.05])}
    assert time_to_paper(wall, history, "heights8") == {"u_z": 30.0, "eps_s": 20.0, "theta_s": None}


def test_time_to_paper_is_null_without_a_paper_figure_or_a_record():
    wall = np.array([10.0])
    history = {"u_z": np.array([1e-9]), "eps_s": np.array([1e-9]), "theta_s": np.array([1e-9])}
    assert time_to_paper(wall, history, "heights4") == {"u_z": None, "eps_s": None, "theta_s": None}
    assert time_to_paper(None, {}, "heights8") == {"u_z": None, "eps_s": None, "theta_s": None}


def test_seed_disagreement_is_the_seeds_spread_over_their_mean_worked_by_hand():
    """Three seeds at 1.1, 0.9 and 1.0 times one u_z field: in every cell the standard
    deviation (ddof 1) is 0.1 of the mean, so the RMS over the cells is 0.1 exactly;
    theta_s at 2.05, 1.95, 2: 0.05 / 2; two seeds at 2 +- 0.05 everywhere:
    sqrt(2 * 0.05^2 / 1) / 2 = 0.0353553; seeds that agree read 0; a field zero in
    every seed has no relative spread and is left out."""
    from pipeline.score import seed_disagreement

    rng = np.random.default_rng(3)
    shape = (7, 5)
    u_z, eps_s = rng.uniform(0.5, 2.0, shape), rng.uniform(0.1, 0.5, shape)
    ones = np.full(shape, 2.0)
    fields = [{"u_x": np.zeros(shape), "u_z": factor * u_z, "eps_s": eps_s, "theta_s": ones + shift}
              for factor, shift in ((1.1, 0.05), (0.9, -0.05), (1.0, 0.0))]
    figures, maps = seed_disagreement(fields)
    assert set(figures) == set(maps) == {"u_z", "eps_s", "theta_s"}
    assert figures["u_z"] == pytest.approx(0.1, rel=1e-12)
    np.testing.assert_allclose(maps["u_z"], 0.1 * u_z / np.sqrt(np.mean(u_z ** 2)), rtol=1e-12)
    assert figures["eps_s"] < 1e-14   # zero but for the rounding of the mean
    assert figures["theta_s"] == pytest.approx(0.05 / 2.0, rel=1e-12)   # 2 +- 0.05 and 2: std 0.05
    two, _ = seed_disagreement(fields[:1] + [{**fields[0], "theta_s": ones - 0.05}])
    assert two["theta_s"] == pytest.approx(0.0353553, rel=2e-6)
    with pytest.raises(ValueError, match="at least two"):
        seed_disagreement(fields[:1])
