"""Progress for a log file: when stderr is not a terminal (``nohup``, a batch job), a
tqdm bar would write one carriage-returned line that a log shows only at the end, so
long stages print a plain line every PROGRESS_LOG_SECONDS instead. On a terminal they
keep their bar; ``--quiet`` silences both."""

from __future__ import annotations

import sys
import time
from typing import Callable

#: Wall time between two progress lines in a log (s).
PROGRESS_LOG_SECONDS = 30.0


def on_terminal() -> bool:
    return sys.stderr.isatty()


def duration_text(seconds: float) -> str:
    """A wall time as h:mm:ss."""
    minutes, seconds = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}"


def eta_text(done: float, total: float, elapsed: float) -> str:
    """Remaining wall time at the rate so far, as h:mm:ss ("?" before any progress)."""
    if done <= 0.0 or elapsed <= 0.0:
        return "?"
    return duration_text(max(total - done, 0.0) * elapsed / done)


class LogLines:
    """Prints ``describe()`` on stderr at most every ``interval`` seconds of wall time
    (and always for :meth:`final`), each line prefixed by ``label``."""

    def __init__(self, label: str, interval: float = PROGRESS_LOG_SECONDS,
                 clock: Callable[[], float] = time.monotonic, stream=None):
        self.label, self.interval, self.clock = label, interval, clock
        self.stream = stream if stream is not None else sys.stderr
        self.started = self.last = clock()

    def elapsed(self) -> float:
        return self.clock() - self.started

    def maybe(self, describe: Callable[[], str]) -> None:
        now = self.clock()
        if now - self.last >= self.interval:
            self.last = now
            self.final(describe())

    def final(self, text: str) -> None:
        print(f"{self.label}: {text}", file=self.stream, flush=True)
