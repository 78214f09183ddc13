"""``pipeline check FILE --residual``: the steady-KTGF consistency of a gridded field,
on fields whose answer is known (a uniform flow; a manufactured linear field worked
out by hand), through the command line, and its clear errors."""

import json

import numpy as np
import pytest

from cfd.scene import load_scene, parse_scene
from pinn.consistency import field_consistency
from pipeline import io
from pipeline.cli import main

SCENE = load_scene("pipe_tiny")


def _grid():
    return SCENE.x_centres, SCENE.z_centres


def _uniform(eps=0.2, u_z=1.5, theta=1e-3):
    x, z = _grid()
    shape = (len(z), len(x))
    return {"u_x": np.zeros(shape), "u_z": np.full(shape, u_z), "eps_s": np.full(shape, eps),
            "theta_s": np.full(shape, theta)}


def _elastic(scene):
    text = scene.source_text.replace("restitution = 0.95", "restitution = 1.0")
    return parse_scene(text)


def test_a_uniform_flow_of_elastic_particles_has_no_residual():
    """Zero to round-off: the differences of a constant on cell centres that carry
    round-off in their coordinates leave about 1e-15 of each equation's scale."""
    x, z = _grid()
    figures = field_consistency(x, z, _uniform(), _elastic(SCENE))
    for region in ("developed", "whole"):
        assert set(figures[region]) == {"mass", "momentum_x", "momentum_z", "energy"}
        assert max(figures[region].values()) < 1e-5, figures[region]


def test_a_uniform_flow_of_inelastic_particles_leaves_only_the_dissipation():
    """Inelastic collisions cool a uniform flow: the energy equation's only term is
    gamma_s, unbalanced (r = 1); mass and momentum still hold exactly."""
    x, z = _grid()
    figures = field_consistency(x, z, _uniform(), SCENE)
    assert max(figures["developed"]["mass"], figures["developed"]["momentum_z"]) < 1e-5
    assert figures["developed"]["energy"] == pytest.approx(1.0, rel=1e-9)


def test_a_manufactured_linear_field_by_hand():
    """u_z = a z (eps, Theta uniform, u_x = 0). By hand: mass residual rho eps a, its
    only term, so r_mass = 1. Axial momentum: d/dz(rho eps u_z^2) = 2 rho eps a^2 z,
    pressure and stress gradients vanish (eps, Theta and du_z/dz uniform), and the
    carried mass imbalance u_z (rho eps a) is taken out: residual rho eps a^2 z against
    the largest term 2 rho eps a^2 z, so r_z = 1/2 over any region. Cross-stream
    momentum is zero throughout."""
    x, z = _grid()
    fields = _uniform()
    fields["u_z"] = 2.0 * np.repeat(z[:, None], len(x), axis=1)
    figures = field_consistency(x, z, fields, SCENE)
    for region in ("developed", "whole"):
        assert figures[region]["mass"] == pytest.approx(1.0, rel=1e-9)
        assert figures[region]["momentum_z"] == pytest.approx(0.5, rel=1e-9)
        assert figures[region]["momentum_x"] < 1e-5


def test_the_developed_region_starts_where_asked():
    x, z = _grid()
    assert field_consistency(x, z, _uniform(), SCENE)["developed_from_z"] == pytest.approx(0.15)
    assert field_consistency(x, z, _uniform(), SCENE, 0.3)["developed_from_z"] == 0.3


def _write(tmp_path, fields, scene=SCENE):
    dataset = io.field_dataset(scene.x_centres, scene.z_centres, io.add_derived(fields, scene.material),
                               title="test field", source="tests", history="made by the test",
                               attrs=io.scene_attributes(scene))
    return io.write_atomic(dataset, tmp_path / "field.nc")


def test_check_residual_json_is_one_line_of_the_spec_form(tmp_path, capsys):
    x, z = _grid()
    fields = _uniform()
    fields["u_z"] = 2.0 * np.repeat(z[:, None], len(x), axis=1)
    path = _write(tmp_path, fields)
    assert main(["check", str(path), "--residual", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    figures = json.loads(out[0])
    assert set(figures) == {"developed", "whole", "developed_from_z"}
    assert set(figures["developed"]) == {"mass", "momentum_x", "momentum_z", "energy"}
    assert figures["developed"]["momentum_z"] == pytest.approx(0.5, rel=1e-9)


def test_check_residual_takes_the_scene_the_file_records(tmp_path, capsys):
    """An elastic scene recorded in the file: its uniform flow has no residual at all
    (the default pipe scene, inelastic, would leave r_energy = 1)."""
    path = _write(tmp_path, _uniform(), _elastic(SCENE))
    assert main(["check", str(path), "--residual", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["developed"]["energy"] < 1e-5
    assert main(["check", str(path), "--residual", "--json", "--scene", "pipe_tiny"]) == 0
    assert json.loads(capsys.readouterr().out)["developed"]["energy"] == pytest.approx(1.0)


def test_residual_maps_are_what_the_figures_summarise(tmp_path, capsys):
    """Each map's RMS over the developed region is that region's figure; on the
    manufactured field the mass map is rho eps a over rho eps a everywhere (1); and
    --plot draws the maps to a PNG."""
    from pinn.consistency import consistency_maps, developed_region

    x, z = _grid()
    fields = _uniform()
    fields["u_z"] = 2.0 * np.repeat(z[:, None], len(x), axis=1)
    fields["theta_s"] = 1e-3 * (1.0 + 0.5 * np.sin(np.pi * x / 0.12))[None, :] * (1.0 + z[:, None])
    figures, maps, _ = consistency_maps(x, z, fields, SCENE, 0.2)
    region = developed_region(x, z, 0.2)
    for equation, value in figures["developed"].items():
        assert np.sqrt(np.mean(maps[equation][region] ** 2)) == pytest.approx(value, rel=1e-12)
    np.testing.assert_allclose(maps["mass"], 1.0, rtol=1e-9)
    path = _write(tmp_path, fields)
    plot = tmp_path / "maps" / "residual.png"
    assert main(["check", str(path), "--residual", "--plot", str(plot)]) == 0
    assert f"residual maps: {plot}" in capsys.readouterr().out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("extra, message", [
    (["--json"], "--json, --developed-from and --plot go with --residual"),
    (["--plot", "maps.png"], "--json, --developed-from and --plot go with --residual"),
    (["--residual", "--plot", "maps.pdf"], "--plot maps.pdf: the residual map is written as PNG"),
    (["--residual", "--developed-from", "5.0"], "--developed-from 5.0: must lie inside"),
])
def test_check_residual_bad_arguments_are_one_line(tmp_path, capsys, extra, message):
    path = _write(tmp_path, _uniform())
    assert main(["check", str(path), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
