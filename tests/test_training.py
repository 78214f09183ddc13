"""Losses, the dynamic weight, presets, and the loop: resume, non-finite recovery."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch

from cfd.scene import load_scene
from pinn import losses, recipes, training, weighting
from pinn.network import GranularPINN
from pinn.recipes import BUDGETS, Budget, DynamicWeight, PRESETS
from pinn.losses import TrainingProblem, data_losses, total_loss
from pinn.training import train

SCENE = load_scene("pipe")


def small_problem(seed: int = 0, collocation: int = 300, probes: int = 40) -> TrainingProblem:
    rng = np.random.default_rng(seed)

    def uniform(n):
        return np.stack([rng.uniform(-0.06, 0.06, n), rng.uniform(0.0, 0.84, n)], axis=1)

    points = uniform(probes)
    values = np.stack([np.zeros(probes), 2.0 * (1.0 - (points[:, 0] / 0.06) ** 2), np.full(probes, 0.1 + 0.3 * (1 - (points[:, 0] / 0.06) ** 2)),
                       np.full(probes, 1e-3)], axis=1)
    return TrainingProblem.from_arrays(SCENE, uniform(collocation), points, values, dtype=torch.float64)


def small_model(seed: int = 0) -> GranularPINN:
    return GranularPINN.for_scene(SCENE, generator=torch.Generator().manual_seed(seed),
                                  hidden_layers=2, hidden_width=16).double()


@pytest.fixture(autouse=True)
def test_preset(monkeypatch):
    """The fast recipe without its data warm-up, so that a few steps exercise the physics."""
    monkeypatch.setitem(PRESETS, "test_fast", dataclasses.replace(PRESETS["fast"], data_warmup=0, warmup=5))


TEST_BUDGET = Budget("test", "test_fast", iterations=30, checkpoint_every=10, monitor_seconds=1e9, log_every=5)


def test_dynamic_weight_follows_the_papers_schedule():
    weight = DynamicWeight()
    assert weight.data_weight(0, 1000) == pytest.approx(0.3 + 0.4 / (1 + math.exp(-5)))
    assert weight.data_weight(500, 1000) == pytest.approx(0.5)
    assert weight.data_weight(1000, 1000) == pytest.approx(0.3 + 0.4 / (1 + math.exp(5)))
    values = [weight.data_weight(k, 100) for k in range(101)]
    assert all(a > b for a, b in zip(values, values[1:]))


def test_presets_and_budgets():
    assert PRESETS["paper"].learning_rate == 1e-4 and PRESETS["paper"].schedule == "constant"
    assert PRESETS["paper"].batch_size is None
    fast = PRESETS["fast"]
    assert fast.learning_rate_at(fast.warmup, 10 ** 7) == pytest.approx(fast.learning_rate, rel=1e-3)
    assert fast.learning_rate_at(0, 1000) < fast.learning_rate / 10  # warm-up
    assert fast.learning_rate_at(1000, 1000) == pytest.approx(fast.final_learning_rate)
    assert {"quick", "default", "paper"} <= set(BUDGETS)
    assert BUDGETS["paper"].preset == "paper"
    for budget in BUDGETS.values():
        assert budget.preset in PRESETS


def test_data_loss_vanishes_on_the_models_own_values_and_weights_temperature():
    model = small_model()
    problem = small_problem()
    with torch.no_grad():
        fields = model(problem.probe_points)
    exact = TrainingProblem(SCENE, problem.collocation, problem.probe_points,
                            torch.stack(list(fields), dim=1))
    assert float(data_losses(model, exact)["loss_data"].detach()) == 0.0
    # one temperature off by d: lambda_Th (d / u0^2)^2 / P with lambda_Th = u0^2 / Th'
    shifted = exact.probe_values.clone()
    d = 1e-4
    shifted[0, 3] += d
    parts = data_losses(model, TrainingProblem(SCENE, exact.collocation, exact.probe_points, shifted))
    u0 = SCENE.inlet.u_z
    expected = (u0 ** 2 / float(shifted[0, 3])) * (d / u0 ** 2) ** 2 / shifted.shape[0]
    assert float(parts["loss_data_theta_s"].detach()) == pytest.approx(expected, rel=1e-9)


def test_weighted_total_by_hand_and_in_its_limits():
    """Physics terms 1, 2, 3, 4 (sum 10), data 20: w_data = 0.25 gives
    0.75 * 10 + 0.25 * 20 = 12.5; w_data = 1 the data alone, 0 the physics alone."""
    terms = {name: torch.tensor(value) for name, value in
             zip([*losses.PHYSICS_TERMS, "loss_data"], (1.0, 2.0, 3.0, 4.0, 20.0))}
    assert float(losses.weighted_total(terms, 0.25)["loss"]) == 12.5
    assert float(losses.weighted_total(terms, 1.0)["loss"]) == 20.0
    assert float(losses.weighted_total(terms, 0.0)["loss"]) == 10.0


def test_total_loss_is_the_weighted_total_of_the_loss_terms():
    model, problem = small_model(), small_problem()
    terms = total_loss(model, problem, problem.collocation, 0.7)
    assert set(losses.PHYSICS_TERMS) | {"loss_data", "loss"} <= set(terms)
    assert all(float(terms[name]) > 0.0 for name in losses.PHYSICS_TERMS)


def test_training_reduces_the_loss_and_hands_out_checkpoints():
    model, problem = small_model(), small_problem()
    states = []
    result = train(model, problem, TEST_BUDGET, seed=1, checkpoint=lambda s: states.append(copy.deepcopy(s)),
                   progress=False)
    assert result.iterations == 30
    assert [s["step"] for s in states] == [10, 20, 30]
    log = result.state["history"]["log"]
    assert log["step"] == [5, 10, 15, 20, 25, 30]
    assert log["loss"][-1] < log["loss"][0]
    assert log["w_data"][0] > log["w_data"][-1]


def test_resume_equals_uninterrupted():
    problem = small_problem()
    straight = small_model()
    train(straight, problem, TEST_BUDGET, seed=3, progress=False)

    interrupted = small_model()
    saved = []
    train(interrupted, problem, TEST_BUDGET, seed=3, progress=False, stop_after=15,
          checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    assert saved[-1]["step"] == 15
    resumed = small_model(seed=99)  # different initial weights: everything must come from the state
    result = train(resumed, problem, TEST_BUDGET, seed=3, state=saved[-1], progress=False)
    assert result.iterations == 30
    for a, b in zip(straight.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def test_non_finite_loss_restores_the_last_good_state_and_lowers_the_rate(monkeypatch):
    calls = {"n": 0}
    original = losses.weighted_total

    def flaky(terms, w_data):
        terms = original(terms, w_data)
        calls["n"] += 1
        if calls["n"] == 17:
            terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(weighting, "weighted_total", flaky)
    model, problem = small_model(), small_problem()
    result = train(model, problem, TEST_BUDGET, seed=0, progress=False, snapshot_every=10)
    events = result.state["history"]["events"]
    assert events["step"] == [16] and events["restored_to"] == [10]
    assert events["learning_rate_factor"] == [0.5]
    assert result.iterations == 30
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())
    assert result.state["lr_factor"] == 0.5


def test_monitor_is_recorded_against_wall_time():
    budget = Budget("test", "test_fast", iterations=12, checkpoint_every=100, monitor_seconds=0.0, log_every=4)
    model, problem = small_model(), small_problem()
    result = train(model, problem, budget, progress=False, monitor=lambda m: {"l2_u_z": 0.5})
    monitor = result.state["history"]["monitor"]
    assert monitor["step"][0] == 0 and monitor["step"][-1] == 12
    assert len(monitor["l2_u_z"]) == len(monitor["wall_s"]) == len(monitor["step"])
    assert monitor["wall_s"] == sorted(monitor["wall_s"])


def test_a_time_cap_stops_early_and_records_it():
    budget = Budget("test", "test_fast", iterations=50, checkpoint_every=100, monitor_seconds=1e9)
    model, problem = small_model(), small_problem()
    result = train(model, problem, budget, progress=False, max_wall_s=0.0)
    assert result.iterations == 1
    assert result.state["history"]["events"]["reason"] == ["--max-minutes: stopped at step 1 of 50"]


def test_a_budget_trains_every_step_however_slow_the_machine(monkeypatch):
    """A clock that jumps 100 s a call (a machine thousands of times slower than this one,
    or one under load): every budget, ``quick`` included, trains its full count and ends
    on the weights an undisturbed clock gives."""
    import time as clock

    budget = dataclasses.replace(BUDGETS["quick"], preset="test_fast", iterations=30, compile=False,
                                 monitor_seconds=1e9)
    calm = train(small_model(), small_problem(), budget, progress=False)
    ticks = {"t": 0.0}

    def slow():
        ticks["t"] += 100.0
        return ticks["t"]

    monkeypatch.setattr(clock, "perf_counter", slow)
    model = small_model()
    loaded = train(model, small_problem(), budget, progress=False)
    assert loaded.iterations == calm.iterations == 30
    assert loaded.state["history"]["events"]["step"] == []
    assert loaded.wall_s > recipes.FIXED_BUDGET_RECORD["quick"]["max_wall_s"]   # past the retired guard
    assert all(torch.equal(a, b) for a, b in zip(calm.state["model"].values(), loaded.state["model"].values()))


def test_lbfgs_polish_resumes_exactly_and_lowers_the_loss(monkeypatch):
    monkeypatch.setitem(PRESETS, "polish", recipes.Preset("polish", 2e-3, batch_size=128, polish_iterations=10))
    budget = Budget("test", "polish", iterations=30, checkpoint_every=100, monitor_seconds=1e9, log_every=1)
    problem = small_problem()
    straight = small_model()
    result = train(straight, problem, budget, seed=2, progress=False)
    log = result.state["history"]["log"]
    assert log["learning_rate"][20] == 1.0 and log["learning_rate"][19] != 1.0  # steps 21.. are L-BFGS
    assert log["loss"][-1] < log["loss"][20]
    assert "polish_optimizer" in result.state

    saved = []
    train(small_model(), problem, budget, seed=2, progress=False, stop_after=25,
          checkpoint=lambda s: saved.append(copy.deepcopy(s)))
    resumed = small_model(seed=5)
    train(resumed, problem, budget, seed=2, state=saved[-1], progress=False)
    for a, b in zip(straight.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def test_data_warmup_fits_the_probes_alone_then_hands_over_to_the_physics(monkeypatch):
    monkeypatch.setitem(PRESETS, "warm", dataclasses.replace(PRESETS["fast"], data_warmup=10, warmup=0,
                                                             batch_size=64))
    budget = Budget("test", "warm", iterations=14, checkpoint_every=100, monitor_seconds=1e9, log_every=1)
    model, problem = small_model(), small_problem()
    log = train(model, problem, budget, progress=False).state["history"]["log"]
    assert all(value == 0.0 for value in log["loss_mass"][:10]) and log["loss_mass"][10] > 0.0
    assert all(w == 1.0 for w in log["w_data"][:10]) and log["w_data"][10] < 0.75
    assert log["loss"][9] < log["loss"][0]  # the warm-up objective


def test_warmup_objective_by_hand():
    """On probes equal to the model's own values the warm-up loss is 0; with one of P
    probe temperatures e times the model's, ln Th - ln Th' = -1 there, so the loss is
    exactly 1 / P (the velocity and fraction terms stay 0), and the physics terms
    are zero throughout the warm-up."""
    model, problem = small_model(), small_problem()
    with torch.no_grad():
        values = torch.stack(list(model(problem.probe_points)), dim=1)
    exact = TrainingProblem(SCENE, problem.collocation, problem.probe_points, values)
    assert float(losses.warmup_terms(model, exact)["loss"]) == pytest.approx(0.0, abs=1e-24)
    hotter = values.clone()
    hotter[3, 3] *= math.e
    terms = losses.warmup_terms(model, TrainingProblem(SCENE, problem.collocation, problem.probe_points, hotter))
    assert float(terms["loss"]) == pytest.approx(1.0 / values.shape[0], rel=1e-12)
    assert all(float(terms[name]) == 0.0 for name in losses.PHYSICS_TERMS)


def test_the_pace_watch_says_once_what_the_rest_of_the_run_needs_and_where_a_cap_stops_it():
    """24000 steps: from the first physics step (start 5000) the watch waits one window
    (a compile) and says after the second what the remaining steps need here; under a
    17 min cap, 75 ms a step is said to stop near the step the cap reaches, 30 ms is not."""
    clock = {"t": 0.0}

    def run(limit, seconds_per_step, start=5000):
        clock["t"] = 0.0
        watch, said = training.PaceWatch(limit, 24000, start, lambda: clock["t"]), []
        for step in range(1, start + 3 * int(training.PACE_WINDOW_S / seconds_per_step) + 10):
            clock["t"] += 0.001 if step <= start else seconds_per_step
            message = watch.check(step)
            if message is not None:
                said.append((step, message))
        return said

    said = run(None, 0.030)
    assert len(said) == 1
    step, message = said[0]
    assert step == pytest.approx(5000 + 2 * training.PACE_WINDOW_S / 0.030, abs=3)
    remaining = 24000 - step
    assert f"30.0 ms a step its remaining {remaining} steps need about {round(remaining * 0.030 / 60)} min" \
        in message and "--max-minutes" not in message
    assert "--max-minutes" not in run(17 * 60.0, 0.030)[0][1]
    capped = run(17 * 60.0, 0.075)[0][1]
    reach = int(capped.split("near step ")[1])
    elapsed = 5000 * 0.001 + 2 * training.PACE_WINDOW_S
    assert reach == pytest.approx(5000 + 2 * training.PACE_WINDOW_S / 0.075 + (17 * 60 - elapsed) / 0.075, rel=0.01)


def test_training_says_its_pace_with_progress_off(monkeypatch, capsys):
    monkeypatch.setattr(training, "PACE_WINDOW_S", 0.0)
    budget = Budget("test", "test_fast", iterations=10 ** 7, checkpoint_every=100, monitor_seconds=1e9)
    train(small_model(), small_problem(), budget, progress=False, stop_after=6, label="results/pipe/case")
    lines = [line for line in capsys.readouterr().err.splitlines() if "ms a step" in line]
    assert len(lines) == 1 and lines[0].startswith("train results/pipe/case: at ")
    assert "need about" in lines[0] and "--max-minutes" not in lines[0]
