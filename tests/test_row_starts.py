"""The row-start diagnostic's pseudo-probes (experiments.row_starts): the rows interpolated
linearly in z pass through the rows and reproduce any field linear in z between them;
layouts that are not rows are refused by name."""

import numpy as np
import pytest
import xarray as xr

from cfd.errors import BadInput
from experiments import row_starts

UNITS = {"x": "m", "z": "m", "u_x": "m s-1", "u_z": "m s-1", "eps_s": "1", "theta_s": "m2 s-2"}


def probes_at(x, z, values):
    dataset = xr.Dataset({name: ("probe", np.asarray(values[name], float)) for name in row_starts.NAMES},
                         coords={"x": ("probe", np.asarray(x, float)), "z": ("probe", np.asarray(z, float))},
                         attrs={"title": "test probes"})
    for name, units in UNITS.items():
        dataset[name].attrs["units"] = units
    return dataset


def linear_in_z(x, z):
    return {"u_x": 0.1 * x, "u_z": 1.0 + 2.0 * z, "eps_s": 0.05 + 0.01 * z + 0.2 * x ** 2,
            "theta_s": 0.3 - 0.1 * z}


def rows(heights, x=np.linspace(-0.05, 0.05, 6)):
    xx, zz = np.meshgrid(x, heights)
    order = np.random.default_rng(0).permutation(xx.size)  # the rows' points in no order
    xx, zz = xx.ravel()[order], zz.ravel()[order]
    return probes_at(xx, zz, linear_in_z(xx, zz))


def test_interpolated_rows_reproduce_a_field_linear_in_z_and_pass_through_the_rows():
    heights = np.array([0.01, 0.2, 0.8])
    grid_z = np.linspace(0.0, 0.84, 57)
    pseudo = row_starts.interpolated_rows(rows(heights), np.concatenate([grid_z, heights]))
    z, x = pseudo["z"].values, pseudo["x"].values
    assert z.min() == heights[0] and z.max() == heights[-1]
    assert np.unique(z).size == ((grid_z >= 0.01) & (grid_z <= 0.8)).sum() + 3
    truth = linear_in_z(x, z)
    for name in row_starts.NAMES:
        np.testing.assert_allclose(pseudo[name].values, truth[name], rtol=1e-12, atol=1e-14)
        assert pseudo[name].attrs["units"] == UNITS[name]


def test_between_two_rows_each_value_is_their_weighted_mean():
    x = np.array([-0.02, 0.0, 0.02])
    low = {"u_x": [0.0, 0.1, 0.0], "u_z": [1.0, 2.0, 1.0], "eps_s": [0.1, 0.2, 0.1], "theta_s": [0.5, 0.01, 0.5]}
    high = {"u_x": [0.0, 0.0, 0.0], "u_z": [0.0, 1.0, 0.0], "eps_s": [0.3, 0.2, 0.1], "theta_s": [0.1, 0.01, 0.3]}
    probes = probes_at(np.tile(x, 2), np.repeat([0.0, 1.0], 3),
                       {name: low[name] + high[name] for name in row_starts.NAMES})
    pseudo = row_starts.interpolated_rows(probes, np.array([0.25]))
    for name in row_starts.NAMES:
        np.testing.assert_allclose(pseudo[name].values, 0.75 * np.array(low[name]) + 0.25 * np.array(high[name]))


def test_layouts_that_are_not_rows_are_refused_by_name():
    rng = np.random.default_rng(1)
    x, z = rng.uniform(-0.05, 0.05, 40), rng.uniform(0.0, 0.8, 40)
    with pytest.raises(BadInput, match="same x positions"):
        row_starts.interpolated_rows(probes_at(x, z, linear_in_z(x, z)), np.linspace(0, 0.8, 10))
    with pytest.raises(BadInput, match="at least two probe rows"):
        row_starts.interpolated_rows(rows(np.array([0.3])), np.linspace(0, 0.8, 10))


def test_every_cell_is_a_probe_once():
    x, z = np.linspace(-0.05, 0.05, 4), np.linspace(0.01, 0.8, 7)
    field = xr.Dataset({name: (("z", "x"), np.add.outer(z, x) + k) for k, name in enumerate(row_starts.NAMES)},
                       coords={"x": x, "z": z})
    cells = row_starts.every_cell(field, rows(np.array([0.01, 0.8])))
    assert cells.sizes["probe"] == 28
    assert len(set(zip(cells["x"].values, cells["z"].values))) == 28
    np.testing.assert_allclose(cells["theta_s"].values, cells["z"].values + cells["x"].values + 3)
