"""The package's errors: one base, two kinds that the command line maps to exit codes.

:class:`BadInput` (exit 2) means the user can fix the input: the message names the
problem and the fix. :class:`Failure` (exit 1) means the run could not produce a
result it can stand behind; the message says what failed and what to try.
"""
from __future__ import annotations


class CMError(Exception):
    """Base of every error cm_mitsuba raises on purpose."""


class BadInput(CMError, ValueError):
    """An input (file, mesh, spec, option) cannot be used as given."""


class Failure(CMError, RuntimeError):
    """A stage ran but its result is not good enough to hand to the user."""


class InvalidResult(Failure):
    """The fused output would be invalid (open, non-manifold, self-intersecting) or worse than
    the plain Boolean; what was written instead is named in the message."""
