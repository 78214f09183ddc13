"""The truth's own error (pipeline/fine.py): the fine field averaged onto the scene's
grid, and the reference_error / against_fine figures every score gains."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from _synthetic_fields import SCENE, perturbed, synthetic_fields, synthetic_reference
from cfd.errors import BadInput
from pipeline import fine, io, stages
from pipeline.score import l2_relative_error


def refined_copy(reference, scene=SCENE, smooth: bool = False):
    """``reference`` on the grid twice as fine, recorded as the fine scene's run: each
    coarse cell repeated 2 x 2 (a piecewise-constant field), or the smooth synthetic field
    itself sampled on the fine cell centres."""
    rung = fine.fine_scene(scene)
    if smooth:
        primary = synthetic_fields(rung.x_centres, rung.z_centres)
    else:
        primary = {name: np.repeat(np.repeat(reference[name].values, 2, axis=0), 2, axis=1) for name in io.PRIMARY}
    attrs = {**io.scene_attributes(rung), "convection_scheme": "van_leer", "wall_time_s": 12.5, "steps": 40}
    return io.field_dataset(rung.x_centres, rung.z_centres, io.add_derived(primary, scene.material),
                            title="fine", source="tests", history="refined", attrs=attrs)


def write_fine(tmp_path: Path, dataset) -> Path:
    source = io.write_atomic(dataset, tmp_path / "rung.nc")
    out = fine.fine_path(SCENE, tmp_path)
    io.write_atomic(fine.averaged(io.read_field(source), SCENE, source), out)
    return out


def test_a_refined_piecewise_constant_field_averages_back_onto_the_coarse_one_exactly(tmp_path):
    reference = synthetic_reference()
    path = write_fine(tmp_path, refined_copy(reference))
    averaged = io.read_field(path)
    for name in io.PRIMARY:
        assert np.array_equal(averaged[name].values, reference[name].values), name
    attrs = averaged.attrs
    assert (attrs["fine_grid"], attrs["averaged_onto"]) == ("40x280", "20x140")
    assert attrs["fine_convection_scheme"] == "van_leer" and attrs["fine_wall_time_s"] == 12.5
    assert fine.is_fine_of(path, SCENE)


def test_the_average_of_a_smooth_field_is_the_mean_of_the_four_fine_cells_by_hand(tmp_path):
    dataset = refined_copy(synthetic_reference(), smooth=True)
    averaged = io.read_field(write_fine(tmp_path, dataset))
    u_z = dataset["u_z"].values
    assert averaged["u_z"].values[3, 5] == pytest.approx(u_z[6:8, 10:12].mean(), rel=1e-12)


def test_a_fine_field_of_another_grid_or_scene_is_refused_or_not_taken(tmp_path):
    reference = synthetic_reference()
    with pytest.raises(BadInput, match="is not 2x finer"):
        fine.averaged(reference, SCENE, tmp_path / "same.nc")
    path = write_fine(tmp_path, refined_copy(reference))
    from cfd.scene import load_scene

    assert not fine.is_fine_of(path, load_scene("pipe_coarse"))
    assert not fine.is_fine_of(tmp_path / "missing.nc", SCENE)


def test_scores_gain_the_references_own_error_and_the_run_against_the_fine_field(tmp_path):
    """Against a fine field 1 % above the reference everywhere in u_z, the reference's own
    u_z error is 1/1.01 - 1 in size, the other primaries' 0; the run is scored against
    the fine field as against the reference. No fine field: said so, no figures."""
    reference = synthetic_reference()
    case = stages.Case(SCENE, tmp_path, "heights8")
    reconstruction = perturbed(reference)
    missing = fine.fine_scores(case, reference, reconstruction)
    assert missing["reference_error"] is None and "has no fine field" in missing["fine_field_note"]

    lifted = refined_copy(reference)
    lifted["u_z"] = lifted["u_z"] * 1.01
    write_fine(tmp_path, lifted)
    scores = fine.fine_scores(case, reference, reconstruction)
    own = scores["reference_error"]["full_field"]
    assert own["u_z"] == pytest.approx(0.01 / 1.01, rel=1e-9)
    assert own["eps_s"] == 0.0 and own["theta_s"] == 0.0
    assert set(scores["reference_error"]["heights"]) == set(scores["against_fine"]["heights"])
    fine_u_z = io.read_field(fine.fine_path(SCENE, tmp_path))["u_z"].values
    assert scores["against_fine"]["full_field"]["u_z"] == pytest.approx(
        l2_relative_error(reconstruction["u_z"].values, fine_u_z), rel=1e-12)
    external = stages.Case(SCENE, tmp_path, "heights8", external_reference=tmp_path / "theirs.nc")
    assert fine.fine_scores(external, reference, reconstruction)["reference_error"] is None
