"""Exception classes and the exit codes the command line maps them to.

Every error a user can cause or meet ends the run with one line naming the
cause; the class decides the exit code (see the README's table).
"""
from __future__ import annotations


class MpisphError(Exception):
    """Base class: an error with a one-line, user-facing message."""

    exit_code = 1
    collective = True
    """Raised on every rank alike (rank 0 prints it); False: on this rank alone, where
    the others may be waiting inside a collective call (the command line prints it
    for this rank and aborts the run: no hang)."""


class CaseError(MpisphError):
    """A broken case file or command line: detected before any work starts."""

    exit_code = 2


class SolverError(MpisphError):
    """Numerical failure: NaN/inf, a diverging or stalled KSP, dt below its floor."""

    exit_code = 3


class OutputError(MpisphError):
    """The output directory cannot be written (permissions, full disk, existing run)."""

    exit_code = 4


class DecompositionError(MpisphError):
    """The rank count or particle distribution cannot be used."""

    exit_code = 5
