"""Errors that carry a one-line, user-facing message.

`BadInput` is raised for anything a user handed in (a scene file, a field file, a
command-line value); the `pipeline` command turns it into exit status 2 and one line
on stderr. `SolverFailure` is raised when a computation cannot go on (a divergence
that step cuts could not cure); it names the scene, the time, the variable and why.
`PhysicalJam`, a `SolverFailure`, marks a stop that the physics of the scene causes.
"""


class BadInput(ValueError):
    """A user input is wrong; the message names the file, the key and the problem."""


class SolverFailure(RuntimeError):
    """A solve stopped: the message names the scene, the time, the variable and why."""


class PhysicalJam(SolverFailure):
    """A solve stopped because the flow the scene asks for cannot exist (solids that
    cannot reach the outlet pile up), not because a step diverged: the message says
    which physical limit and by how much."""
