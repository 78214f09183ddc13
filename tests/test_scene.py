"""Scenes: the built-ins load, the paper's scene is SPEC section 2, bad scenes stop
with one line naming the file, the key and the problem."""

import re

import numpy as np
import pytest

from cfd.errors import BadInput
from cfd.scene import builtin_scene_names, load_scene, parse_scene

PIPE_TEXT = load_scene("pipe").source_text


@pytest.mark.parametrize("name", builtin_scene_names())
def test_every_builtin_scene_loads(name):
    scene = load_scene(name)
    assert scene.name == name
    np.testing.assert_allclose(scene.x_centres, -scene.x_centres[::-1], atol=1e-15)


def test_pipe_is_the_papers_case():
    scene = load_scene("pipe")
    assert (scene.grid.nx, scene.grid.nz) == (80, 560)
    assert scene.dx == pytest.approx(1.5e-3) and scene.dz == pytest.approx(1.5e-3)
    assert scene.x_centres[0] == pytest.approx(-0.06 + 0.00075)
    assert scene.z_centres[4] == pytest.approx(0.00675)
    assert not scene.effects.has_gravity
    assert scene.effects.names() == ["collisional_stress", "bulk_viscosity", "conduction", "dissipation"]
    assert (scene.inlet.eps_s, scene.inlet.u_z, scene.inlet.theta_s) == (0.1, 2.0, 1e-4)
    assert (scene.time.average_start, scene.time.average_end) == (5.0, 10.0)


def test_hash_follows_the_text():
    assert load_scene("pipe").content_hash != load_scene("pipe_coarse").content_hash
    assert parse_scene(PIPE_TEXT).content_hash == load_scene("pipe").content_hash


def _edited(old: str, new: str) -> str:
    assert old in PIPE_TEXT
    return PIPE_TEXT.replace(old, new, 1)


BAD = [
    (_edited("[grid]", "[grid]\nnz_typo = 3"), "grid.nz_typo"),
    (_edited("nx = 80", 'nx = "80"'), "grid.nx"),
    (_edited("eps_s = 0.1", "eps_s = 0.63"), "inlet.eps_s"),
    (_edited("restitution = 0.95", "restitution = 1.2"), "material.restitution"),
    (_edited("restitution = 0.95", "restitution = 0.0"), "material.restitution"),
    (_edited("width = 0.12", "width = -0.12"), "geometry.width"),
    (_edited("nx = 80", "nx = 0"), "grid.nx"),
    (_edited("average_end = 10.0", "average_end = 12.0"), "time"),
    (_edited("gravity = [0.0, 0.0]", "gravity = 9.81"), "effects.gravity"),
    (_edited("conduction = true", "conduction = 1"), "effects.conduction"),
    (_edited('velocity = "no-slip"', 'velocity = "sticky"'), "walls.velocity"),
    (_edited("linear_tolerance = 1.0e-6", "linear_tolerance = 1.5"), "solver.linear_tolerance"),
    (_edited("max_sweeps = 8", 'max_sweeps = 8\ncorrection = "piso"'), "solver.correction"),
    (_edited("[inlet]", "[inlet]\n"), None),
    ("[grid\nnx=1", "not valid TOML"),
]


@pytest.mark.parametrize("text,key", BAD)
def test_bad_scene_names_file_and_key(text, key):
    if key is None:  # a harmless edit stays valid
        parse_scene(text, origin="my.toml")
        return
    with pytest.raises(BadInput) as caught:
        parse_scene(text, origin="my.toml")
    message = str(caught.value)
    assert message.startswith("my.toml: ") and key in message and "\n" not in message


def test_missing_table_and_unknown_scene():
    with pytest.raises(BadInput, match="missing table \\[inlet\\]"):
        without_inlet = re.sub(r"\[inlet\].*?(?=\[walls\])", "", PIPE_TEXT, flags=re.S)
        parse_scene(without_inlet, origin="x.toml")
    with pytest.raises(BadInput, match="unknown scene"):
        load_scene("no_such_scene")
