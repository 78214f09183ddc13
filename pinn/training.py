"""The training loop.

:func:`train` runs a :class:`pinn.recipes.Budget`: the data warm-up, Adam (or SOAP)
steps on the weighted loss (:mod:`pinn.losses`, :mod:`pinn.weighting`), and the
L-BFGS finish (:mod:`pinn.finish`). It never touches a file: it hands its complete
state (weights, optimiser state, RNG state, history) to a ``checkpoint`` callable and
accepts one back to resume. Because the learning rate is a pure function of the
iteration and the minibatches come from one seeded generator whose state is part of
that state, a resumed run repeats an uninterrupted one exactly. A non-finite loss or
gradient never reaches the weights: the loop restores the last good in-memory
snapshot, halves the learning rate and records the event in the history.

A budget is its steps: a run trains every one of them whatever the machine's speed.
``max_wall_s`` (the user's ``--max-minutes``) is the only thing that stops it early,
and the stop is recorded as an event.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from cfd.errors import SolverFailure
from cfd.scene import Scene
from pinn.finish import Polish, all_finite
from pinn.losses import LOSS_TERMS, TrainingProblem, compiled_loss_terms, probe_heights, residual_function, \
    warmup_terms
from pinn.network import Fields, GranularPINN
from pinn.recipes import BUDGETS, PRESETS, Budget, Preset
from pinn.sampling import CollocationSampler
from pinn.weighting import make_weighting

#: The keyword arguments of :class:`GranularPINN` that a preset decides, and the preset
#: fields that hold them.
NETWORK_FIELDS = {"mirror": "mirror", "mirror_form": "mirror_form"}


def network_options(preset: Preset) -> dict:
    """Keyword arguments of :class:`GranularPINN` that the preset decides."""
    return {option: getattr(preset, name) for option, name in NETWORK_FIELDS.items()}


def recorded_network_options(record: dict) -> dict:
    """:func:`network_options` of a preset as a model.h5 records it (``settings_json``'s
    ``preset``): a field the record lacks takes the :class:`Preset` default, so that an
    empty record is the paper's network."""
    defaults = {f.name: f.default for f in dataclasses.fields(Preset)}
    return {option: record.get(name, defaults[name]) for option, name in NETWORK_FIELDS.items()}


def build_model(scene: Scene, preset: Preset, generator: torch.Generator | None = None) -> GranularPINN:
    """The network for ``preset``."""
    return GranularPINN.for_scene(scene, generator=generator, **network_options(preset))


@torch.no_grad()
def predict(model: GranularPINN, points: torch.Tensor, batch: int = 16384) -> dict[str, np.ndarray]:
    """Values of the four fields at ``points`` (N, 2), as float64 numpy arrays."""
    points = points.to(next(model.parameters()).dtype)  # float64 weights after a float64 finish
    chunks = [model(points[start:start + batch]) for start in range(0, points.shape[0], batch)]
    return {name: torch.cat([getattr(c, name) for c in chunks]).double().cpu().numpy()
            for name in Fields._fields}


@dataclass
class TrainingResult:
    """What a finished (or stopped) run returns; ``state`` is the final checkpoint state."""

    state: dict
    iterations: int
    wall_s: float


def new_history() -> dict[str, list]:
    """Empty history: per-log-step loss terms, per-monitor accuracy, events."""
    return {
        "log": {key: [] for key in ("step", "wall_s", "learning_rate", "w_data", *LOSS_TERMS)},
        "monitor": {"step": [], "wall_s": []},
        "events": {"step": [], "restored_to": [], "learning_rate_factor": [], "reason": []},
    }


def make_optimizer(model: GranularPINN, preset: Preset) -> torch.optim.Optimizer:
    if preset.optimizer == "adam":
        return torch.optim.Adam(model.parameters(), lr=preset.learning_rate)
    if preset.optimizer == "soap":
        from pytorch_optimizer import SOAP

        return SOAP(model.parameters(), lr=preset.learning_rate, weight_decay=0.0,
                    precondition_frequency=preset.soap_precondition_every)
    raise ValueError(f"unknown optimizer {preset.optimizer!r} (preset {preset.name}): adam or soap")


class ProgressLines:
    """Training progress as a plain line on stderr every ``interval`` seconds (for a
    log file, where a tqdm bar shows only at the end): step, loss, w_data, steps/s
    over the last interval (the data warm-up runs several times faster than the
    physics phase, so a rate since the start would promise too early an end), ETA."""

    def __init__(self, label: str, total: int, start_step: int, interval: float = 30.0,
                 clock: Callable[[], float] = time.perf_counter):
        self.label, self.total, self.interval, self.clock = label, total, interval, clock
        self.last = clock()
        self.last_step = start_step

    def maybe(self, step: int, log: dict, w_data: float) -> None:
        now = self.clock()
        if now - self.last < self.interval:
            return
        rate = (step - self.last_step) / max(now - self.last, 1e-9)
        self.last, self.last_step = now, step
        remaining = (self.total - step) / rate if rate > 0 else float("nan")
        loss = log["loss"][-1] if log.get("loss") else float("nan")
        print(f"{self.label}: step {step} / {self.total}, loss {loss:.3e}, w_data {w_data:.3f}, "
              f"{rate:.1f} steps/s, ETA {remaining / 60:.1f} min", file=sys.stderr, flush=True)


#: The pace a run's length is projected from: the first window of ``PACE_WINDOW_S``
#: seconds of the physics phase after its one-off torch.compile.
PACE_WINDOW_S = 30.0


class PaceWatch:
    """Says once, from the first physics steps, how long the rest of the run needs here,
    and, under a ``limit`` (``--max-minutes``), near which step the limit will stop it.
    The physics phase runs several times slower than the data warm-up, so the watch
    starts its window at ``start`` (the first physics step) and skips one window for
    the compilation."""

    def __init__(self, limit: float | None, total: int, start: int, wall: Callable[[], float]):
        self.limit, self.total, self.start, self.wall = limit, total, start, wall
        self.mark: tuple[float, int] | None = None
        self.windows = 0
        self.said = False

    def check(self, step: int) -> str | None:
        """The pace line, the first time a window of physics steps has passed; else None."""
        if self.said or step <= self.start:
            return None
        now = self.wall()
        if self.mark is None:
            self.mark = (now, step)
            return None
        if now - self.mark[0] < PACE_WINDOW_S or step <= self.mark[1]:
            return None
        seconds_per_step = (now - self.mark[0]) / (step - self.mark[1])
        self.mark, self.windows = (now, step), self.windows + 1
        if self.windows < 2:
            return None
        self.said = True
        needed = (self.total - step) * seconds_per_step
        text = (f"at {1e3 * seconds_per_step:.1f} ms a step its remaining {self.total - step} steps need about "
                f"{needed / 60:.0f} min here")
        if self.limit is not None and now + needed > self.limit:
            reach = step + int(max(self.limit - now, 0.0) / seconds_per_step)
            text += f"; --max-minutes ({self.limit / 60:g} min) will stop it near step {reach}"
        return text


class _Run:
    """The mutable state of one training and the steps that change it (:func:`train`)."""

    def __init__(self, model, problem, budget, preset, seed, checkpoint, monitor, max_wall_s, snapshot_every):
        self.model, self.budget, self.preset, self.seed = model, budget, preset, seed
        self.checkpoint, self.monitor, self.max_wall_s = checkpoint, monitor, max_wall_s
        self.snapshot_every = snapshot_every
        self.total = budget.iterations
        if preset.walls:
            problem = problem.with_walls()
        self.problem = problem
        n_collocation = problem.collocation.shape[0]
        self.batch = preset.batch_size if preset.batch_size and preset.batch_size < n_collocation else None
        self.optimizer = make_optimizer(model, preset)
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        residuals_of = residual_function(budget.residuals, preset.residual_scaling)
        self.compute_terms = compiled_loss_terms(model, problem, budget.compile, residuals_of)
        self.polish_start = self.total - min(preset.polish_iterations, self.total)
        self.polish = Polish(model, problem, preset, self.polish_start, self.compute_terms, budget.compile,
                             residuals_of)
        self.weighting = make_weighting(preset, model, problem, self.total)
        self.sampler = CollocationSampler(problem, self.batch)
        self.step, self.lr_factor, self.wall_offset, self.failures = 0, 1.0, 0.0, 0
        self.history = new_history()
        self.last_good: dict | None = None  # the snapshot a non-finite step restores (train sets it)
        self.started = time.perf_counter()

    def restore(self, state: dict) -> None:
        """Continue from a state of an earlier ``checkpoint`` call."""
        if "polish_optimizer" in state:
            self.polish.promote()  # before the weights, so that float64 ones are not rounded
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.step, self.lr_factor = int(state["step"]), float(state["lr_factor"])
        self.wall_offset = float(state["wall_s"])
        self.history = copy.deepcopy(state["history"])
        if "weighting" in state:
            self.weighting.load_state_dict(state["weighting"])
        if "polish_optimizer" in state:
            self.polish.load_state_dict(state)

    def wall(self) -> float:
        return self.wall_offset + time.perf_counter() - self.started

    def full_state(self) -> dict:
        weighting = self.weighting.state_dict()
        return {
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(), "step": self.step, "lr_factor": self.lr_factor,
            "wall_s": self.wall(), "history": self.history, "seed": self.seed, "budget": self.budget.name,
            "preset": self.preset.name, "iterations": self.total, **self.polish.state_dict(),
            **({"weighting": weighting} if weighting else {}),
        }

    def snapshot(self) -> dict:
        return {"model": copy.deepcopy(self.model.state_dict()),
                "optimizer": copy.deepcopy(self.optimizer.state_dict()),
                "generator": self.generator.get_state().clone(), "step": self.step, "lr_factor": self.lr_factor}

    def record_monitor(self) -> None:
        if self.monitor is None:
            return
        was_training = self.model.training
        self.model.eval()
        numbers = self.monitor(self.model)
        self.model.train(was_training)
        record = self.history["monitor"]
        record["step"].append(self.step)
        record["wall_s"].append(self.wall())
        for key, number in numbers.items():
            record.setdefault(key, []).append(float(number))

    def record_event(self, restored_to: int, reason: str) -> None:
        events = self.history["events"]
        events["step"].append(self.step)
        events["restored_to"].append(restored_to)
        events["learning_rate_factor"].append(self.lr_factor)
        events["reason"].append(reason)

    def log(self, terms: dict, w_data: float, learning_rate: float, end: int) -> None:
        if self.step % self.budget.log_every and self.step != end:
            return
        log = self.history["log"]
        log["step"].append(self.step)
        log["wall_s"].append(self.wall())
        log["learning_rate"].append(learning_rate)
        log["w_data"].append(w_data)
        for key in LOSS_TERMS:
            log[key].append(float(terms[key].detach()))
        for key, number in self.weighting.log_entries().items():
            log.setdefault(key, []).append(float(number))

    def finish_step(self):
        """One L-BFGS iteration of the finish; (terms, w_data, 1.0), or None after a
        non-finite loss (the last snapshot restored and the finish stopped)."""
        self.polish.prepare(self.step, self.generator, self.batch or self.problem.collocation.shape[0])
        step = self.step
        polished = self.polish.step(lambda found: self.weighting.weigh(found, step, self.total))
        if polished is None:
            self.model.load_state_dict(self.last_good["model"])
            self.record_event(self.last_good["step"], "non-finite loss in the L-BFGS polish: polish stopped")
            self.step = self.last_good["step"]
            self.polish.stop()
            return None
        return (*polished, 1.0)

    def descent_step(self, max_failures: int):
        """One Adam (or SOAP) step; (terms, w_data, learning rate), or None after a
        non-finite loss or gradient (the last snapshot restored, the rate halved)."""
        learning_rate = self.preset.learning_rate_at(self.step, self.total) * self.lr_factor
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate
        self.optimizer.zero_grad(set_to_none=True)
        if self.step < self.preset.data_warmup:
            terms, w_data = warmup_terms(self.model, self.problem), 1.0
        else:
            points = self.sampler.draw(self.step, self.generator)
            terms, w_data = self.weighting.weigh(self.compute_terms(points), self.step, self.total, points=points)
        finite = bool(torch.isfinite(terms["loss"]))
        if finite:
            terms["loss"].backward()
            finite = all_finite(p.grad for p in self.model.parameters())
        if finite:
            self.optimizer.step()
            return terms, w_data, learning_rate
        self.failures += 1
        if self.failures > max_failures:
            raise SolverFailure(f"PINN training ({self.budget.name}): loss or gradient non-finite "
                                f"{self.failures} times in a row at step {self.step} even at learning-rate "
                                f"factor {self.lr_factor:g}")
        good = self.last_good
        self.model.load_state_dict(good["model"])
        self.optimizer.load_state_dict(good["optimizer"])
        self.generator.set_state(good["generator"])
        self.lr_factor = good["lr_factor"] * 0.5 ** self.failures
        self.record_event(good["step"], "non-finite loss or gradient")
        self.step = good["step"]
        return None


def train(
    model: GranularPINN,
    problem: TrainingProblem,
    budget: Budget,
    *,
    seed: int = 0,
    state: dict | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    monitor: Callable[[GranularPINN], dict[str, float]] | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    max_wall_s: float | None = None,
    snapshot_every: int = 100,
    max_failures: int = 8,
    label: str | None = None,
) -> TrainingResult:
    """Train ``model`` on ``problem`` for ``budget.iterations`` steps of the budget's
    preset for these probes (:meth:`Budget.for_probes`).

    ``state``: a state from an earlier ``checkpoint`` call to resume from.
    ``checkpoint(state)``: called every ``budget.checkpoint_every`` steps and at the end.
    ``monitor(model) -> {name: value}``: called about every ``budget.monitor_seconds``
    of wall time and at the end; its numbers go into ``history['monitor']``.
    ``stop_after``: stop (with a checkpoint) after this many steps in total, as an
    interruption would; the rest of the schedule is unchanged.
    ``max_wall_s``: the user's time cap (``--max-minutes``): the run stops at the first
    step past it, with an event in the history saying so.
    ``label``: what the run's messages name (its directory; the budget's name if None).
    """
    budget = budget.for_probes(problem.probe_noise, probe_heights(problem.probe_points[:, 1]))
    run = _Run(model, problem, budget, PRESETS[budget.preset], seed, checkpoint, monitor, max_wall_s,
               snapshot_every)
    if state is not None:
        run.restore(state)
    end = run.total if stop_after is None else min(run.total, stop_after)
    run.last_good = run.snapshot()
    if monitor is not None and not run.history["monitor"]["step"]:
        run.record_monitor()
    last_monitor = time.perf_counter()
    show = _Progress(progress, f"train {budget.name}", label or budget.name, run.total, run.step)
    pace = PaceWatch(max_wall_s, run.total, max(run.step, run.preset.data_warmup), run.wall)
    try:
        while run.step < end:
            polishing = run.step >= run.polish_start
            done = run.finish_step() if polishing else run.descent_step(max_failures)
            if done is None:
                show.rewind(run.step, run.history["events"]["reason"][-1])
                if polishing:
                    break
                continue
            terms, w_data, learning_rate = done
            run.step += 1
            if not polishing and run.failures and run.step > run.last_good["step"] + snapshot_every:
                run.failures = 0
            if run.step % snapshot_every == 0:
                run.last_good = run.snapshot()
            run.log(terms, w_data, learning_rate, end)
            show.step(run.step, run.history["log"], w_data, pace.check(run.step))
            if monitor is not None and time.perf_counter() - last_monitor >= budget.monitor_seconds:
                run.record_monitor()
                last_monitor = time.perf_counter()
            if checkpoint is not None and run.step % budget.checkpoint_every == 0 and run.step < end:
                checkpoint(run.full_state())
            if max_wall_s is not None and run.wall() > max_wall_s and run.step < end:
                run.record_event(run.step, f"--max-minutes: stopped at step {run.step} of {run.total}")
                show.say(f"--max-minutes ({max_wall_s / 60:g} min) reached at step {run.step} of {run.total}")
                break
    finally:
        show.close()
    if monitor is not None and run.history["monitor"]["step"][-1:] != [run.step]:
        run.record_monitor()
    final = run.full_state()
    if checkpoint is not None:
        checkpoint(final)
    return TrainingResult(final, run.step, final["wall_s"])


class _Progress:
    """A tqdm bar on a terminal, :class:`ProgressLines` in a log, nothing when off; the
    pace line and stops are said either way (a study's workers run with progress off)."""

    def __init__(self, enabled: bool, description: str, label: str, total: int, step: int):
        self.label, self.bar, self.lines = label, None, None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=step, desc=description, unit="it", dynamic_ncols=True,
                            mininterval=1.0)
        elif enabled:
            self.lines = ProgressLines(description, total, step)

    def say(self, message: str) -> None:
        if self.bar is not None:
            self.bar.write(message)
        else:
            print(message, file=sys.stderr, flush=True)

    def step(self, step: int, log: dict, w_data: float, pace: str | None) -> None:
        if self.bar is not None:
            if log["step"] and log["step"][-1] == step:
                self.bar.set_postfix({"loss": f"{log['loss'][-1]:.3e}", "data": f"{log['loss_data'][-1]:.2e}",
                                      "w_data": f"{w_data:.3f}"}, refresh=False)
            self.bar.update(1)
        if self.lines is not None:
            self.lines.maybe(step, log, w_data)
        if pace is not None:
            self.say(f"train {self.label}: {pace}")

    def rewind(self, step: int, reason: str) -> None:
        if self.bar is not None:
            self.bar.n = step
        self.say(f"train {self.label}: {reason}; restored step {step}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


__all__ = ["BUDGETS", "PRESETS", "Budget", "Preset", "TrainingProblem", "TrainingResult", "build_model",
           "predict", "train"]
