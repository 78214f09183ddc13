"""The PINN methods of :class:`pinn.recipes.Preset`: each off changes nothing, each on
against a value worked out by hand or by an independent route (autograd)."""

from __future__ import annotations

import copy
import dataclasses
import math
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from _problems import small_problem
from cfd.scene import load_scene
from pinn import finish, jets, losses, network, recipes, training, weighting
from pinn.losses import TrainingProblem
from pinn.network import GranularPINN
from pinn.recipes import PRESETS, Budget, Preset
from pinn.residuals import autograd_residuals, jet_residuals, residual_scales
from pinn.training import build_model, train
from pinn.weighting import GradientNormBalance

SCENE = load_scene("pipe")


def small_model(preset: Preset, problem: TrainingProblem, seed: int = 0) -> GranularPINN:
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(seed), hidden_layers=2,
                                   hidden_width=16, **training.network_options(preset)).double()
    return model


def run(preset: Preset, monkeypatch, iterations: int = 30, seed: int = 2, problem=None, **train_kwargs):
    monkeypatch.setitem(PRESETS, preset.name, preset)
    budget = Budget("test", preset.name, iterations=iterations, checkpoint_every=10, monitor_seconds=1e9,
                    log_every=1)
    problem = problem or small_problem()
    model = small_model(preset, problem).to(problem.collocation.dtype)
    result = train(model, problem, budget, seed=seed, progress=False, **train_kwargs)
    return model, result


#: The fast recipe shortened so that 30 steps reach the physics and the polish.
BASE = dataclasses.replace(PRESETS["fast"], name="base", data_warmup=6, warmup=3, batch_size=64)


def same_weights(a: GranularPINN, b: GranularPINN) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def trains_otherwise(preset: Preset, monkeypatch, *others: GranularPINN) -> GranularPINN:
    """``preset``'s weights after :func:`run`, asserted to differ from each of ``others``
    with a finite loss at every logged step."""
    model, result = run(preset, monkeypatch)
    assert not any(same_weights(model, other) for other in others)
    assert all(np.isfinite(result.state["history"]["log"]["loss"]))
    return model


def resumes_exactly(preset: Preset, monkeypatch, straight: GranularPINN, stop_after: int) -> bool:
    """Stopped after ``stop_after`` of 30 steps and resumed from its last checkpoint into
    differently initialised weights, the run ends on ``straight``'s weights bit for bit."""
    saved = []
    run(preset, monkeypatch, stop_after=stop_after, checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    problem = small_problem()
    resumed = small_model(preset, problem, seed=9)
    budget = Budget("test", preset.name, iterations=30, checkpoint_every=10, monitor_seconds=1e9, log_every=1)
    train(resumed, problem, budget, seed=2, state=saved[-1], progress=False)
    return same_weights(straight, resumed)


# -- off changes nothing ------------------------------------------------------------------
def test_the_papers_preset_has_every_method_off():
    paper = PRESETS["paper"]
    assert paper == Preset("paper", 1e-4)
    for preset in (paper, PRESETS["fast"]):
        assert (preset.loss_balance, preset.mirror, preset.polish_dtype, preset.polish_iterations, preset.optimizer,
                preset.residual_scaling, preset.walls, preset.data_discrepancy) == \
            ("sigmoid", False, None, 0, "adam", "global", False, False)


@pytest.mark.parametrize("idle", [
    {"balance_every": 7, "balance_alpha": 0.5},       # settings of a balance that is off
    {"polish_resample": 3},                          # resampling a polish that does not run
    {"polish_dtype": "float64"},                     # precision of a polish that does not run
    {"soap_precondition_every": 3},                  # SOAP's setting, with Adam
    {"discrepancy_every": 3, "discrepancy_band": 2.0},  # the discrepancy rule's, on exact probes
    {"mirror_form": "even"},                         # the form of a mirror that is off
])
def test_settings_of_a_method_that_is_off_change_nothing(monkeypatch, idle):
    reference, _ = run(BASE, monkeypatch)
    other, result = run(dataclasses.replace(BASE, name="idle", **idle), monkeypatch)
    assert same_weights(reference, other)
    assert not any(key.startswith("lambda_") for key in result.state["history"]["log"])
    assert "weighting" not in result.state


def test_the_paper_network_is_unchanged_when_the_options_are_off():
    """Default options: the SPEC section 4 outputs, computed here from the
    pre-activations by the formulas themselves, bit for bit; no extra buffers."""
    default = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(4)).double()
    explicit = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(4), mirror=False).double()
    assert list(default.state_dict()) == list(explicit.state_dict())
    assert list(default.state_dict()) == ["input_scale", "input_offset"] + [
        f"layers.{i}.{kind}" for i in range(6) for kind in ("weight", "bias")]
    points = torch.tensor([[0.01, 0.2], [-0.05, 0.7]], dtype=torch.float64)
    a = default.preactivations(points)
    fields = explicit(points)
    assert torch.equal(fields.u_x, a[:, 0]) and torch.equal(fields.u_z, a[:, 1])
    assert torch.equal(fields.eps_s, 0.63 * torch.sigmoid(a[:, 2].clamp(-15.0, 15.0)))
    assert torch.equal(fields.theta_s, F.softplus(a[:, 3].clamp(min=-30.0)))


# -- exp jets ---------------------------------------------------------------------------
def test_exp_jet_derivatives_equal_autograd():
    """f = exp(x^2 z + 3 z): the jet's first and second derivatives against nested autograd."""
    points = torch.tensor([[0.3, -0.2], [-0.7, 0.5], [1.1, 0.1]], dtype=torch.float64, requires_grad=True)
    unit = torch.ones(2, dtype=torch.float64)
    coordinates = jets.coordinate_jets(points.detach(), unit, torch.zeros(2, dtype=torch.float64))
    x, z = coordinates[:, 0], coordinates[:, 1]
    jet = jets.exp(x * x * z + 3.0 * z)

    plain = torch.exp(points[:, 0] ** 2 * points[:, 1] + 3.0 * points[:, 1])
    (first,) = torch.autograd.grad(plain.sum(), points, create_graph=True)
    (second_x,) = torch.autograd.grad(first[:, 0].sum(), points, retain_graph=True)
    (second_z,) = torch.autograd.grad(first[:, 1].sum(), points)
    expected = [plain, first[:, 0], first[:, 1], second_x[:, 0], second_x[:, 1], second_z[:, 1]]
    for part, value in zip(jet.parts, expected):
        assert torch.allclose(part, value.detach(), rtol=1e-13, atol=0.0)
    assert torch.equal(jets.exp(points.detach()), torch.exp(points.detach()))


# -- the network options -------------------------------------------------------------------
@pytest.mark.parametrize("options", [{}, {"mirror": True}, {"mirror": True, "mirror_form": "even"}])
def test_jet_residuals_equal_autograd_residuals_with_the_options(options):
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(3), **options).double()
    points = torch.tensor([[0.01, 0.2], [-0.03, 0.7], [0.05, 0.05]], dtype=torch.float64)
    by_jets, by_autograd = jet_residuals(model, points, SCENE), autograd_residuals(model, points, SCENE)
    for name in by_jets:
        assert torch.allclose(by_jets[name], by_autograd[name], rtol=1e-10, atol=1e-12), name


# -- mirror symmetry ----------------------------------------------------------------------
@pytest.mark.parametrize("form", ["average", "even"])
def test_mirror_makes_u_x_odd_and_the_rest_even_to_rounding(form):
    """Symmetric by construction, to the rounding of one batch row against another: a
    CPU's matrix kernels may round the same input differently at another row of the
    batch (on an AMD EPYC: values by up to 1.3e-16, x-derivatives of order 0.5 by
    2.4e-15), so not always bit for bit. A lost symmetry shows at 1e-2."""
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(5), mirror=True,
                                   mirror_form=form).double()
    points = torch.tensor([[0.013, 0.2], [0.041, 0.7], [0.0, 0.3]], dtype=torch.float64)
    mirrored = points * torch.tensor([-1.0, 1.0], dtype=torch.float64)
    here, there = model(points), model(mirrored)
    assert float(here.u_x[:2].abs().min()) > 1e-4  # u_x is not zero off the axis...
    assert torch.allclose(here.u_x, -there.u_x, rtol=0.0, atol=1e-14)
    assert abs(float(here.u_x[2])) <= 1e-14  # ...and odd: zero on the axis
    for name in ("u_z", "eps_s", "theta_s"):
        assert torch.allclose(getattr(here, name), getattr(there, name), rtol=1e-12, atol=1e-14)
    jets_here, jets_there = model.forward_jets(points), model.forward_jets(mirrored)
    # d/dx flips the parity: u_z,x odd, u_x,x even; d/dz keeps it
    assert torch.allclose(jets_here.u_z.parts[1], -jets_there.u_z.parts[1], rtol=1e-12, atol=1e-13)
    assert torch.allclose(jets_here.u_x.parts[1], jets_there.u_x.parts[1], rtol=1e-12, atol=1e-13)
    assert torch.allclose(jets_here.u_x.parts[2], -jets_there.u_x.parts[2], rtol=1e-12, atol=1e-13)


def test_mirror_is_the_average_of_the_network_and_its_reflection():
    """The symmetrised pre-activations are (N(x) + P N(-x)) / 2 of the same weights
    without the mirror, P = (-1, 1, 1, 1)."""
    plain = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(6)).double()
    mirror = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(6), mirror=True).double()
    points = torch.tensor([[0.02, 0.4], [-0.05, 0.1]], dtype=torch.float64)
    flipped = points * torch.tensor([-1.0, 1.0], dtype=torch.float64)
    parity = torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    expected = 0.5 * (plain.preactivations(points) + parity * plain.preactivations(flipped))
    assert torch.allclose(mirror.preactivations(points), expected, rtol=1e-14, atol=1e-16)


def test_the_even_mirror_is_one_pass_of_the_plain_network_over_the_folded_input():
    """``mirror_form="even"``: the pre-activations are the plain network's (same weights)
    at (x_f, z), with x_f the point whose scaled s_x is 2 s_x^2 - 1, and u_x's times s_x,
    from a single network pass over the batch (not the two of the average)."""
    plain = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(6)).double()
    even = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(6), mirror=True,
                                  mirror_form="even").double()
    points = torch.tensor([[0.02, 0.4], [-0.05, 0.1], [0.0, 0.6]], dtype=torch.float64)
    scale = even.input_scale[0]  # 2 / W, as the network holds it
    s_x = points[:, 0] * scale
    folded = torch.stack([(2.0 * s_x ** 2 - 1.0) / scale, points[:, 1]], dim=1)
    expected = plain.preactivations(folded)
    expected[:, 0] *= s_x
    rows, plain_pass = [], even._network
    even._network = lambda hidden: rows.append(hidden.shape[0]) or plain_pass(hidden)
    assert torch.allclose(even.preactivations(points), expected, rtol=1e-13, atol=1e-15)  # x_f rounds
    assert rows == [3]
    with pytest.raises(ValueError, match="mirror form"):
        GranularPINN.for_scene(SCENE, mirror=True, mirror_form="odd")


def test_the_bench_times_the_mirror_form_it_is_given():
    """``pipeline bench pinn --mirror``: the parser's forms are the network's, and the
    JSON line names the form its three copies were built with."""
    from pipeline import bench, cli

    assert cli.BENCH_MIRRORS == ("off",) + network.MIRROR_FORMS
    figures = bench.measure(points=64, blocks=1, steps_per_block=1, compiled=False, mirror="even")
    assert figures["mirror"] == "even" and figures["jet_ms"] > 0.0 and figures["autograd_ms"] > 0.0


# -- gradient-norm balance ----------------------------------------------------------------
def test_gradient_norm_weights_on_a_toy_pair_by_hand():
    """L_a = 3 p0 + 4 p1 (|grad| = 5), L_b = p1 (|grad| = 1): lambda_hat = (6/5, 6).
    A second update with L_b = 2 p1 (|grad| = 2, lambda_hat = (7/5, 7/2)) averages with
    alpha = 0.9: (0.9 * 6/5 + 0.1 * 7/5, 0.9 * 6 + 0.1 * 7/2)."""
    p = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    balance = GradientNormBalance(("a", "b"), every=10, alpha=0.9)
    first = balance.update({"a": 3.0 * p[0] + 4.0 * p[1], "b": p[1]}, [p])
    assert first == pytest.approx({"a": 6.0 / 5.0, "b": 6.0})
    second = balance.update({"a": 3.0 * p[0] + 4.0 * p[1], "b": 2.0 * p[1]}, [p])
    assert second == pytest.approx({"a": 0.9 * 1.2 + 0.1 * 1.4, "b": 0.9 * 6.0 + 0.1 * 3.5})
    total = balance.total({"a": torch.tensor(1.0), "b": torch.tensor(2.0)})
    assert float(total) == pytest.approx(second["a"] + 2.0 * second["b"])
    assert p.grad is None  # the weights take no gradient and leave none behind
    assert balance.due(20, start=0) and not balance.due(25, start=0)


def test_gradient_norm_balance_keeps_the_weight_of_a_term_without_gradient():
    p = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    balance = GradientNormBalance(("a", "b"), every=1)
    weights = balance.update({"a": 2.0 * p[0], "b": 0.0 * p[0]}, [p])
    assert weights == {"a": 1.0, "b": 1.0}  # no estimate for b: the start weight, a = 2 / 2


def test_gradient_norm_training_records_weights_and_resumes_exactly(monkeypatch):
    preset = dataclasses.replace(BASE, name="balanced", loss_balance="gradient_norm", balance_every=5)
    straight, result = run(preset, monkeypatch)
    log = result.state["history"]["log"]
    lambdas = [key for key in log if key.startswith("lambda_")]
    assert len(lambdas) == 8 and all(len(log[key]) == len(log["step"]) for key in lambdas)
    assert all(math.isnan(value) for value in log["lambda_mass"][:5])  # warm-up: no weights yet
    assert all(value > 0.0 for value in log["lambda_mass"][6:])
    assert log["lambda_energy"][9] != log["lambda_energy"][12]  # re-estimated at step 11
    weights = result.state["weighting"]["weights"]
    # each weight is the sum of the norms over its own norm, so sum_i 1/lambda_i = 1 at an
    # estimate; the moving average keeps it near 1
    assert 0.5 < sum(1.0 / w for w in weights.values()) < 2.0

    assert resumes_exactly(preset, monkeypatch, straight, stop_after=17)


def test_gradient_norm_balance_needs_a_physics_step_before_the_polish(monkeypatch):
    preset = dataclasses.replace(BASE, name="no_room", loss_balance="gradient_norm", polish_iterations=24)
    with pytest.raises(ValueError, match="at least one Adam step"):
        run(preset, monkeypatch)


# -- float64 L-BFGS finish ----------------------------------------------------------------
def test_float64_polish_promotes_resamples_and_resumes_exactly(monkeypatch):
    preset = Preset("polish64", 2e-3, batch_size=128, polish_iterations=12, polish_dtype="float64",
                    polish_resample=5)
    problem = small_problem().to(torch.float32)
    draws = []
    original = torch.randperm

    def recording(*args, **kwargs):
        draws.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(torch, "randperm", recording)
    straight, result = run(preset, monkeypatch, problem=problem)
    monkeypatch.setattr(torch, "randperm", original)
    assert len(draws) == 3  # at polish steps 18, 23, 28
    assert next(straight.parameters()).dtype == torch.float64
    log = result.state["history"]["log"]
    assert log["learning_rate"][18] == 1.0 and log["learning_rate"][17] != 1.0
    assert log["loss"][-1] < log["loss"][18]

    saved = []
    run(preset, monkeypatch, problem=problem, stop_after=25, checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    assert saved[-1]["model"]["layers.0.weight"].dtype == torch.float64
    resumed = small_model(preset, problem, seed=5).float()
    budget = Budget("test", preset.name, iterations=30, checkpoint_every=10, monitor_seconds=1e9, log_every=1)
    train(resumed, problem, budget, seed=2, state=saved[-1], progress=False)
    assert same_weights(straight, resumed)
    # the prediction runs in the weights' precision from float32 points
    values = training.predict(straight, problem.collocation[:5])
    assert values["u_z"].dtype == np.float64


def test_the_gauss_newton_finish_lowers_the_loss_on_its_points_and_resumes_exactly(monkeypatch):
    """Levenberg-Marquardt steps in place of L-BFGS over the last 6 of 30 steps: another
    trajectory, every finish step's loss below the one before it (a step is taken only
    when it lowers the loss, and the draw is fixed), and a checkpoint inside the finish
    carries its damping, so a resumed run ends on the straight run's weights bit for bit."""
    preset = Preset("lm64", 2e-3, batch_size=48, polish_iterations=6, polish_dtype="float64",
                    polish_method="gauss_newton")
    lbfgs = dataclasses.replace(preset, name="lbfgs64", polish_method="lbfgs")
    problem = small_problem(probes=12)
    other, _ = run(lbfgs, monkeypatch, problem=problem)
    straight, result = run(preset, monkeypatch, problem=problem)
    assert not same_weights(other, straight)
    finish = result.state["history"]["log"]["loss"][24:]
    assert all(after <= before for before, after in zip(finish, finish[1:])) and finish[-1] < finish[0]

    saved = []
    run(preset, monkeypatch, problem=problem, stop_after=27, checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    assert "damping" in saved[-1]["polish_optimizer"]
    resumed = small_model(preset, problem, seed=5)
    budget = Budget("test", preset.name, iterations=30, checkpoint_every=3, monitor_seconds=1e9, log_every=1)
    train(resumed, problem, budget, seed=2, state=saved[-1], progress=False)
    assert same_weights(straight, resumed)


def test_the_gauss_newton_finish_is_recorded_only_when_on_and_refuses_other_weightings(monkeypatch):
    off = dataclasses.replace(recipes.BUDGETS["default"], name="t-off")
    assert "polish_method" not in off.settings()["preset"]
    for changes in ({"loss_balance": "gradient_norm"}, {"data_discrepancy": True}):
        bad = dataclasses.replace(BASE, name="bad", polish_iterations=3, polish_method="gauss_newton", **changes)
        with pytest.raises(ValueError, match="Gauss-Newton finish"):
            run(bad, monkeypatch)


def test_variant_presets_are_fast_with_one_method_on():
    for method, changes in recipes.METHOD_VARIANTS.items():
        variant = PRESETS[f"fast+{method}"]
        assert dataclasses.replace(variant, name="fast", **{k: getattr(PRESETS["fast"], k) for k in changes}) \
            == PRESETS["fast"]
        assert recipes.BUDGETS[f"default+{method}"].preset == f"fast+{method}"


def test_a_recorded_preset_gives_back_its_network_options():
    """What Budget.settings records (fields at their defaults dropped) and what older
    runs recorded (no such fields at all) rebuild the network the preset trained."""
    record = recipes.BUDGETS["default+mirror"].settings()["preset"]
    assert training.recorded_network_options(record) == training.network_options(PRESETS["fast+mirror"])
    even = dataclasses.replace(PRESETS["fast+mirror"], mirror_form="even")
    assert training.recorded_network_options(dataclasses.asdict(even)) == {"mirror": True, "mirror_form": "even"}
    paper = training.network_options(PRESETS["paper"])
    assert training.recorded_network_options({}) == paper == {"mirror": False, "mirror_form": "average"}


def test_a_saved_model_comes_back_with_its_output_options(tmp_path):
    """model.h5 records the preset; load_model rebuilds the mirror and its form."""
    from pipeline import train_stage

    preset = dataclasses.replace(PRESETS["fast+mirror"], mirror_form="even")
    model = build_model(SCENE, preset, generator=torch.Generator().manual_seed(0))
    settings = {"preset": dataclasses.asdict(preset)}
    path = train_stage.write_checkpoint({"model": model.state_dict()}, tmp_path / "model.h5", settings)
    loaded = train_stage.load_model(path, SCENE)
    assert loaded.mirror and loaded.mirror_form == "even"
    points = torch.tensor([[0.02, 0.3], [-0.04, 0.6]])
    with torch.no_grad():
        for a, b in zip(model(points), loaded(points)):
            assert torch.equal(a, b)


def test_polish_line_search_has_room_to_backtrack():
    """Rosenbrock from (-1.2, 1), one L-BFGS iteration per call as the polish runs it:
    the unit first step fails the Armijo test there, so with torch's default evaluation
    budget (one per iteration) the search returns t = 0 and nothing moves; the polish's
    budget reaches the minimum (1, 1) in 60 calls."""
    w = torch.nn.Parameter(torch.tensor([-1.2, 1.0], dtype=torch.float64))
    holder = torch.nn.Module()
    holder.w = w
    polisher = finish._make_polisher(holder, Preset("polish", 1.0))

    def closure():
        polisher.zero_grad()
        value = (1.0 - w[0]) ** 2 + 100.0 * (w[1] - w[0] ** 2) ** 2
        value.backward()
        return value

    for _ in range(60):
        polisher.step(closure)
    assert w.detach().tolist() == pytest.approx([1.0, 1.0], abs=1e-3)


# -- SOAP -------------------------------------------------------------------------------
def test_soap_follows_the_schedule_lowers_the_loss_and_resumes_exactly(monkeypatch):
    """SOAP (pytorch_optimizer) in place of Adam: another trajectory, the preset's
    learning rate at every step, the loss down, and a checkpoint that carries its
    preconditioner so that a resumed run ends on the same weights bit for bit."""
    preset = dataclasses.replace(BASE, name="soap", optimizer="soap", soap_precondition_every=4)
    adam, _ = run(BASE, monkeypatch)
    straight, result = run(preset, monkeypatch)
    assert not same_weights(adam, straight)
    log = result.state["history"]["log"]
    assert log["learning_rate"][20] == pytest.approx(preset.learning_rate_at(20, 30))
    assert log["loss"][-1] < log["loss"][6]

    assert resumes_exactly(preset, monkeypatch, straight, stop_after=17)


def test_an_unknown_optimizer_is_named():
    problem = small_problem()
    preset = dataclasses.replace(BASE, name="odd", optimizer="sgd")
    with pytest.raises(ValueError, match="unknown optimizer 'sgd'"):
        training.make_optimizer(small_model(preset, problem), preset)


# -- the record of the settings --------------------------------------------------------------
def test_methods_added_later_are_recorded_only_when_set():
    """A run of a preset with every later method off keeps the key it had before they
    existed; one with a method on records it."""
    fast = dataclasses.replace(recipes.BUDGETS["default"], preset="fast")
    assert not set(recipes.RECORDED_WHEN_SET) & set(fast.settings()["preset"])
    for method in recipes.METHOD_VARIANTS:
        recorded = recipes.BUDGETS[f"default+{method}"].settings()["preset"]
        assert all(recorded[key] == value for key, value in recipes.METHOD_VARIANTS[method].items())


def test_temperature_residual_scaling_by_hand():
    """Two points whose network temperatures are 0.4 and 0.004 (a hot and a cold layer):
    sigma = Theta + 0.1 rms(Theta) = 0.4282850, 0.0322850; w = mean(sigma^2) / sigma^2 =
    0.5028414, 88.48671 (the numbers of the local scaling, since Theta is in proportion to
    its sizes); energy residuals of 10 % of 1 and 0.01 S become 0.0709113 S and
    0.00940674 S: the cold point weighs 0.018 of the hot one, not 1e-4. The other
    equations are what the residual function gave."""
    scene = load_scene("pipe_tiny")
    scale = residual_scales(scene)

    class Cold:
        def __call__(self, points):
            return types.SimpleNamespace(theta_s=torch.tensor([0.4, 0.004]))

    def residuals(model, points, scene, *, terms=False):
        return {"mass": torch.tensor([0.3, 0.2]), "momentum_x": torch.tensor([1.0, 2.0]),
                "momentum_z": torch.tensor([-1.0, 0.5]), "energy": torch.tensor([0.1, 0.001]) * scale["energy"]}

    scaled = losses.energy_scaled(residuals)(Cold(), None, scene)
    assert np.allclose((scaled["energy"] / scale["energy"]).numpy(), [0.0709113, 0.00940674], rtol=1e-5)
    assert torch.equal(scaled["mass"], torch.tensor([0.3, 0.2]))
    assert torch.equal(scaled["momentum_z"], torch.tensor([-1.0, 0.5]))


def test_energy_residual_scalings_change_the_training(monkeypatch):
    """Through train(): the temperature scaling gives another trajectory than the global
    scale, with finite losses; the method ``thetares`` names it."""
    plain, _ = run(BASE, monkeypatch)
    trains_otherwise(dataclasses.replace(BASE, name="thermal", residual_scaling="temperature"), monkeypatch, plain)
    assert recipes.variant_preset("fast", ("thetares",)).residual_scaling == "temperature"


def test_the_temperature_residual_scaling_is_recorded_in_the_settings():
    """The budget's settings name the scaling where it is on (runs without keep their keys)."""
    budget = recipes.BUDGETS["default+thetares"]
    assert budget.settings()["preset"]["residual_scaling"] == "temperature"
    assert "residual_scaling" not in dataclasses.replace(budget, preset="fast").settings()["preset"]


def test_wall_conditions_change_the_training_and_are_met_closer(monkeypatch):
    """``walls``: the scene's no-slip, adiabatic walls as residuals. Off, the training is
    the recipe's (the method-off tests); on, another trajectory, whose network meets the
    no-slip condition closer than the same steps without it."""
    from pinn.residuals import jet_wall_residuals

    plain, _ = run(BASE, monkeypatch)
    walled = trains_otherwise(dataclasses.replace(BASE, name="walls", walls=True), monkeypatch, plain)
    problem = small_problem().with_walls()

    def wall_misfit(model):
        with torch.no_grad():
            return float((jet_wall_residuals(model, problem.wall_points, SCENE)["momentum_z"] ** 2).mean())

    assert wall_misfit(walled) < 0.97 * wall_misfit(plain)


def test_the_wall_conditions_join_the_loss_of_the_equation_they_close():
    """Each wall residual adds the mean of its squares to its equation's term; the
    continuity and data terms are untouched."""
    from pinn.residuals import jet_wall_residuals

    problem = small_problem()
    model = small_model(BASE, problem).double()
    points = problem.collocation[:32]
    with torch.no_grad():
        plain = losses.loss_terms(model, problem, points)
        walled = losses.loss_terms(model, problem.with_walls(), points)
        wall = jet_wall_residuals(model, problem.with_walls().wall_points, SCENE)
    for equation in ("momentum_x", "momentum_z", "energy"):
        added = float(walled[f"loss_{equation}"] - plain[f"loss_{equation}"])
        assert added > 0.0 and math.isclose(added, float((wall[equation] ** 2).mean()), rel_tol=1e-9)
    for name in ("loss_mass", "loss_data"):
        assert torch.equal(walled[name], plain[name])


def test_the_wall_points_follow_the_problem_precision():
    problem = small_problem().with_walls()
    assert problem.wall_points.shape == (2 * SCENE.grid.nz, 2)
    assert set(np.abs(problem.wall_points[:, 0].numpy())) == {0.5 * SCENE.geometry.width}
    assert problem.to(torch.float32).wall_points.dtype == torch.float32
    assert small_problem().to(torch.float32).wall_points is None


def test_an_unknown_residual_scaling_is_named(monkeypatch):
    with pytest.raises(ValueError, match="unknown residual scaling 'pointwise'"):
        run(dataclasses.replace(BASE, name="bad", residual_scaling="pointwise"), monkeypatch)


# -- the discrepancy principle for noisy probes --------------------------------------------
def noisy_problem(noise: float = 0.05, probes: int = 40, seed: int = 0) -> tuple[TrainingProblem, np.ndarray]:
    """:func:`small_problem` with its probe values drawn as the sampler draws noisy ones,
    m = t (1 + R xi); also the true values."""
    exact = small_problem(probes=probes)
    truth = exact.probe_values.numpy()
    rng = np.random.default_rng(seed + 1)
    measured = truth * (1.0 + noise * rng.standard_normal(truth.shape))
    measured[:, 3] = np.abs(measured[:, 3])
    problem = TrainingProblem.from_arrays(SCENE, exact.collocation.numpy(), exact.probe_points.numpy(), measured,
                                          dtype=torch.float64, probe_noise=noise)
    return problem, truth


def test_the_noise_floors_are_what_the_true_field_reads_against_noisy_probes():
    problem, truth = noisy_problem(probes=20000)

    def true_field(points):
        return network.Fields(*(torch.as_tensor(truth[:, k]) for k in range(4)))

    read = losses.data_losses(true_field, problem)
    floors = losses.noise_floors(problem)
    for name, floor in floors.items():
        if name == "loss_data_u_x":       # u_x is 0 in this field: exact, and so is its floor
            assert floor == 0.0 and float(read[name]) == 0.0
        else:
            assert float(read[name]) == pytest.approx(floor, rel=0.05)
    assert set(losses.noise_floors(small_problem()).values()) == {0.0}


def test_the_floor_spreads_are_the_scatter_of_the_true_fields_misfit_over_noise_draws():
    exact = small_problem(probes=400)
    truth = exact.probe_values.numpy()

    def true_field(points):
        return network.Fields(*(torch.as_tensor(truth[:, k]) for k in range(4)))

    reads, spreads = {name: [] for name in losses.DATA_TERMS}, []
    rng = np.random.default_rng(3)
    for _ in range(400):
        measured = truth * (1.0 + 0.05 * rng.standard_normal(truth.shape))
        problem = TrainingProblem.from_arrays(SCENE, exact.collocation.numpy(), exact.probe_points.numpy(),
                                              measured, dtype=torch.float64, probe_noise=0.05)
        read = losses.data_losses(true_field, problem)
        for name in reads:
            reads[name].append(float(read[name]))
        spreads.append(losses.noise_floor_spreads(problem))
    for name in ("loss_data_u_z", "loss_data_eps_s", "loss_data_theta_s"):
        scatter = np.std(reads[name]) / np.mean(reads[name])
        assert np.mean([spread[name] for spread in spreads]) == pytest.approx(scatter, rel=0.15)
    assert spreads[0]["loss_data_u_x"] == 0.0          # u_x is 0 in this field
    # one probe carries a term alone: its xi^2 scatters by sqrt(2)
    assert losses.noise_floor_spreads(small_problem(probes=1))["loss_data_u_z"] == pytest.approx(np.sqrt(2.0))


def test_a_discrepancy_band_holds_a_factor_inside_it_and_is_the_plain_rule_at_zero():
    from pinn.weighting import DiscrepancyControl

    floors = {"inside": 1.0, "below": 1.0, "above": 1.0}
    terms = {"inside": torch.tensor(0.85), "below": torch.tensor(0.4), "above": torch.tensor(2.0)}
    banded = DiscrepancyControl(floors, every=1, alpha=0.0, bands={"inside": 0.2, "below": 0.2, "above": 0.2})
    plain = DiscrepancyControl(floors, every=1, alpha=0.0)
    for _ in range(3):
        banded.observe(terms)
        plain.observe(terms)
    # 0.85 lies in [0.8, 1.2]: held; 0.4 is moved towards 0.8, not towards 1
    assert banded.factors["inside"] == 1.0 and plain.factors["inside"] == pytest.approx(0.85 ** 1.5)
    assert banded.factors["below"] == pytest.approx(0.5 ** 1.5)
    assert plain.factors["below"] == pytest.approx(0.4 ** 1.5) and banded.factors["above"] == 1.0
    zero = DiscrepancyControl(floors, every=1, alpha=0.0, bands={name: 0.0 for name in floors})
    for _ in range(3):
        zero.observe(terms)
    assert zero.factors == plain.factors
    with pytest.raises(ValueError, match="bands"):
        DiscrepancyControl(floors, bands={"elsewhere": 0.1})
    # the preset's band is in standard errors of each floor's own scatter
    problem, _ = noisy_problem()
    preset = dataclasses.replace(BASE, name="banded", data_discrepancy=True, discrepancy_band=2.0)
    chosen = weighting.make_weighting(preset, small_model(preset, problem), problem, total=30)
    spreads = losses.noise_floor_spreads(problem)
    assert chosen.control.bands == {name: pytest.approx(2.0 * spreads[name]) for name in spreads}


def test_the_discrepancy_control_lowers_a_term_that_fits_below_its_noise():
    from pinn.weighting import DiscrepancyControl

    control = DiscrepancyControl({"below": 1.0, "above": 1.0, "exact": 0.0}, every=4, alpha=0.5)
    terms = {"below": torch.tensor(0.25), "above": torch.tensor(4.0), "exact": torch.tensor(1e-9)}
    for _ in range(4):
        control.observe(terms)
    assert control.factors == {"below": pytest.approx(0.5), "above": 1.0, "exact": 1.0}
    for _ in range(4 * 20):
        control.observe(terms)
    assert control.factors["below"] == pytest.approx(1e-3)    # held at the smallest factor
    total = control.total(terms)
    assert float(total) == pytest.approx(1e-3 * 0.25 + 4.0 + 1e-9)
    with pytest.raises(ValueError, match="noise floors"):
        DiscrepancyControl({"a": -1.0})


def test_discrepancy_training_is_the_recipe_on_exact_probes_and_lowers_noisy_weights(monkeypatch):
    preset = dataclasses.replace(BASE, name="discrepancy", data_discrepancy=True, discrepancy_every=5)
    reference, _ = run(BASE, monkeypatch)
    exact, result = run(preset, monkeypatch)
    assert same_weights(reference, exact) and "weighting" not in result.state
    problem, _ = noisy_problem()
    straight, result = run(preset, monkeypatch, problem=problem)
    log = result.state["history"]["log"]
    factors = [key for key in log if key.startswith("discrepancy_")]
    assert sorted(factors) == ["discrepancy_eps_s", "discrepancy_theta_s", "discrepancy_u_x", "discrepancy_u_z"]
    assert all(0.0 < value <= 1.0 for key in factors for value in log[key])
    assert result.state["weighting"]["seen"] > 0
    # the same noisy run stopped and resumed from its last checkpoint ends on the same weights
    saved = []
    run(preset, monkeypatch, problem=problem, stop_after=17, checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    resumed = small_model(preset, problem, seed=9)
    budget = Budget("test", preset.name, iterations=30, checkpoint_every=10, monitor_seconds=1e9, log_every=1)
    train(resumed, problem, budget, seed=2, state=saved[-1], progress=False)
    assert same_weights(straight, resumed)
    with pytest.raises(ValueError, match="does not combine"):
        run(dataclasses.replace(preset, loss_balance="gradient_norm"), monkeypatch, problem=problem)


def rows_problem(heights=(0.1, 0.7), x=np.linspace(-0.05, 0.05, 5), collocation: int = 300) -> TrainingProblem:
    """Probes in rows at ``heights`` (the same x in each), values linear in z and even in x;
    collocation at the cell centres of a coarse grid whose rows include the heights."""
    xx, zz = (grid.ravel() for grid in np.meshgrid(x, heights))
    core = 1.0 - (xx / 0.06) ** 2
    values = np.stack([np.zeros_like(xx), (1.0 + zz) * core, 0.1 + 0.2 * zz * core, 1e-3 + 0.05 * (1.0 - core)],
                      axis=1)
    rng = np.random.default_rng(0)
    rows = np.array([0.1, 0.3, 0.5, 0.7, 0.8])
    points = np.stack([rng.uniform(-0.06, 0.06, collocation), rng.choice(rows, collocation)], axis=1)
    return TrainingProblem.from_arrays(SCENE, points, np.stack([xx, zz], axis=1), values, dtype=torch.float64)


# -- the budgets' own preset for noisy probes ------------------------------------------------
def test_a_budgets_noisy_preset_trains_noisy_probes_only(monkeypatch):
    """``noisy_preset`` is what trains probes that state their noise; probes without noise
    train the budget's preset bit for bit, under the key a budget without it records."""
    noisy = dataclasses.replace(BASE, name="base+discrepancy", data_discrepancy=True, discrepancy_every=5)
    monkeypatch.setitem(PRESETS, BASE.name, BASE)
    monkeypatch.setitem(PRESETS, noisy.name, noisy)
    both = Budget("test", BASE.name, iterations=30, checkpoint_every=10, monitor_seconds=1e9, log_every=1,
                  noisy_preset=noisy.name)
    plain = dataclasses.replace(both, noisy_preset=None)
    assert both.for_probes(0.0).settings() == plain.settings() and "noisy_preset" not in plain.settings()["budget"]
    assert both.for_probes(0.05).settings()["preset"]["data_discrepancy"]
    assert both.for_probes(0.05).for_probes(0.0).preset == noisy.name       # applied once
    assert "noisy_preset" in both.settings()["budget"]

    def trained(budget, problem):
        model = small_model(BASE, problem)
        result = train(model, problem, budget, seed=2, progress=False)
        return model, result

    exact = small_problem()
    assert same_weights(trained(both, exact)[0], trained(plain, exact)[0])
    problem, _ = noisy_problem()
    with_noisy, result = trained(both, problem)
    assert "discrepancy_u_z" in result.state["history"]["log"] and result.state["weighting"]["seen"] > 0
    assert same_weights(with_noisy, trained(dataclasses.replace(plain, preset=noisy.name), problem)[0])
    assert "weighting" not in trained(plain, problem)[1].state        # the plain sigmoid weights


def test_the_budgets_train_noisy_probes_with_the_banded_rule_and_keep_their_recipe_otherwise():
    """Noisy probes get the banded discrepancy rule over the same recipe, less the
    temperature-scaled energy residual, which their own height split did not bear out."""
    for name in ("default", "long"):
        budget = recipes.BUDGETS[name]
        exact, noisy = budget.for_probes(0.0).settings(), budget.for_probes(0.05).settings()
        assert exact["budget"]["preset"] == recipes.RECIPE and "data_discrepancy" not in exact["preset"]
        assert exact["preset"]["residual_scaling"] == "temperature"
        assert noisy["budget"]["preset"] == recipes.NOISY_RECIPE
        assert noisy["preset"]["data_discrepancy"] and noisy["preset"]["discrepancy_band"] == 2.0
        assert "residual_scaling" not in noisy["preset"]
        assert {k: v for k, v in noisy["preset"].items() if not k.startswith("discrepancy_")
                and k not in ("data_discrepancy", "name")} == {k: v for k, v in exact["preset"].items()
                                                               if k not in ("name", "residual_scaling")}
    # a one-method budget and an ablation row train their own preset whatever the noise
    assert recipes.BUDGETS["default+soap"].for_probes(0.05).preset == "fast+soap"
    from experiments.ablation import register_budget

    row = recipes.BUDGETS[register_budget(("lbfgs64", "soap"), 100)]
    assert row.for_probes(0.05).preset == "fast+lbfgs64+soap"


def test_the_budgets_train_sparse_height_layouts_without_the_temperature_scaled_energy_residual():
    """Noise-free probes at fewer than SPARSE_HEIGHTS heights get the recipe less
    ``thetares`` (heights4's own held-out height disfavoured it on both splits); six
    heights or more, and scattered points, keep the recipe; noisy probes keep theirs
    whatever the layout; a one-method budget and an ablation row train their own preset."""
    assert recipes.SPARSE_HEIGHTS == 6
    for name in ("default", "long"):
        budget = recipes.BUDGETS[name]
        sparse = budget.for_probes(0.0, 4).settings()
        assert sparse["budget"]["preset"] == recipes.SPARSE_RECIPE == "fast+lbfgs64+soap"
        assert "residual_scaling" not in sparse["preset"] and "sparse_preset" not in sparse["budget"]
        assert {k: v for k, v in sparse["preset"].items() if k != "name"} == {
            k: v for k, v in budget.for_probes(0.0, 8).settings()["preset"].items()
            if k not in ("name", "residual_scaling")}
        assert budget.for_probes(0.0, 2).preset == recipes.SPARSE_RECIPE
        for heights in (6, 8, 640, None):
            assert budget.for_probes(0.0, heights).preset == recipes.RECIPE
        assert budget.for_probes(0.05, 2).preset == recipes.NOISY_RECIPE
        assert budget.for_probes(0.0, 4).for_probes(0.0, 8).preset == recipes.SPARSE_RECIPE  # applied once
    assert recipes.BUDGETS["default+soap"].for_probes(0.0, 2).preset == "fast+soap"
    from experiments.ablation import register_budget

    assert recipes.BUDGETS[register_budget(("soap",), 100)].for_probes(0.0, 4).preset == "fast+soap"


def test_the_training_counts_the_heights_of_the_probes_it_is_given(monkeypatch):
    """train() applies the rule itself to a budget that has not been applied: probes in
    two rows train the sparse preset, bit for bit as that preset named directly."""
    sparse = dataclasses.replace(BASE, name="sparsebase", learning_rate=1e-4)
    monkeypatch.setitem(PRESETS, BASE.name, BASE)
    monkeypatch.setitem(PRESETS, sparse.name, sparse)
    budget = Budget("test", BASE.name, iterations=12, checkpoint_every=10, monitor_seconds=1e9, log_every=1,
                    sparse_preset=sparse.name)
    problem = rows_problem()
    assert losses.probe_heights(problem.probe_points[:, 1]) == 2

    def trained(budget):
        model = small_model(BASE, problem)
        train(model, problem, budget, seed=2, progress=False)
        return model

    ruled = trained(budget)
    assert same_weights(ruled, trained(dataclasses.replace(budget, preset=sparse.name, sparse_preset=None)))
    assert not same_weights(ruled, trained(dataclasses.replace(budget, sparse_preset=None)))


COMMITTED_RUNS = sorted(path.parent for path in
                        (Path(__file__).resolve().parents[1] / "results").glob("*/*/reconstruction.nc"))


@pytest.mark.parametrize("directory", COMMITTED_RUNS, ids=lambda path: f"{path.parent.name}/{path.name}")
def test_the_committed_runs_were_trained_with_the_budget_their_probes_get_now(directory):
    """Every committed run records the budget and preset that the default budget gives
    its probes now (noise-free: the recipe, under the key it had before noisy probes had
    their own; noisy: the banded discrepancy rule), so that no result in ``results/`` is
    left from a recipe the code no longer trains."""
    import json

    from pipeline import io, train_stage

    recorded = json.loads(io.open_dataset(directory / "reconstruction.nc").attrs["settings_json"])
    now = train_stage.budget_for(recipes.BUDGETS["default"], directory / "probes.nc").settings()
    assert {"budget": recorded["budget"], "preset": recorded["preset"]} == now


