"""A smooth synthetic field in the SPEC section 6 form, for the pipeline's tests.

Shaped like the paper's flow (a fast, dense core, a hot dilute wall layer, a radial
velocity that dies out past the inlet section) on the pipe_tiny grid (20 x 140 cell
centres), so every stage can run on it in a fraction of a second.
"""

from __future__ import annotations

import numpy as np

from cfd.scene import load_scene
from pipeline import io

SCENE = load_scene("pipe_tiny")


def synthetic_fields(x: np.ndarray, z: np.ndarray) -> dict[str, np.ndarray]:
    """u_x, u_z (m s-1), eps_s (1), theta_s (m2 s-2) on the (z, x) grid of x and z (m)."""
    grid_x, grid_z = np.meshgrid(x, z)
    across = grid_x / 0.06
    develop = 1.0 - np.exp(-grid_z / 0.15)
    return {
        "u_x": -0.05 * across * np.exp(-grid_z / 0.08) + 1e-4,
        "u_z": 1.88 * (1.0 - across ** 8) * (0.9 + 0.1 * develop) + 0.01,
        "eps_s": 0.1 + 0.4 * develop * np.exp(-(across / 0.5) ** 2) - 0.08 * across ** 2,
        "theta_s": 1e-4 + 5e-3 * across ** 6 * (0.3 + np.exp(-grid_z / 0.1)),
    }


def synthetic_reference(scene=SCENE, x=None, z=None):
    """The synthetic field as a contract Dataset with derived fields and scene attributes."""
    x = scene.x_centres if x is None else x
    z = scene.z_centres if z is None else z
    fields = io.add_derived(synthetic_fields(x, z), scene.material)
    return io.field_dataset(x, z, fields, title="synthetic reference", source="tests",
                            history="made by tests/_synthetic_fields.py",
                            attrs=io.scene_attributes(scene))


def perturbed(reference, relative: float = 0.02, seed: int = 0):
    """A fake reconstruction: the reference times (1 + relative noise), same attributes."""
    rng = np.random.default_rng(seed)
    scene_material = SCENE.material
    fields = {name: reference[name].values * (1.0 + relative * rng.standard_normal(reference[name].shape))
              for name in io.PRIMARY}
    fields["eps_s"] = fields["eps_s"].clip(0.0, 0.6)
    fields["theta_s"] = np.abs(fields["theta_s"])
    return io.field_dataset(reference.x.values, reference.z.values, io.add_derived(fields, scene_material),
                            title="fake reconstruction", source="tests", history="perturbed",
                            attrs={**{k: reference.attrs[k] for k in ("scene", "scene_toml", "scene_sha256")},
                                   "wall_s": 1.5, "iterations": 10})


def mfix_style(reference, x=None, z=None):
    """The reference as MFIX might write it, on another grid: bilinear regridding onto
    ``x``, ``z`` (default 16 x 100 cells over the same domain), dims (x, y) in that
    order, y decreasing, coordinates in cm, EP_G (gas fraction) instead of eps_s,
    U_S1 and V_S1 in cm s-1, THETA_M1 in cm2 s-2, derived fields dropped."""
    import xarray as xr

    if x is None:
        x = -0.06 + (np.arange(16) + 0.5) * 0.12 / 16
    if z is None:
        z = (np.arange(100) + 0.5) * 0.84 / 100
    regridded = reference[list(io.PRIMARY)].interp(x=x, z=z, kwargs={"fill_value": None})
    y_cm = z[::-1] * 100.0
    def var(name, scale, units, complement=False):
        values = regridded[name].values[::-1, :].T * scale
        if complement:
            values = 1.0 - values
        return (("x", "y"), values, {"units": units})
    return xr.Dataset(
        {"EP_G": var("eps_s", 1.0, "1", complement=True),
         "U_S1": var("u_x", 100.0, "cm/s"),
         "V_S1": var("u_z", 100.0, "cm s-1"),
         "THETA_M1": var("theta_s", 1e4, "cm^2/s^2")},
        coords={"x": ("x", x * 100.0, {"units": "cm"}), "y": ("y", y_cm, {"units": "cm"})},
        attrs={"title": "MFIX-style export", "source": "MFIX 23.1 (imitated by the tests)"},
    ), regridded


class FakeStages:
    """Stand-ins for the CFD and training stages: the synthetic field as the
    reference, a perturbed copy as the reconstruction, a model.h5 with a history.
    Counts the calls, and can be told to fail in training (an interruption)."""

    def __init__(self):
        self.cfd_calls = 0
        self.train_calls = 0
        self.train_seeds = []
        self.train_progress = []  # each training's progress flag (bar or log lines)
        self.checks = 0  # calls of the stages' own up-to-date checks
        self.interrupt_training = False
        self.interrupt_after = None  # or interrupt the training after this many calls
        self.steps = 10  # the steps each training records (the default budget's iterations for a full one)

    def run_cfd(self, scene, results, resume, progress):
        from pathlib import Path

        self.cfd_calls += 1
        path = Path(results) / "reference" / f"{scene.name}.nc"
        dataset = synthetic_reference(scene)
        dataset.attrs["fake_scene_sha256"] = scene.content_hash
        io.write_atomic(dataset, path)
        return path

    def cfd_is_up_to_date(self, scene, path):
        import netCDF4

        self.checks += 1
        with netCDF4.Dataset(path) as handle:
            return getattr(handle, "fake_scene_sha256", None) == scene.content_hash

    def _train_key(self, case, budget, seed=0, max_minutes=None):
        capped = {} if max_minutes is None else {"max_minutes": max_minutes}
        return io.settings_sha256(dict(reference=io.file_sha256(case.reference_path),
                                       probes=io.file_sha256(case.probes_path), budget=budget, seed=seed, **capped))

    def run_train(self, case, budget, device, resume, progress, seed=0, max_minutes=None):
        """A capped run (``max_minutes``) stops at half of ``self.steps`` and records its cap."""
        import h5py

        self.train_calls += 1
        self.train_seeds.append(seed)
        self.train_progress.append(progress)
        if self.interrupt_training or (self.interrupt_after is not None and self.train_calls > self.interrupt_after):
            raise KeyboardInterrupt
        reference = io.read_field(case.reference_path)
        reconstruction = perturbed(reference)
        reconstruction.attrs.update({"budget": budget, "fake_key": self._train_key(case, budget, seed, max_minutes),
                                     "iterations": self.steps if max_minutes is None else self.steps // 2})
        if max_minutes is not None:
            reconstruction.attrs["max_minutes"] = float(max_minutes)
        io.write_atomic(reconstruction, case.reconstruction_path)
        with h5py.File(case.model_path, "w") as handle:
            history = handle.create_group("history")
            iteration = np.arange(0, 200, 10)
            history["iteration"] = iteration
            history["wall_s"] = 0.01 * iteration
            history["loss_total"] = np.exp(-iteration / 100.0)
            history["loss_data"] = 0.5 * np.exp(-iteration / 80.0)
            history["w_data"] = 0.3 + 0.4 / (1.0 + np.exp(10.0 * (iteration / 200.0 - 0.5)))
            history["l2_u_z"] = 0.3 * np.exp(-iteration / 100.0)
        return case.reconstruction_path

    def training_key(self, case, budget, device, seed=0):
        return self._train_key(case, budget, seed)

    def trained_key(self, case):
        import netCDF4

        with netCDF4.Dataset(case.reconstruction_path) as handle:
            return getattr(handle, "fake_key", None)

    def train_is_up_to_date(self, case, budget, device, seed=0, max_minutes=None):
        import netCDF4

        self.checks += 1
        with netCDF4.Dataset(case.reconstruction_path) as handle:
            return getattr(handle, "fake_key", None) == self._train_key(case, budget, seed, max_minutes)

    def install(self, monkeypatch):
        from pipeline import stages

        monkeypatch.setattr(stages, "run_cfd", self.run_cfd)
        monkeypatch.setattr(stages, "cfd_is_up_to_date", self.cfd_is_up_to_date)
        monkeypatch.setattr(stages, "run_train", self.run_train)
        monkeypatch.setattr(stages, "train_is_up_to_date", self.train_is_up_to_date)
        monkeypatch.setattr(stages, "training_key", self.training_key)
        monkeypatch.setattr(stages, "trained_key", self.trained_key)
        return self


def keep_only_what_git_keeps_of_noisy_runs(case_dir):
    """Strip each noisy run under ``case_dir`` to what the repository keeps of it
    (``probes.nc`` and ``run.json``; see .gitignore), as a fresh clone has it."""
    import shutil
    from pathlib import Path

    runs = sorted(Path(case_dir).glob("*_noise*"))
    for run in runs:
        for path in run.iterdir():
            if path.name not in ("probes.nc", "run.json"):
                shutil.rmtree(path) if path.is_dir() else path.unlink()
    return runs
