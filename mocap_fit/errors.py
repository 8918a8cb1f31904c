"""Error types of mocap-fit.

Every problem with a user's input is raised as :class:`InputError`, whose message is one line that
names the file and the problem. The CLI prints that line, exits with code 2 and shows a traceback
only with ``--debug``.
"""

from __future__ import annotations

from pathlib import Path


class MocapFitError(Exception):
    """Base class of the errors mocap-fit raises on purpose."""


class InputError(MocapFitError):
    """Bad input: a file that cannot be read, a wrong value, a missing marker.

    Parameters
    ----------
    source : path or str or None
        The file (or option) the problem is in; it starts the message.
    problem : str
        What is wrong, in one line.
    """

    def __init__(self, source: str | Path | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = " ".join(str(problem).split())
        super().__init__(f"{self.source}: {self.problem}" if self.source else self.problem)
