"""The PINN methods of :class:`pinn.training.Preset`: each off changes nothing, each on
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

from cfd.scene import load_scene
from pinn import jets, network, training
from pinn.network import GranularPINN
from pinn.residuals import autograd_residuals, jet_residuals, residual_scales
from pinn.training import PRESETS, Budget, Preset, TrainingProblem, build_model, train
from pinn.weighting import GradientNormBalance

SCENE = load_scene("pipe")


def small_problem(seed: int = 0, collocation: int = 300, probes: int = 40) -> TrainingProblem:
    rng = np.random.default_rng(seed)

    def uniform(n):
        return np.stack([rng.uniform(-0.06, 0.06, n), rng.uniform(0.0, 0.84, n)], axis=1)

    points = uniform(probes)
    core = 1.0 - (points[:, 0] / 0.06) ** 2
    values = np.stack([np.zeros(probes), 2.0 * core, 0.1 + 0.3 * core, 1e-3 + 0.05 * (1.0 - core)], axis=1)
    return TrainingProblem.from_arrays(SCENE, uniform(collocation), points, values, dtype=torch.float64)


def small_model(preset: Preset, problem: TrainingProblem, seed: int = 0) -> GranularPINN:
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(seed), hidden_layers=2,
                                   hidden_width=16, **training.network_options(preset)).double()
    if preset.temperature_output == "log":
        model.set_log_temperature_statistics(problem.probe_values[:, 3])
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
    assert (paper.temperature_output, paper.loss_balance, paper.mirror, paper.polish_dtype,
            paper.polish_iterations) == ("softplus", "sigmoid", False, None, 0)
    fast = PRESETS["fast"]
    assert (fast.temperature_output, fast.loss_balance, fast.mirror, fast.polish_dtype,
            fast.polish_iterations) == ("softplus", "sigmoid", False, None, 0)


@pytest.mark.parametrize("idle", [
    {"balance_every": 7, "balance_alpha": 0.5},       # settings of a balance that is off
    {"polish_resample": 3},                          # resampling a polish that does not run
    {"polish_dtype": "float64"},                     # precision of a polish that does not run
    {"soap_precondition_every": 3},                  # SOAP's setting, with Adam
    {"rad_every": 3, "rad_k": 2.0, "rad_c": 0.0},    # RAD's settings, with uniform draws
    {"fourier_sigma": 3.0},                          # sigma of Fourier features that are off
])
def test_settings_of_a_method_that_is_off_change_nothing(monkeypatch, idle):
    reference, _ = run(BASE, monkeypatch)
    other, result = run(dataclasses.replace(BASE, name="idle", **idle), monkeypatch)
    assert same_weights(reference, other)
    assert not any(key.startswith("lambda_") for key in result.state["history"]["log"])
    assert "weighting" not in result.state


def test_no_finish_over_the_float64_finish_leaves_the_training_without_one(monkeypatch):
    """``nofinish`` over ``lbfgs64``: SOAP or Adam to the last step, in float32, as if the
    finish had never been named (its precision and resampling then idle)."""
    problem = small_problem().to(torch.float32)
    reference, _ = run(BASE, monkeypatch, problem=problem)
    changes = {**training.METHOD_VARIANTS["lbfgs64"], **training.SETTING_VARIANTS["nofinish"]}
    other, result = run(dataclasses.replace(BASE, name="nofinish", **changes), monkeypatch, problem=problem)
    assert next(other.parameters()).dtype == torch.float32
    assert same_weights(reference, other)
    assert "polish_optimizer" not in result.state


def test_the_paper_network_is_unchanged_when_the_options_are_off():
    """Default options: the SPEC section 4 outputs, computed here from the
    pre-activations by the formulas themselves, bit for bit; no extra buffers."""
    default = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(4)).double()
    explicit = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(4), temperature="softplus",
                                      mirror=False).double()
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


# -- the log-temperature output -----------------------------------------------------------
def test_log_temperature_output_by_hand():
    """Probe temperatures 1e-3 and 1e-1: a = mean ln = ln 1e-2, b = std ln = ln 10, so
    a raw output N gives theta_s = 1e-2 * 10^N."""
    model = GranularPINN.for_scene(SCENE, temperature="log").double()
    model.set_log_temperature_statistics(torch.tensor([1e-3, 1e-1]))
    assert float(model.log_theta_mean) == pytest.approx(math.log(1e-2), rel=1e-6)
    assert float(model.log_theta_std) == pytest.approx(math.log(10.0), rel=1e-6)
    with torch.no_grad():
        model.layers[-1].weight.zero_()
    point = torch.tensor([[0.0, 0.4]], dtype=torch.float64)
    for raw, theta in [(0.0, 1e-2), (1.0, 1e-1), (-1.5, 10 ** -3.5)]:
        with torch.no_grad():
            model.layers[-1].bias[3] = raw
        assert float(model(point).theta_s.detach()) == pytest.approx(theta, rel=1e-6)
    with torch.no_grad():
        model.layers[-1].bias[3] = 1e4  # clamped: exp(5), not inf
    assert float(model(point).theta_s.detach()) == pytest.approx(math.exp(5.0), rel=1e-12)


@pytest.mark.parametrize("options", [{"temperature": "log"}, {"mirror": True},
                                     {"temperature": "log", "mirror": True},
                                     {"fourier_features": 6}, {"weight_factorisation": True},
                                     {"fourier_features": 6, "weight_factorisation": True, "mirror": True},
                                     {"mirror": True, "mirror_form": "even"},
                                     {"temperature": "log", "mirror": True, "mirror_form": "even",
                                      "fourier_features": 6}])
def test_jet_residuals_equal_autograd_residuals_with_the_options(options):
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(3), **options).double()
    if options.get("temperature") == "log":
        model.set_log_temperature_statistics(torch.tensor([3e-4, 1e-2, 0.3]))
    points = torch.tensor([[0.01, 0.2], [-0.03, 0.7], [0.05, 0.05]], dtype=torch.float64)
    by_jets, by_autograd = jet_residuals(model, points, SCENE), autograd_residuals(model, points, SCENE)
    for name in by_jets:
        assert torch.allclose(by_jets[name], by_autograd[name], rtol=1e-10, atol=1e-12), name


def test_log_temperature_statistics_come_from_the_training_probes_and_travel_with_the_weights():
    problem = small_problem()
    preset = dataclasses.replace(BASE, temperature_output="log")
    model = build_model(SCENE, preset, problem.probe_values[:, 3], generator=torch.Generator().manual_seed(0))
    logs = torch.log(problem.probe_values[:, 3])
    assert float(model.log_theta_mean) == pytest.approx(float(logs.mean()), rel=1e-6)
    assert float(model.log_theta_std) == pytest.approx(float(logs.std(unbiased=False)), rel=1e-6)
    copy_ = GranularPINN.for_scene(SCENE, temperature="log")
    copy_.load_state_dict(model.state_dict())
    assert float(copy_.log_theta_mean) == float(model.log_theta_mean)
    with pytest.raises(ValueError, match="probe temperatures"):
        build_model(SCENE, preset, None)


def test_log_temperature_training_lowers_the_loss(monkeypatch):
    _, result = run(dataclasses.replace(BASE, name="log", temperature_output="log"), monkeypatch)
    log = result.state["history"]["log"]
    assert log["loss"][-1] < log["loss"][6]  # physics phase starts at step 6


# -- Fourier features and random weight factorisation -------------------------------------
def test_fourier_features_are_the_raw_inputs_and_their_sines_and_cosines_by_hand():
    """With B set by hand, the network equals the plain MLP of the same weights fed
    [s, sin(B s), cos(B s)] computed here directly; its B is N(0, sigma^2) and a buffer."""
    model = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(2), fourier_features=2,
                                   fourier_sigma=0.5).double()
    assert "fourier_matrix" in dict(model.named_buffers()) and model.layers[0].in_features == 6
    with torch.no_grad():
        model.fourier_matrix.copy_(torch.tensor([[1.0, 0.0], [0.5, -2.0]]))
    points = torch.tensor([[0.03, 0.21], [-0.06, 0.84]], dtype=torch.float64)
    s = points * model.input_scale + model.input_offset
    phase = torch.stack([s[:, 0], 0.5 * s[:, 0] - 2.0 * s[:, 1]], dim=1)
    hidden = torch.cat([s, torch.sin(phase), torch.cos(phase)], dim=1)
    for layer in model.layers[:-1]:
        hidden = torch.tanh(layer(hidden))
    assert torch.allclose(model.preactivations(points), model.layers[-1](hidden), rtol=1e-14, atol=1e-15)
    draw = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(0), fourier_features=4000,
                                  fourier_sigma=0.5).fourier_matrix
    assert float(draw.mean()) == pytest.approx(0.0, abs=0.02) and float(draw.std()) == pytest.approx(0.5, rel=0.03)


def test_weight_factorisation_starts_as_the_plain_network_and_trains_its_scales(monkeypatch):
    plain = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(7)).double()
    factored = GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(7),
                                      weight_factorisation=True).double()
    points = torch.tensor([[0.02, 0.4], [-0.05, 0.1]], dtype=torch.float64)
    # the same Xavier draw, W = exp(s) V to float32 rounding of V
    assert torch.allclose(plain.preactivations(points), factored.preactivations(points), rtol=1e-5, atol=1e-6)
    scales = torch.cat([s.detach() for s in factored.log_scales])
    assert float(scales.mean()) == pytest.approx(1.0, abs=0.02) and 0.07 < float(scales.std()) < 0.13
    preset = dataclasses.replace(BASE, name="rwf", weight_factorisation=True)
    model, _ = run(preset, monkeypatch)
    assert not torch.equal(torch.cat([s.detach() for s in model.log_scales]),
                           torch.cat([s.detach() for s in small_model(preset, small_problem()).log_scales]))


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


def test_variant_presets_are_fast_with_one_method_on():
    for method, changes in training.METHOD_VARIANTS.items():
        variant = PRESETS[f"fast+{method}"]
        assert dataclasses.replace(variant, name="fast", **{k: getattr(PRESETS["fast"], k) for k in changes}) \
            == PRESETS["fast"]
        assert training.BUDGETS[f"default+{method}"].preset == f"fast+{method}"


def test_a_recorded_preset_gives_back_its_network_options():
    """What Budget.settings records (fields at their defaults dropped) and what older
    runs recorded (no such fields at all) rebuild the network the preset trained."""
    for method in ("fourier", "rwf", "logtheta", "mirroreven"):
        record = training.BUDGETS[f"default+{method}"].settings()["preset"]
        assert training.recorded_network_options(record) == training.network_options(PRESETS[f"fast+{method}"])
    paper = training.network_options(PRESETS["paper"])
    assert training.recorded_network_options({}) == paper
    assert paper["temperature"] == "softplus" and not paper["mirror"] and paper["fourier_features"] == 0


def test_a_saved_model_comes_back_with_its_output_options(tmp_path):
    """model.h5 records the preset; load_model rebuilds the log output and the mirror."""
    from pipeline import train_stage

    preset = dataclasses.replace(PRESETS["fast+logtheta"], mirror=True, mirror_form="even")
    model = build_model(SCENE, preset, torch.tensor([1e-3, 1e-1]), generator=torch.Generator().manual_seed(0))
    settings = {"preset": dataclasses.asdict(preset)}
    path = train_stage.write_checkpoint({"model": model.state_dict()}, tmp_path / "model.h5", settings)
    loaded = train_stage.load_model(path, SCENE)
    assert loaded.temperature == "log" and loaded.mirror and loaded.mirror_form == "even"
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
    polisher = training._make_polisher(holder, Preset("polish", 1.0))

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


# -- residual-based adaptive sampling (RAD) ----------------------------------------------
def test_rad_density_by_hand():
    from pinn.sampling import rad_density

    # e / mean(e) + c = (0, 0.75, 2.25) + 1, normalised by their sum 6
    density = rad_density(torch.tensor([0.0, 1.0, 3.0]), k=1.0, c=1.0)
    assert torch.allclose(density, torch.tensor([1.0, 1.75, 3.25], dtype=torch.float64) / 6.0, rtol=1e-15)
    # k = 2: e^2 / mean(e^2) = (0, 0.3, 2.7); c = 0 leaves only the residual's share
    assert torch.allclose(rad_density(torch.tensor([0.0, 1.0, 3.0]), k=2.0, c=0.0),
                          torch.tensor([0.0, 0.1, 0.9], dtype=torch.float64), rtol=1e-15)
    # a non-finite residual counts as the largest finite one; no residual at all is uniform
    assert torch.equal(rad_density(torch.tensor([1.0, float("nan"), 3.0]), 1.0, 0.0),
                       rad_density(torch.tensor([1.0, 3.0, 3.0]), 1.0, 0.0))
    assert torch.allclose(rad_density(torch.zeros(4), 1.0, 1.0), torch.full((4,), 0.25, dtype=torch.float64))


def test_rad_draws_the_points_of_large_residual_more_often():
    from pinn.sampling import CollocationSampler, residual_magnitude

    problem = small_problem(collocation=400)
    preset = dataclasses.replace(BASE, name="rad", collocation_sampling="rad", rad_k=2.0, rad_c=0.0)
    model = small_model(preset, problem)
    sampler = CollocationSampler(preset, model, problem, batch=20000)
    drawn = sampler.draw(0, torch.Generator().manual_seed(0))
    magnitude = residual_magnitude(model, problem.collocation, SCENE)
    order = torch.argsort(magnitude)
    counts = (drawn[:, None, :] == problem.collocation[None, :, :]).all(-1).sum(0).to(torch.float64)
    low, high = counts[order[:40]].mean(), counts[order[-40:]].mean()
    # expected counts 20000 p with p = e^2 / sum(e^2): the top decile drawn more than the bottom, as p says
    expected = 20000 * magnitude.to(torch.float64) ** 2 / float((magnitude.to(torch.float64) ** 2).sum())
    assert torch.allclose(sampler.density, expected / 20000, rtol=1e-6)
    assert float(high) > 1.5 * float(low)
    for decile in (order[:40], order[-40:]):
        assert float(counts[decile].sum()) == pytest.approx(float(expected[decile].sum()), rel=0.1)


def test_rad_training_refreshes_records_and_resumes_exactly(monkeypatch):
    preset = dataclasses.replace(BASE, name="rad", collocation_sampling="rad", rad_every=5)
    uniform, _ = run(BASE, monkeypatch)
    straight, result = run(preset, monkeypatch)
    assert not same_weights(uniform, straight)
    log = result.state["history"]["log"]
    assert len(log["rad_peak"]) == len(log["step"]) - 6 and all(peak > 1.0 for peak in log["rad_peak"])
    assert result.state["sampler"]["updated_at"] == 26  # physics from step 6, refreshed every 5

    assert resumes_exactly(preset, monkeypatch, straight, stop_after=18)


def test_an_unknown_collocation_sampling_is_named():
    from pinn.sampling import CollocationSampler

    with pytest.raises(ValueError, match="unknown collocation sampling 'sobol'"):
        CollocationSampler(dataclasses.replace(BASE, collocation_sampling="sobol"), None, small_problem(), 64)


def test_methods_added_later_are_recorded_only_when_set():
    """A run of a preset with every later method off keeps the key it had before they
    existed; one with a method on records it."""
    fast = dataclasses.replace(training.BUDGETS["default"], preset="fast")
    assert not set(training.RECORDED_WHEN_SET) & set(fast.settings()["preset"])
    for method in ("soap", "fourier", "rwf", "rad", "causal", "huberres"):
        recorded = training.BUDGETS[f"default+{method}"].settings()["preset"]
        assert all(recorded[key] == value for key, value in training.METHOD_VARIANTS[method].items())


def _two_point_terms(model, points, scene, *, terms=False):
    """Mass terms at two points, in units of the global scale S: sizes 1 and 0.01,
    residuals 0.1 and 0.001 (10 % of the local terms at each); the other equations
    with equal sizes everywhere."""
    scale = residual_scales(scene)
    mass = {"flux_x": torch.tensor([1.0, 0.01]) * scale["mass"], "flux_z": torch.tensor([-0.9, -0.009]) * scale["mass"]}
    flat = {eq: {"a": torch.tensor([2.0, 2.0]) * scale[eq], "b": torch.tensor([-1.5, -1.0]) * scale[eq]}
            for eq in ("momentum_x", "momentum_z", "energy")}
    return {"mass": mass, **flat}


def test_local_residual_scaling_by_hand():
    """sigma = size + 0.1 rms(size) = 1.070714, 0.080714; w = mean(sigma^2) / sigma^2 =
    0.502841, 88.48671; the residuals 0.1 S, 0.001 S become 0.0709113 S, 0.00940674 S:
    the point whose terms are 100x smaller now weighs 0.13 of the other, not 1e-4. Where
    the sizes are equal (the other equations) nothing changes."""
    scene = load_scene("pipe_tiny")
    scale = residual_scales(scene)
    scaled = training.locally_scaled(_two_point_terms)(None, None, scene)
    assert np.allclose((scaled["mass"] / scale["mass"]).numpy(), [0.0709113, 0.00940674], rtol=1e-5)
    for eq in ("momentum_x", "momentum_z", "energy"):
        assert np.allclose((scaled[eq] / scale[eq]).numpy(), [0.5, 1.0], rtol=1e-6)


def test_band_residual_scaling_by_hand():
    """Four points, two bands of z: mass sizes 1, 0.5 (band 0) and 0.01, 0.02 (band 1), in
    units of S, residuals 10 % of each. Band RMS 0.790569, 0.0158114; sigma = band RMS
    + 0.1 rms = 0.846482, 0.0717243; w = mean(sigma^2) / sigma^2 = 0.503590, 70.1424; so
    the residuals 0.1, 0.05, 0.001, 0.002 S become 0.0709641, 0.0354820, 0.00837510,
    0.0167502 S: within a band the proportion stays (x2), across bands the small band
    now weighs 0.0138 of the large one per point, not 1e-4."""
    scene = load_scene("pipe_tiny")
    scale = residual_scales(scene)
    size = torch.tensor([1.0, 0.5, 0.01, 0.02])

    def four_point_terms(model, points, scene, *, terms=False):
        return {"mass": {"flux_x": size * scale["mass"], "flux_z": -0.9 * size * scale["mass"]},
                **{eq: {"a": torch.full((4,), 2.0) * scale[eq], "b": torch.full((4,), -1.5) * scale[eq]}
                   for eq in ("momentum_x", "momentum_z", "energy")}}

    height = scene.geometry.height
    points = torch.tensor([[0.0, 0.1], [0.01, 0.2], [0.0, 0.7], [-0.01, 0.8]]) * torch.tensor([1.0, height])
    scaled = training.locally_scaled(four_point_terms, bands=2)(None, points, scene)
    assert np.allclose((scaled["mass"] / scale["mass"]).numpy(), [0.0709641, 0.0354820, 0.0083751, 0.0167502],
                       rtol=1e-5)
    for eq in ("momentum_x", "momentum_z", "energy"):
        assert np.allclose((scaled[eq] / scale[eq]).numpy(), 0.5, rtol=1e-6)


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

    scaled = training.energy_scaled(residuals)(Cold(), None, scene)
    assert np.allclose((scaled["energy"] / scale["energy"]).numpy(), [0.0709113, 0.00940674], rtol=1e-5)
    assert torch.equal(scaled["mass"], torch.tensor([0.3, 0.2]))
    assert torch.equal(scaled["momentum_z"], torch.tensor([-1.0, 0.5]))


def test_kinetic_residual_scaling_by_hand():
    """An empty, cold layer (eps_s 0.01, theta_s 0.01) beside a dense, cooler core (eps_s
    0.3, theta_s 0.0001): sizes eps sqrt(Theta) = 0.001, 0.003, so it is the layer that
    gains weight, unlike the temperature scaling (which would favour the colder core).
    sigma = 0.001 + 0.1 rms = 0.00122361, 0.00322361; w = 3.97033, 0.572039."""
    scene = load_scene("pipe_tiny")
    scale = residual_scales(scene)

    class Layer:
        def __call__(self, points):
            return types.SimpleNamespace(eps_s=torch.tensor([0.01, 0.3]), theta_s=torch.tensor([0.01, 1e-4]))

    def residuals(model, points, scene, *, terms=False):
        return {"mass": torch.tensor([0.3, 0.2]), "momentum_x": torch.tensor([1.0, 2.0]),
                "momentum_z": torch.tensor([-1.0, 0.5]), "energy": torch.full((2,), 0.01) * scale["energy"]}

    scaled = training.energy_scaled(residuals, "kinetic")(Layer(), None, scene)
    assert np.allclose((scaled["energy"] / scale["energy"]).numpy(),
                       [0.01 * 3.97033 ** 0.5, 0.01 * 0.572039 ** 0.5], rtol=1e-5)
    assert torch.equal(scaled["momentum_x"], torch.tensor([1.0, 2.0]))


def test_the_rooted_energy_gradient_leads_a_sheared_layer_away_from_the_cold_root():
    """The energy balance of a sheared layer, production a sqrt(Theta) against
    dissipation b Theta^1.5 (a = 1, b = 0.01: the root a / b = 100 far off, as where the
    layer holds few solids). Below the root the descent of r^2 cools it (d r^2 / dTheta =
    2 r (a / (2 sqrt Theta) - 1.5 b sqrt Theta) > 0 at Theta = 0.1), that of
    (r held_ratio(sqrt Theta))^2 warms it (Theta d/dTheta (r / sqrt Theta)^2 = -2 b Theta (a - b Theta)
    < 0), and the two squares have the same value."""
    a, b = 1.0, 0.01
    theta = torch.tensor([0.1, 1.0, 10.0, 200.0], dtype=torch.float64, requires_grad=True)
    r = a * theta.sqrt() - b * theta ** 1.5
    plain = torch.autograd.grad(r.pow(2).sum(), theta, retain_graph=True)[0]
    rooted_square = (r * training.held_ratio(theta.sqrt())).pow(2)
    assert torch.equal(rooted_square.detach(), r.detach().pow(2))
    rooted = torch.autograd.grad(rooted_square.sum(), theta)[0]
    t = theta.detach()
    assert torch.allclose(rooted, -2 * b * t * (a - b * t), rtol=1e-12)
    assert (plain[:3] > 0).all() and (rooted[:3] < 0).all()
    assert rooted[3] > 0  # above the root both lead back down to it


def test_per_unit_residuals_keep_every_value_and_change_the_training(monkeypatch):
    """Through train(): the same residual values as the global scale (so the same loss
    at the start), each scaling another trajectory; ``rootres`` and ``unitres`` name them."""
    problem = small_problem()
    model = small_model(BASE, problem).to(problem.collocation.dtype)
    points = problem.collocation[:16]
    residuals_of = training.RESIDUAL_FUNCTIONS["autograd"]
    plain = residuals_of(model, points, SCENE)
    for scaling in ("rooted", "unit"):
        rooted = training.residuals_per_unit(residuals_of, scaling)(model, points, SCENE)
        assert all(torch.equal(plain[name], rooted[name]) for name in plain)
    base, _ = run(BASE, monkeypatch)
    rooted = trains_otherwise(dataclasses.replace(BASE, name="rooted", residual_scaling="rooted"), monkeypatch,
                              base)
    trains_otherwise(dataclasses.replace(BASE, name="unit", residual_scaling="unit"), monkeypatch, base, rooted)
    assert training.variant_preset("fast", ("rootres",)).residual_scaling == "rooted"
    assert training.variant_preset("fast", ("unitres",)).residual_scaling == "unit"


def test_energy_residual_scalings_change_the_training(monkeypatch):
    """Through train(): the temperature and the kinetic scalings each give another
    trajectory than the global scale and than each other, with finite losses; the method
    ``thetares`` names the temperature scaling."""
    plain, _ = run(BASE, monkeypatch)
    scaled = trains_otherwise(dataclasses.replace(BASE, name="thermal", residual_scaling="temperature"),
                              monkeypatch, plain)
    assert training.variant_preset("fast", ("thetares",)).residual_scaling == "temperature"
    trains_otherwise(dataclasses.replace(BASE, name="kinetic", residual_scaling="kinetic"), monkeypatch,
                     plain, scaled)


def test_causal_weights_by_hand():
    """Three points at z = 0.3, 0.1, 0.2 m with squared residuals 1, 2, 1 (sum 4): the
    shares upstream of them are 3/4, 0 and 2/4; with epsilon 2, exp(-1.5), 1, exp(-1) =
    0.223130, 1, 0.367879, over their mean 0.530336: 0.420732, 1.885597, 0.693672. The
    most upstream point weighs most, and the weights average 1."""
    weight = training.causal_weight(torch.tensor([0.3, 0.1, 0.2]), torch.tensor([1.0, 2.0, 1.0]), 2.0)
    assert np.allclose(weight.numpy(), [0.420732, 1.885597, 0.693672], rtol=1e-5)
    assert math.isclose(float(weight.mean()), 1.0, rel_tol=1e-6)


def test_causal_weighting_scales_every_equation_by_the_upstream_residual():
    """Two points, every equation's residual 1 S at z = 0.1 m and 0.5 S at z = 0.3 m:
    squares 4 and 1, so the upper point has 4/5 of the residual upstream of it; with
    epsilon 3 the weights are 1 and exp(-2.4) over their mean, 1.833655 and 0.166345, and
    every equation is multiplied by their square roots: 1.354125 S and 0.5 x 0.407855 =
    0.203927 S."""
    scene = load_scene("pipe_tiny")
    scale = residual_scales(scene)
    equations = ("mass", "momentum_x", "momentum_z", "energy")

    def residuals(model, points, scene, *, terms=False):
        return {eq: torch.tensor([1.0, 0.5]) * scale[eq] for eq in equations}

    points = torch.tensor([[0.0, 0.1], [0.0, 0.3]])
    weighted = training.causally_weighted(residuals, 3.0)(None, points, scene)
    for eq in equations:
        assert np.allclose((weighted[eq] / scale[eq]).numpy(), [1.354125, 0.203927], rtol=1e-5)
    with pytest.raises(ValueError, match="no separate terms"):
        training.causally_weighted(residuals, 3.0)(None, points, scene, terms=True)


def test_causal_weighting_changes_the_training(monkeypatch):
    """Through train(): another trajectory than without it, finite losses, also on top of
    the temperature scaling; the method ``causal`` names it."""
    causal = dataclasses.replace(BASE, name="causal", causal_epsilon=3.0)
    plain, _ = run(BASE, monkeypatch)
    weighted = trains_otherwise(causal, monkeypatch, plain)
    trains_otherwise(dataclasses.replace(causal, name="both", residual_scaling="temperature"), monkeypatch,
                     weighted)
    assert training.variant_preset("fast", ("causal",)).causal_epsilon == 3.0


def test_pseudo_huber_residuals_by_hand():
    """Residuals 0.001, -0.002, 0.004, 0.03 and 1 S of each equation: the median |r| is
    delta = 0.004 S. The factor sqrt(2 / (1 + sqrt(1 + (r / delta)^2))) at r = 1 S is
    sqrt(2 / (1 + sqrt(62501))) = sqrt(2 / 251.002) = 0.0892641; at r = 0.001 S it is
    sqrt(2 / (1 + sqrt(1.0625))) = sqrt(2 / 2.030776) = 0.992395. Each residual's square
    is then the pseudo-Huber loss 2 delta^2 (sqrt(1 + (r / delta)^2) - 1): 1 S becomes
    0.0892641 S, whose square, 0.0079681 S^2, is 2 delta |r| = 0.008 S^2 to 0.4 %:
    linear in r, where the mean square would have cost 1 S^2."""
    scene = load_scene("pipe_tiny")
    scale = residual_scales(scene)
    equations = ("mass", "momentum_x", "momentum_z", "energy")
    raw = torch.tensor([0.001, -0.002, 0.004, 0.03, 1.0], dtype=torch.float64)

    def residuals(model, points, scene, *, terms=False):
        return {eq: raw * scale[eq] for eq in equations}

    normed = training.robustly_normed(residuals)(None, torch.zeros(5, 2), scene)
    delta = 0.004
    for eq in equations:
        values = (normed[eq] / scale[eq]).numpy()
        assert np.allclose(values[[0, 4]], [0.001 * 0.992395, 0.0892641], rtol=1e-6)
        assert np.allclose(values ** 2, 2 * delta ** 2 * (np.sqrt(1 + (raw.numpy() / delta) ** 2) - 1), rtol=1e-12)
        assert np.all(np.sign(values) == np.sign(raw.numpy()))
    with pytest.raises(ValueError, match="no separate terms"):
        training.robustly_normed(residuals)(None, torch.zeros(5, 2), scene, terms=True)


def test_the_pseudo_huber_gradient_is_the_losss_own():
    """With delta held fixed, d/dr of the normed residual's square is the pseudo-Huber
    loss's derivative 2 r / sqrt(1 + (r / delta)^2), worked by autograd through the
    factor: the L-BFGS finish's line search sees a loss and its own gradient."""
    r = torch.tensor([-0.3, 0.01, 2.0], dtype=torch.float64, requires_grad=True)
    delta = torch.tensor(0.05, dtype=torch.float64)
    (r * training.pseudo_huber_factor(r, delta)).pow(2).sum().backward()
    expected = 2 * r.detach() / torch.sqrt(1 + (r.detach() / delta) ** 2)
    assert torch.allclose(r.grad, expected, rtol=1e-12)


def test_pseudo_huber_residuals_change_the_training_and_an_unknown_norm_is_named(monkeypatch):
    """Through train(): the pseudo-Huber norm gives another trajectory than the mean
    square, with finite losses; ``huberres`` names it; an unknown norm is refused by name."""
    plain, _ = run(BASE, monkeypatch)
    trains_otherwise(dataclasses.replace(BASE, name="huber", residual_norm="pseudo_huber"), monkeypatch, plain)
    assert training.variant_preset("fast", ("huberres",)).residual_norm == "pseudo_huber"
    with pytest.raises(ValueError, match="unknown residual norm 'cubic'"):
        run(dataclasses.replace(BASE, name="cubic", residual_norm="cubic"), monkeypatch)


def test_band_rms_of_each_points_band():
    """z / H = 1 (the top face) belongs to the last band; an empty band costs nothing."""
    values = torch.tensor([3.0, 4.0, 2.0, 0.0])
    rms = training.band_rms(values, torch.tensor([0.0, 0.3, 1.0, 0.99]), bands=3)
    assert torch.allclose(rms, torch.tensor([12.5 ** 0.5, 12.5 ** 0.5, 2.0 ** 0.5, 2.0 ** 0.5]))


def test_local_residual_scaling_is_recorded_in_the_settings():
    """The preset option reaches the loss: a few steps with it give other weights than
    without, and the budget's settings name it (runs without keep their keys)."""
    base = training.variant_preset("fast", ("soap",))
    local = training.variant_preset("fast", ("soap", "localres"))
    assert local.residual_scaling == "local" and base.residual_scaling == "global"
    training.PRESETS.setdefault(local.name, local)
    budget = dataclasses.replace(training.BUDGETS["default"], name="t-local", preset=local.name)
    assert budget.settings()["preset"]["residual_scaling"] == "local"
    assert "residual_scaling" not in dataclasses.replace(budget, preset="fast").settings()["preset"]


def test_local_residual_scaling_changes_the_training_and_lowers_its_loss(monkeypatch):
    """Through train() (the compiled-path wrapper as the budgets use it): another
    trajectory than the global scale, the loss down from the first physics steps."""
    local = dataclasses.replace(BASE, name="local", residual_scaling="local")
    plain, _ = run(BASE, monkeypatch)
    scaled, result = run(local, monkeypatch)
    assert not same_weights(plain, scaled)
    log = result.state["history"]["log"]
    assert log["loss"][-1] < log["loss"][7]


def test_band_residual_scaling_changes_the_training(monkeypatch):
    """Through train(): the z-band scale gives another trajectory than the global and the
    pointwise scales, with finite losses."""
    plain, _ = run(BASE, monkeypatch)
    pointwise, _ = run(dataclasses.replace(BASE, name="local", residual_scaling="local"), monkeypatch)
    trains_otherwise(dataclasses.replace(BASE, name="band", residual_scaling="band", residual_bands=4),
                     monkeypatch, plain, pointwise)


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


def test_the_row_warmup_draws_the_probes_and_rows_interpolated_between_them_by_hand():
    """Every step's probes: the real ones first, then points of the rows at the grid's
    heights between the lowest and the highest probe row (0.1, 0.3, 0.5, 0.7: not 0.8),
    each value a weighted mean of the two rows (at z = 0.3: 2/3 of the row at 0.1)."""
    from pinn.sampling import RowWarmup

    problem = rows_problem()
    warm = RowWarmup(problem, batch=None)
    assert sorted(set(warm.points[:, 1].tolist())) == [0.1, 0.3, 0.5, 0.7]
    drawn = warm.draw(torch.Generator().manual_seed(0))
    assert torch.equal(drawn.probe_points[:10], problem.probe_points)
    assert drawn.probe_points.shape[0] == 10 + 4 * 5
    at = drawn.probe_points[10:, 1] == 0.3
    low, high = problem.probe_values[:5], problem.probe_values[5:]
    order = torch.argsort(problem.probe_points[:5, 0])
    torch.testing.assert_close(drawn.probe_values[10:][at], (2 * low[order] + high[order]) / 3,
                               rtol=1e-12, atol=1e-15)
    batched = RowWarmup(problem, batch=7).draw(torch.Generator().manual_seed(0))
    assert batched.probe_points.shape[0] == 10 + 7


def test_the_row_warmup_changes_only_the_warmup_and_resumes_exactly(monkeypatch):
    """``data_warmup_rows``: another trajectory than the recipe's (off: the same weights
    with the option set and no warm-up to apply it to), fitting the rows between the
    probes closer at the end of the warm-up, and resumed bit for bit."""
    problem = rows_problem()
    rows = dataclasses.replace(BASE, name="rowwarm", learning_rate=1e-2, schedule="constant", data_warmup=400,
                               data_warmup_rows=True)
    plain = dataclasses.replace(rows, name="plainwarm", data_warmup_rows=False)
    plain_model, _ = run(plain, monkeypatch, iterations=400, problem=problem)
    rows_model, result = run(rows, monkeypatch, iterations=400, problem=problem)
    assert not same_weights(plain_model, rows_model)
    assert all(np.isfinite(result.state["history"]["log"]["loss"]))
    between = rows_problem(heights=(0.3, 0.5))  # values linear in z: the interpolation is exact

    def misfit(model):
        with torch.no_grad():
            return float(((model(between.probe_points).u_z - between.probe_values[:, 1]) ** 2).mean())

    assert misfit(rows_model) < 0.8 * misfit(plain_model)  # measured 0.0127 against 0.0190
    idle = dataclasses.replace(BASE, name="rowsidle", data_warmup=0, data_warmup_rows=True)
    assert same_weights(run(dataclasses.replace(idle, data_warmup_rows=False), monkeypatch, problem=problem)[0],
                        run(idle, monkeypatch, problem=problem)[0])
    saved = []
    run(rows, monkeypatch, iterations=400, problem=problem, stop_after=210,
        checkpoint=lambda state: saved.append(copy.deepcopy(state)))
    resumed = small_model(rows, problem, seed=9)
    budget = Budget("test", rows.name, iterations=400, checkpoint_every=10, monitor_seconds=1e9, log_every=1)
    train(resumed, problem, budget, seed=2, state=saved[-1], progress=False)
    assert same_weights(rows_model, resumed)


def test_the_row_warmup_refuses_probes_that_are_not_rows(monkeypatch):
    preset = dataclasses.replace(BASE, name="rowsscatter", data_warmup_rows=True)
    with pytest.raises(ValueError, match="same x positions"):
        run(preset, monkeypatch)


def test_the_wall_conditions_join_the_loss_of_the_equation_they_close():
    """Each wall residual adds the mean of its squares to its equation's term; the
    continuity and data terms are untouched."""
    from pinn.residuals import jet_wall_residuals

    problem = small_problem()
    model = small_model(BASE, problem).double()
    points = problem.collocation[:32]
    with torch.no_grad():
        plain = training.loss_terms(model, problem, points)
        walled = training.loss_terms(model, problem.with_walls(), points)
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
        return training.Fields(*(torch.as_tensor(truth[:, k]) for k in range(4)))

    read = training.data_losses(true_field, problem)
    floors = training.noise_floors(problem)
    for name, floor in floors.items():
        if name == "loss_data_u_x":       # u_x is 0 in this field: exact, and so is its floor
            assert floor == 0.0 and float(read[name]) == 0.0
        else:
            assert float(read[name]) == pytest.approx(floor, rel=0.05)
    assert set(training.noise_floors(small_problem()).values()) == {0.0}


def test_the_floor_spreads_are_the_scatter_of_the_true_fields_misfit_over_noise_draws():
    exact = small_problem(probes=400)
    truth = exact.probe_values.numpy()

    def true_field(points):
        return training.Fields(*(torch.as_tensor(truth[:, k]) for k in range(4)))

    reads, spreads = {name: [] for name in training.DATA_TERMS}, []
    rng = np.random.default_rng(3)
    for _ in range(400):
        measured = truth * (1.0 + 0.05 * rng.standard_normal(truth.shape))
        problem = TrainingProblem.from_arrays(SCENE, exact.collocation.numpy(), exact.probe_points.numpy(),
                                              measured, dtype=torch.float64, probe_noise=0.05)
        read = training.data_losses(true_field, problem)
        for name in reads:
            reads[name].append(float(read[name]))
        spreads.append(training.noise_floor_spreads(problem))
    for name in ("loss_data_u_z", "loss_data_eps_s", "loss_data_theta_s"):
        scatter = np.std(reads[name]) / np.mean(reads[name])
        assert np.mean([spread[name] for spread in spreads]) == pytest.approx(scatter, rel=0.15)
    assert spreads[0]["loss_data_u_x"] == 0.0          # u_x is 0 in this field
    # one probe carries a term alone: its xi^2 scatters by sqrt(2)
    assert training.noise_floor_spreads(small_problem(probes=1))["loss_data_u_z"] == pytest.approx(np.sqrt(2.0))


def mirror_paired_problem(noise: float, half: int, seed: int = 0) -> tuple[TrainingProblem, np.ndarray]:
    """``half`` probes at x > 0 and their twins at (-x, z) of a field symmetric about
    x = 0 (u_x odd), drawn noisy as the sampler draws them; also the true values."""
    rng = np.random.default_rng(seed)
    right = np.stack([rng.uniform(0.001, 0.06, half), rng.uniform(0.0, 0.84, half)], axis=1)
    points = np.concatenate([right, right * [-1.0, 1.0]])
    core = 1.0 - (points[:, 0] / 0.06) ** 2
    truth = np.stack([0.3 * points[:, 0] / 0.06 * core, 2.0 * core, 0.1 + 0.3 * core, 1e-3 + 0.05 * (1.0 - core)],
                     axis=1)
    measured = truth * (1.0 + noise * rng.standard_normal(truth.shape))
    measured[:, 3] = np.abs(measured[:, 3])
    collocation = np.stack([rng.uniform(-0.06, 0.06, 50), rng.uniform(0.0, 0.84, 50)], axis=1)
    return TrainingProblem.from_arrays(SCENE, collocation, points, measured, dtype=torch.float64,
                                       probe_noise=noise), truth


def test_mirrored_probes_are_the_pair_means_by_hand_and_leave_unpaired_probes_alone():
    points = np.array([[-0.03, 0.2], [0.03, 0.2], [0.02, 0.5], [0.0, 0.7]])
    values = np.array([[0.4, 1.0, 0.30, 0.010],
                       [-0.2, 2.0, 0.10, 0.030],
                       [0.1, 1.5, 0.20, 0.020],
                       [0.05, 1.8, 0.25, 0.015]])
    problem = TrainingProblem.from_arrays(SCENE, points, points, values, dtype=torch.float64, probe_noise=0.05)
    mirrored = problem.with_mirrored_probes()
    expected = np.array([[0.3, 1.5, 0.20, 0.020],        # (0.4 - (-0.2)) / 2, then the even means
                         [-0.3, 1.5, 0.20, 0.020],       # u_x odd: the twin's mean with its sign
                         [0.1, 1.5, 0.20, 0.020],        # no twin at (-0.02, 0.5)
                         [0.05, 1.8, 0.25, 0.015]])      # on x = 0: its own twin, left alone
    np.testing.assert_allclose(mirrored.probe_values.numpy(), expected, rtol=0, atol=1e-15)
    assert mirrored.noise_variance_factor.tolist() == [0.5, 0.5, 1.0, 1.0]
    assert problem.noise_variance_factor is None
    assert mirrored.to(torch.float32).noise_variance_factor is mirrored.noise_variance_factor


def test_the_noise_floors_of_mirrored_probes_are_what_the_true_field_reads_against_them():
    problem, truth = mirror_paired_problem(0.05, half=10000)
    mirrored = problem.with_mirrored_probes()

    def true_field(points):
        return training.Fields(*(torch.as_tensor(truth[:, k]) for k in range(4)))

    read, floors = training.data_losses(true_field, mirrored), training.noise_floors(mirrored)
    plain = training.noise_floors(problem)
    for name in training.DATA_TERMS:
        assert float(read[name]) == pytest.approx(floors[name], rel=0.05)
        assert floors[name] == pytest.approx(0.5 * plain[name], rel=0.05)   # half the variance
    # and what the exact field reads against exact probes stays zero, floors too
    exact = TrainingProblem.from_arrays(SCENE, problem.collocation.numpy(), problem.probe_points.numpy(), truth,
                                        dtype=torch.float64).with_mirrored_probes()
    assert float(training.data_losses(true_field, exact)["loss_data"]) == pytest.approx(0.0, abs=1e-28)
    assert set(training.noise_floors(exact).values()) == {0.0}


def test_mirrored_probes_are_off_unless_asked_and_change_the_training_when_on(monkeypatch):
    problem, _ = mirror_paired_problem(0.05, half=20)
    off, _ = run(BASE, monkeypatch, problem=problem)
    on, _ = run(dataclasses.replace(BASE, name="mirrored", mirror_probes=True), monkeypatch, problem=problem)
    averaged, _ = run(BASE, monkeypatch, problem=problem.with_mirrored_probes())
    assert not same_weights(off, on)
    assert same_weights(on, averaged)
    assert "mirror_probes" not in Budget("b", "fast", 10).settings()["preset"]
    assert PRESETS["fast+mirrorprobes"].mirror_probes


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
    weighting = training.make_weighting(preset, small_model(preset, problem), problem, total=30)
    spreads = training.noise_floor_spreads(problem)
    assert weighting.control.bands == {name: pytest.approx(2.0 * spreads[name]) for name in spreads}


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
        budget = training.BUDGETS[name]
        exact, noisy = budget.for_probes(0.0).settings(), budget.for_probes(0.05).settings()
        assert exact["budget"]["preset"] == training.RECIPE and "data_discrepancy" not in exact["preset"]
        assert exact["preset"]["residual_scaling"] == "temperature"
        assert noisy["budget"]["preset"] == training.NOISY_RECIPE
        assert noisy["preset"]["data_discrepancy"] and noisy["preset"]["discrepancy_band"] == 2.0
        assert "residual_scaling" not in noisy["preset"]
        assert {k: v for k, v in noisy["preset"].items() if not k.startswith("discrepancy_")
                and k not in ("data_discrepancy", "name")} == {k: v for k, v in exact["preset"].items()
                                                               if k not in ("name", "residual_scaling")}
    # a one-method budget and an ablation row train their own preset whatever the noise
    assert training.BUDGETS["default+soap"].for_probes(0.05).preset == "fast+soap"
    from pipeline.ablation import register_budget

    row = training.BUDGETS[register_budget(("lbfgs64", "soap"), 100)]
    assert row.for_probes(0.05).preset == "fast+lbfgs64+soap"


def test_the_budgets_train_sparse_height_layouts_without_the_temperature_scaled_energy_residual():
    """Noise-free probes at fewer than SPARSE_HEIGHTS heights get the recipe less
    ``thetares`` (heights4's own held-out height disfavoured it on both splits); six
    heights or more, and scattered points, keep the recipe; noisy probes keep theirs
    whatever the layout; a one-method budget and an ablation row train their own preset."""
    assert training.SPARSE_HEIGHTS == 6
    for name in ("default", "long"):
        budget = training.BUDGETS[name]
        sparse = budget.for_probes(0.0, 4).settings()
        assert sparse["budget"]["preset"] == training.SPARSE_RECIPE == "fast+lbfgs64+soap"
        assert "residual_scaling" not in sparse["preset"] and "sparse_preset" not in sparse["budget"]
        assert {k: v for k, v in sparse["preset"].items() if k != "name"} == {
            k: v for k, v in budget.for_probes(0.0, 8).settings()["preset"].items()
            if k not in ("name", "residual_scaling")}
        assert budget.for_probes(0.0, 2).preset == training.SPARSE_RECIPE
        for heights in (6, 8, 640, None):
            assert budget.for_probes(0.0, heights).preset == training.RECIPE
        assert budget.for_probes(0.05, 2).preset == training.NOISY_RECIPE
        assert budget.for_probes(0.0, 4).for_probes(0.0, 8).preset == training.SPARSE_RECIPE  # applied once
    assert training.BUDGETS["default+soap"].for_probes(0.0, 2).preset == "fast+soap"
    from pipeline.ablation import register_budget

    assert training.BUDGETS[register_budget(("soap",), 100)].for_probes(0.0, 4).preset == "fast+soap"


def test_the_training_counts_the_heights_of_the_probes_it_is_given(monkeypatch):
    """train() applies the rule itself to a budget that has not been applied: probes in
    two rows train the sparse preset, bit for bit as that preset named directly."""
    sparse = dataclasses.replace(BASE, name="sparsebase", learning_rate=1e-4)
    monkeypatch.setitem(PRESETS, BASE.name, BASE)
    monkeypatch.setitem(PRESETS, sparse.name, sparse)
    budget = Budget("test", BASE.name, iterations=12, checkpoint_every=10, monitor_seconds=1e9, log_every=1,
                    sparse_preset=sparse.name)
    problem = rows_problem()
    assert training.probe_heights(problem.probe_points[:, 1]) == 2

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
    now = train_stage.budget_for(training.BUDGETS["default"], directory / "probes.nc").settings()
    assert {"budget": recorded["budget"], "preset": recorded["preset"]} == now


# -- noise weights: each probe's misfit over its own noise variance -------------------------
def test_noise_weights_by_hand_are_the_inverse_noise_variances_with_each_terms_floor_kept():
    points = np.array([[-0.03, 0.2], [0.03, 0.2], [0.02, 0.5], [0.0, 0.7]])
    values = np.array([[0.0, 0.1, 0.02, 0.30],
                       [0.0, 1.0, 0.10, 0.10],
                       [0.0, 2.0, 0.40, 0.01],
                       [0.0, 2.0, 0.40, 0.001]])
    problem = TrainingProblem.from_arrays(SCENE, points, points, values, dtype=torch.float64, probe_noise=0.05)
    weighted = problem.with_noise_weights()
    # by hand, u_z: mean m^2 = (0.01 + 1 + 4 + 4) / 4 = 2.2525, floor 0.01 * 2.2525 = 0.022525;
    # each probe's whole weight goes as 1 / (m^2 + floor)
    whole = training._term_weights(weighted).numpy()
    inverse = 1.0 / (np.array([0.01, 1.0, 4.0, 4.0]) + 0.022525)
    np.testing.assert_allclose(whole[:, 1] / whole[0, 1], inverse / inverse[0], rtol=1e-12)
    # theta_s: the paper's lambda_Th = u0^2 / m is divided out, so again 1 / (m^2 + floor)
    theta = values[:, 3]
    inverse = 1.0 / (theta ** 2 + 0.01 * np.mean(theta ** 2))
    np.testing.assert_allclose(whole[:, 3] / whole[0, 3], inverse / inverse[0], rtol=1e-12)
    # u_x is exact zero everywhere: no variance to weigh by, factor 1
    np.testing.assert_array_equal(weighted.probe_weights[:, 0].numpy(), np.ones(4))
    # the true field's expected misfit per term is what it was
    for name, floor in training.noise_floors(problem).items():
        assert training.noise_floors(weighted)[name] == pytest.approx(floor, rel=1e-12)
    assert weighted.to(torch.float32).probe_weights.dtype == torch.float32
    assert problem.probe_weights is None


def test_noise_weighted_floors_are_what_the_true_field_reads_against_noisy_probes():
    problem, truth = noisy_problem(probes=20000)
    weighted = problem.with_noise_weights()

    def true_field(points):
        return training.Fields(*(torch.as_tensor(truth[:, k]) for k in range(4)))

    read, floors = training.data_losses(true_field, weighted), training.noise_floors(weighted)
    for name in ("loss_data_u_z", "loss_data_eps_s", "loss_data_theta_s"):
        assert float(read[name]) == pytest.approx(floors[name], rel=0.05)
    # the weights move the misfit's share onto the probes of small value: u_z's slowest
    # tenth of the probes weighs more than its fastest tenth
    u_z = problem.probe_values[:, 1].numpy()
    factor = weighted.probe_weights[:, 1].numpy()
    slow, fast = u_z < np.quantile(u_z, 0.1), u_z > np.quantile(u_z, 0.9)
    assert factor[slow].mean() > 10.0 * factor[fast].mean()


def test_a_weighted_mean_square_is_least_at_the_inverse_variance_weighted_mean():
    # a model that is one constant c per field: the weighted data term is least where
    # c = sum(w m) / sum(w), w = 1 / (m^2 + floor), not at the plain mean
    problem, _ = noisy_problem(probes=200)
    weighted = problem.with_noise_weights()
    m = problem.probe_values[:, 2].numpy()
    w = 1.0 / (m ** 2 + 0.01 * np.mean(m ** 2))
    best = float(np.sum(w * m) / np.sum(w))
    constant = torch.tensor(best, dtype=torch.float64, requires_grad=True)

    def field(points):
        zero = torch.zeros(points.shape[0], dtype=torch.float64)
        return training.Fields(zero, zero, constant + zero, zero + 1e-3)

    loss = training.data_losses(field, weighted)["loss_data_eps_s"]
    (gradient,) = torch.autograd.grad(loss, constant)
    assert abs(float(gradient)) < 1e-12
    assert abs(best - m.mean()) > 0.01            # and that is not the plain mean


def test_noise_weights_are_off_unless_asked_refuse_exact_probes_and_change_the_training_when_on(monkeypatch):
    problem, _ = noisy_problem(probes=40)
    off, _ = run(BASE, monkeypatch, problem=problem)
    preset = dataclasses.replace(BASE, name="weighted", noise_weights=True)
    on, _ = run(preset, monkeypatch, problem=problem)
    weighted, _ = run(BASE, monkeypatch, problem=problem.with_noise_weights())
    assert not same_weights(off, on)
    assert same_weights(on, weighted)
    assert "noise_weights" not in Budget("b", "fast", 10).settings()["preset"]
    assert PRESETS["fast+noiseweights"].noise_weights
    with pytest.raises(ValueError, match="state their noise"):
        small_problem().with_noise_weights()
    with pytest.raises(ValueError, match="do not combine"):
        run(dataclasses.replace(preset, name="rows", data_warmup_rows=True), monkeypatch, problem=problem)
