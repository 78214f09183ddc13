"""Progress a log file shows: a line every interval of wall time when stderr is not a
terminal (CFD and training), the ETA arithmetic, and silence with --quiet."""

import io as text_io

from pinn.training import ProgressLines
from pipeline import cfd_stage
from pipeline.progress import LogLines, eta_text
from cfd.scene import load_scene


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_log_lines_come_once_per_interval():
    clock, stream = Clock(), text_io.StringIO()
    lines = LogLines("cfd pipe", interval=30.0, clock=clock, stream=stream)
    for second in range(0, 95, 5):
        clock.now = float(second)
        lines.maybe(lambda: f"at {clock.now:.0f} s")
    assert stream.getvalue().splitlines() == ["cfd pipe: at 30 s", "cfd pipe: at 60 s", "cfd pipe: at 90 s"]


def test_eta_is_the_remaining_work_at_the_rate_so_far():
    assert eta_text(2.5, 10.0, 60.0) == "0:03:00"      # a quarter in a minute: three more
    assert eta_text(1.0, 10.0, 400.0) == "1:00:00"
    assert eta_text(0.0, 10.0, 5.0) == "?"


def test_training_lines_give_step_loss_w_data_rate_and_eta(capsys):
    clock = Clock()
    lines = ProgressLines("train default", total=1000, start_step=0, interval=30.0, clock=clock)
    clock.now = 10.0
    lines.maybe(100, {"loss": [0.5]}, 0.7)
    assert capsys.readouterr().err == ""
    clock.now = 40.0
    lines.maybe(400, {"loss": [0.25]}, 0.65)
    line = capsys.readouterr().err.strip()
    # 400 steps in 40 s: 10 steps/s, 600 to go: 1.0 min
    assert line == "train default: step 400 / 1000, loss 2.500e-01, w_data 0.650, 10.0 steps/s, ETA 1.0 min"
    clock.now = 100.0
    lines.maybe(550, {"loss": [0.2]}, 0.6)
    # the rate of the last interval only: 150 steps in 60 s, 450 to go: 3.0 min
    assert capsys.readouterr().err.strip().endswith("2.5 steps/s, ETA 3.0 min")


def test_the_cfd_stage_prints_lines_in_a_log_and_nothing_when_quiet(capsys, monkeypatch):
    monkeypatch.setattr("sys.stderr.isatty", lambda: False, raising=False)
    scene = load_scene("pipe_tiny")
    progress = cfd_stage._ProgressBar(scene, 0.0, enabled=True)
    assert progress.bar is None and progress.lines is not None
    progress.lines.interval = 0.0
    progress({"t": 1.0, "dt": 1e-2, "step": 50, "sweeps": 3, "change": 1e-5, "end": 10.0})
    err = capsys.readouterr().err
    assert err.startswith("cfd pipe_tiny: t = 1.0000 / 10 s, dt = 1.00e-02 s, step 50, sweeps 3")
    quiet = cfd_stage._ProgressBar(scene, 0.0, enabled=False)
    quiet({"t": 1.0, "dt": 1e-2, "step": 50, "sweeps": 3, "change": 1e-5, "end": 10.0})
    assert quiet.bar is None and quiet.lines is None and capsys.readouterr().err == ""
