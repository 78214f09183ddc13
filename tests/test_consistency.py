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
    assert list(figures) == ["developed", "whole", "developed_from_z", "bands"]
    assert set(figures["developed"]) == {"mass", "momentum_x", "momentum_z", "energy"}
    assert set(figures["whole"]) == {"mass", "momentum_x", "momentum_z", "energy"}
    assert figures["developed"]["momentum_z"] == pytest.approx(0.5, rel=1e-9)
    assert figures["developed_from_z"] == pytest.approx(0.15)
    assert len(figures["bands"]) == 8
    for band in figures["bands"]:
        assert list(band) == ["z_from", "z_to", "mass", "momentum_x", "momentum_z", "energy"]
        # r_z = 1/2 over any region (test_a_manufactured_linear_field_by_hand)
        assert band["momentum_z"] == pytest.approx(0.5, rel=1e-9)
    assert figures["bands"][0]["z_from"] == 0.0 and figures["bands"][-1]["z_to"] == pytest.approx(0.84)
    assert main(["check", str(path), "--residual", "--json", "--bands", "3"]) == 0
    assert len(json.loads(capsys.readouterr().out)["bands"]) == 3


def _band_figures(fields, scene=SCENE, bands=8):
    x, z = _grid()
    return field_consistency(x, z, fields, scene, bands=bands)["bands"]


def _inside_band(index, bands=8):
    """The rows of band ``index`` three or more from its edges: a change there reaches
    (two-row stencils) no cell of another band."""
    from pinn.consistency import z_bands

    rows = np.flatnonzero(z_bands(_grid()[1], bands)[index][2])
    return slice(rows[0] + 3, rows[-1] - 2)


def test_a_field_broken_in_one_band_reads_a_residual_in_that_band_alone():
    """A uniform flow of elastic particles solves the equations exactly (round-off);
    a dense blob of eps_s carried by it inside band 5 breaks mass there alone (its
    only term, u_z d(rho eps)/dz, unbalanced: r = 1), and the x-momentum, whose only
    terms are the blob's pressure gradient and stresses."""
    fields = _uniform()
    x, z = _grid()
    blob = np.exp(-((x[None, :] / 0.02) ** 2) - ((z[:, None] - z[_inside_band(5)].mean()) / 0.01) ** 2)
    fields["eps_s"][_inside_band(5)] += (0.1 * blob)[_inside_band(5)]
    for index, band in enumerate(_band_figures(fields, _elastic(SCENE))):
        if index == 5:
            assert band["mass"] == pytest.approx(1.0, rel=1e-9) and band["momentum_x"] > 0.1, band
        else:
            assert max(band[equation] for equation in ("mass", "momentum_x", "momentum_z", "energy")) < 1e-5, \
                (index, band)


def test_perturbing_a_field_in_one_band_changes_that_band_alone():
    """The synthetic pipe-like field, theta_s raised 20 % inside band 2: the figures of
    every other band are the same to the last bit."""
    from _synthetic_fields import synthetic_fields

    x, z = _grid()
    fields = synthetic_fields(x, z)
    before = _band_figures(fields)
    fields["theta_s"][_inside_band(2)] *= 1.2
    after = _band_figures(fields)
    for index, (old, new) in enumerate(zip(before, after)):
        for equation in ("mass", "momentum_x", "momentum_z", "energy"):
            if index != 2:
                assert new[equation] == old[equation], (index, equation)
        assert (new["z_from"], new["z_to"]) == (old["z_from"], old["z_to"])
    assert after[2]["momentum_z"] != before[2]["momentum_z"] and after[2]["energy"] != before[2]["energy"]


def test_check_residual_prints_the_band_table(tmp_path, capsys):
    path = _write(tmp_path, _uniform())
    assert main(["check", str(path), "--residual", "--bands", "4"]) == 0
    out = capsys.readouterr().out.splitlines()
    table = out[out.index(next(line for line in out if "per z-band" in line)) + 2:]
    assert [line.split()[:3] for line in table[:4]] == [["0", "-", "0.21"], ["0.21", "-", "0.42"],
                                                       ["0.42", "-", "0.63"], ["0.63", "-", "0.84"]]
    assert table[0].split()[-1] != "developed" and table[1].split()[-1] == "developed"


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
    (["--json"], "--json, --developed-from, --bands and --plot go with --residual"),
    (["--plot", "maps.png"], "--json, --developed-from, --bands and --plot go with --residual"),
    (["--bands", "4"], "--json, --developed-from, --bands and --plot go with --residual"),
    (["--residual", "--plot", "maps.pdf"], "--plot maps.pdf: the residual map is written as PNG"),
    (["--residual", "--developed-from", "5.0"], "--developed-from 5.0: must lie inside"),
    (["--residual", "--bands", "0"], "--bands 0: the number of z-bands must be 1 or more"),
    (["--residual", "--bands", "-2"], "--bands -2: the number of z-bands must be 1 or more"),
    (["--residual", "--bands", "100"], "--bands 100: 100 bands: the band z in"),
])
def test_check_residual_bad_arguments_are_one_line(tmp_path, capsys, extra, message):
    path = _write(tmp_path, _uniform())
    assert main(["check", str(path), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
