"""Case files: the TOML schema, loading, validation and ``--set`` overrides.

A case is data.  :data:`SCHEMA` declares every section and key once (type,
default or required, allowed range or choices, a one-line meaning); the same
table drives validation and the README's reference (``python -m mpisph.case
--reference``).  A later feature adds a section by adding an entry (see
:func:`register_section`) and a key by adding a :class:`Key` to a section.

Every problem is a :class:`~mpisph.errors.CaseError` with a one-line message
that names where it comes from (the file, or ``--set``) and the dotted key, e.g.
``case.toml: unknown key 'time.ned' (did you mean 'time.end'?)``.

Usage::

    case = load_case("taylor_green.toml", ["time.end=0.5"])
    case.time.end, case.particles.spacing, case.domain.lower, case.phases[0].density
"""
from __future__ import annotations

import argparse
import difflib
import json
import keyword
import math
import os
import re
import sys
import textwrap
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from mpisph.errors import CaseError
from mpisph.reference import REFERENCE_COLUMNS
from mpisph.expressions import (
    CONSTANTS, COORDINATES, FUNCTIONS, RESERVED_NAMES, Expression, compile_expression)
from mpisph.kernel import SUPPORT

MAX_PARTICLES = 2e9
"""Largest particle count a case may ask for (box volume / spacing**dimension)."""

MAX_FILE_BYTES = 1_000_000
"""Largest case file read: a case is a page of text, not data."""

FICKIAN_DEFAULT = 0.5
"""Default A of the Fickian shift, D = A h^2 (chosen by the Taylor-Green study, README)."""

MIN_CELLS_PER_BOX = 4
"""Every box length must hold at least this many particle spacings."""

SEARCH_SKIN = 0.5
"""The pair search's skin, in units of h: it finds the pairs within (SUPPORT +
SEARCH_SKIN) h, so that the pairs stay valid while particles move less than half of it."""


def halo_width(h: float) -> float:
    """The decomposition's halo width: the pair search's radius, kernel support + skin.
    A periodic box length must be at least twice it (a particle's images on both sides
    of the box must not overlap: decomposition.Decomposition)."""
    return SUPPORT * h + SEARCH_SKIN * h

FIXED_STEPS_TOLERANCE = 1e-9
"""How far end/dt may be from a whole number (relative) for a fixed time.dt: round-off
(0.3 / 0.01 = 29.999999999999996), not a partial step."""

OVERRIDE_SOURCE = "--set"
"""How error messages name a value that came from the command line."""


# ---------------------------------------------------------------------------
# Schema building blocks
# ---------------------------------------------------------------------------

class _Required:
    """Marker default of a key that must be given."""

    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED = _Required()
"""Default of a key the case file must set."""


@dataclass(frozen=True)
class Range:
    """An interval of allowed numbers; ``None`` bounds are unbounded."""

    low: float | None = None
    high: float | None = None
    low_inclusive: bool = True
    high_inclusive: bool = True

    def contains(self, value: float) -> bool:
        if self.low is not None:
            if value < self.low or (value == self.low and not self.low_inclusive):
                return False
        if self.high is not None:
            if value > self.high or (value == self.high and not self.high_inclusive):
                return False
        return True

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            left = "[" if self.low_inclusive else "("
            right = "]" if self.high_inclusive else ")"
            return f"{left}{_number(self.low)}, {_number(self.high)}{right}"
        if self.low is not None:
            return f"{'>=' if self.low_inclusive else '>'} {_number(self.low)}"
        if self.high is not None:
            return f"{'<=' if self.high_inclusive else '<'} {_number(self.high)}"
        return "any"

    def phrase(self) -> str:
        """The range as it reads after 'must be': 'in (0, 1]' or '> 0'."""
        if self.low is not None and self.high is not None:
            return f"in {self}"
        return str(self)


def _number(value: float) -> str:
    """A bound written the way a user would write it (1 not 1.0, 1e-08)."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


POSITIVE = Range(0.0, None, low_inclusive=False)
DT_FLOOR_FRACTION = 1e-6
"""Default of time.dt_min, relative to the first adaptive step: a collapse by a factor
of a million is a blow-up (or a particle flung out), not a flow to follow."""
NON_NEGATIVE = Range(0.0, None)
UNIT_INTERVAL = Range(0.0, 1.0, low_inclusive=False)  # (0, 1]

SCALAR_TYPES = ("float", "int", "bool", "str", "expression")

# Which variables an expression key may use.
EXPRESSION_VARIABLES = {
    "space": "x, y[, z]",
    "spacetime": "x, y[, z], t",
    "constant": "no variables",
}


@dataclass(frozen=True)
class Key:
    """One key of a section.

    ``type`` is one of :data:`SCALAR_TYPES`; ``per_axis`` makes it an array of
    ``dimension`` such values (a scalar default is repeated on every axis).
    ``default`` is a value, :data:`REQUIRED`, ``None`` (optional: absent means
    ``None``), or a callable ``default(context)`` for computed defaults.
    ``fixed`` marks the names other tools rely on (★ in the reference).
    """

    type: str
    doc: str
    default: Any = REQUIRED
    per_axis: bool = False
    range: Range | None = None
    choices: tuple | None = None
    fixed: bool = False
    variables: str = "space"
    default_doc: str | None = None

    def __post_init__(self):
        if self.type not in SCALAR_TYPES:
            raise ValueError(f"unknown key type {self.type!r}")
        if self.type == "expression" and self.variables not in EXPRESSION_VARIABLES:
            raise ValueError(f"unknown expression variables {self.variables!r}")


@dataclass(frozen=True)
class FreeTable:
    """A table of user-chosen names, each holding a scalar of ``value_types``.

    ``check_name(name)`` returns a problem (text) or ``None`` if the name is fine.
    """

    doc: str
    value_types: tuple[str, ...]
    check_name: Callable[[str], str | None]
    name_doc: str = ""
    fixed: bool = False


@dataclass(frozen=True)
class Section:
    """One top-level table of the case file.

    * plain: ``keys`` maps names to :class:`Key` (or :class:`FreeTable` for a
      free-form sub-table such as ``[solver.options]``);
    * ``named``: ``[section.<name>]`` tables, each validated against ``keys``
      and built into ``record(name=..., **values)``; kept in file order;
    * ``free``: the whole section is a :class:`FreeTable` (``[parameters]``).

    ``required`` sections must appear; ``optional`` ones are ``None`` when
    absent (others are filled with defaults).  ``checks`` run after every
    section is validated, as ``check(sections, fail)`` where ``fail(path,
    problem)`` builds the CaseError (naming ``--set`` if that path came from it).
    """

    doc: str
    keys: dict[str, Key | FreeTable] = field(default_factory=dict)
    named: bool = False
    free: FreeTable | None = None
    required: bool = False
    optional: bool = False
    record: type | None = None
    checks: tuple[Callable[[dict[str, Any], Callable[[str, str], CaseError]], None], ...] = ()


# ---------------------------------------------------------------------------
# Typed values handed to the solver
# ---------------------------------------------------------------------------

class Settings:
    """Read-only attribute view of one validated section: ``case.time.end``."""

    __slots__ = ("_section", "_values")

    def __init__(self, section: str, values: Mapping[str, Any]):
        object.__setattr__(self, "_section", section)
        object.__setattr__(self, "_values", dict(values))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # slots not yet set (unpickling)
            raise AttributeError(name)
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(f"[{self._section}] has no key {name!r}") from None

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"[{self._section}] settings are read-only")

    def __getstate__(self):
        return (self._section, self._values)

    def __setstate__(self, state) -> None:
        object.__setattr__(self, "_section", state[0])
        object.__setattr__(self, "_values", state[1])

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)

    def __repr__(self) -> str:
        items = ", ".join(f"{k}={v!r}" for k, v in self._values.items())
        return f"Settings[{self._section}]({items})"


@dataclass(frozen=True)
class Phase:
    """One fluid: its name and constant properties (phase index = list position)."""

    name: str
    density: float
    viscosity: float


@dataclass(frozen=True, repr=False, eq=False)
class Case:
    """A validated case.  Sections are attributes: ``case.time.end``.

    ``raw`` is the validated table with defaults filled (JSON-serialisable, for
    ``summary.json``); ``text`` the file as read; ``overrides`` the ``--set``
    items applied.  Do not mutate ``raw``.
    """

    path: str
    text: str
    raw: dict[str, Any]
    overrides: tuple[str, ...]
    sections: Mapping[str, Any]

    def __getattr__(self, name: str) -> Any:
        if name != "sections" and name in self.sections:
            return self.sections[name]
        raise AttributeError(f"case has no section or attribute {name!r}")

    def __reduce__(self):
        # Section objects hold compiled expressions: rebuild from the text.
        return (parse_case, (self.text, self.path, self.overrides))

    @property
    def name(self) -> str:
        return self.sections["case"].name

    @property
    def dimension(self) -> int:
        return self.sections["case"].dimension

    @property
    def h(self) -> float:
        """Smoothing length h = h_over_dx * spacing."""
        return self.sections["particles"].h_over_dx * self.sections["particles"].spacing

    def data_path(self, name: str) -> str:
        """The path of a data file the case names (analytic.reference, interface.points):
        a relative one is relative to the case file's directory."""
        return os.path.join(os.path.dirname(os.path.abspath(self.path)), name)

    @property
    def box(self):
        """The computational box as :class:`mpisph.domain.Box`."""
        from mpisph.domain import Box

        domain = self.sections["domain"]
        return Box(domain.lower, domain.upper, domain.periodic)

    def __repr__(self) -> str:
        return f"Case(name={self.name!r}, path={self.path!r}, dimension={self.dimension})"


# ---------------------------------------------------------------------------
# Name checks of free-form tables and cross-key checks
# ---------------------------------------------------------------------------

_PETSC_OPTION_NAME = re.compile(r"^[A-Za-z0-9_]+$")
_PHASE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")
_CASE_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")


def _check_parameter_name(name: str) -> str | None:
    if not name.isidentifier() or keyword.iskeyword(name):
        return "is not a valid name (letters, digits and '_', not starting with a digit)"
    if name in RESERVED_NAMES:
        return ("shadows a built-in name (x, y, z, t, pi, e and the function names "
                "are reserved)")
    return None


def _check_petsc_option_name(name: str) -> str | None:
    if name.startswith("-"):
        return "must be written without the leading '-'"
    if not _PETSC_OPTION_NAME.match(name):
        return "is not a PETSc option name (letters, digits and '_' only)"
    return None


_PATH_ALIASES = (".", "..")
"""Names made of the allowed characters that still are no directory of their own: the
default output directory out/<name> would be out/ itself or the current directory."""


def _default_case_name(context: "_Validator") -> str:
    stem = re.sub(r"[^A-Za-z0-9_.+-]+", "_", context.stem)
    return stem if stem and stem not in _PATH_ALIASES else "case"


def _check_case_name(sections, fail) -> None:
    name = sections["case"].name
    if not _CASE_NAME.match(name):
        raise fail("case.name",
                   f"must use letters, digits, '_', '.', '+', '-' only, got {_describe(name)}")
    if name in _PATH_ALIASES:
        raise fail("case.name", f"must name a directory of its own (out/<name> is the default "
                   f"output directory), got {_describe(name)}")


def _check_domain(sections, fail) -> None:
    domain = sections["domain"]
    for axis, (low, high) in enumerate(zip(domain.lower, domain.upper)):
        if not high > low:
            raise fail("domain.upper",
                       f"must be greater than domain.lower on every axis (empty domain): "
                       f"upper[{axis}] = {_number(float(high))} "
                       f"<= lower[{axis}] = {_number(float(low))}")
        if not math.isfinite(high - low):
            raise fail("domain.upper", f"box length along {COORDINATES[axis]} is not finite")


def _check_particles(sections, fail) -> None:
    spacing = sections["particles"].spacing
    lengths = sections["domain"].upper - sections["domain"].lower
    for axis, length in enumerate(lengths):
        if length < MIN_CELLS_PER_BOX * spacing:
            minimum = MIN_CELLS_PER_BOX * spacing
            raise fail("particles.spacing",
                       f"= {_number(spacing)} is too large for the box: every box length must be "
                       f"at least {MIN_CELLS_PER_BOX} * spacing = {_number(minimum)}, "
                       f"got {_number(float(length))} along {COORDINATES[axis]}")
    h_over_dx = sections["particles"].h_over_dx
    halo = halo_width(h_over_dx * spacing)
    for axis, (length, periodic) in enumerate(zip(lengths, sections["domain"].periodic)):
        if periodic and length < 2.0 * halo:
            largest = float(length) / (2.0 * halo_width(h_over_dx))
            raise fail("particles.spacing",
                       f"= {_number(spacing)} with particles.h_over_dx = {_number(h_over_dx)} is "
                       f"too large for the box: a periodic box length must be at least twice the "
                       f"halo width {SUPPORT + SEARCH_SKIN:g} h = {halo:.6g} (kernel support "
                       f"{SUPPORT:g} h + search skin {SEARCH_SKIN:g} h), got {_number(float(length))} "
                       f"along {COORDINATES[axis]}: spacing must be <= {largest:.6g} at this "
                       f"h_over_dx", also=("particles.h_over_dx", "domain"))
    count = float(np.prod(lengths / spacing))
    if not count <= MAX_PARTICLES:
        raise fail("particles.spacing",
                   f"= {_number(spacing)} gives about {count:.3g} particles "
                   f"(box volume / spacing^{len(lengths)}), "
                   f"more than the limit of {MAX_PARTICLES:.0e}")


def _check_time(sections, fail) -> None:
    time = sections["time"]
    if time.dt is not None and time.dt > time.end:
        raise fail("time.dt", f"must be <= time.end ({_number(time.end)}), got {_number(time.dt)}")
    if time.dt is not None and time.dt_min is not None and time.dt < time.dt_min:
        raise fail("time.dt", f"= {_number(time.dt)} is below time.dt_min = {_number(time.dt_min)}")
    if time.dt is not None:
        _check_fixed_steps(time, fail)


def _check_fixed_steps(time, fail) -> None:
    """A fixed step must divide time.end: the run takes round(end/dt) steps, so any other
    dt ends it short of time.end or past it (end = 1, dt = 0.4: at t = 0.8).  Not when
    time.max_steps stops the run first, at or before time.end."""
    steps = time.end / time.dt
    if not math.isfinite(steps):
        raise fail("time.dt", f"= {_number(time.dt)} is too small for time.end = "
                   f"{_number(time.end)}: end/dt is not a finite number of steps")
    whole = round(steps)
    if abs(steps - whole) <= FIXED_STEPS_TOLERANCE * steps:
        return
    if time.max_steps and time.max_steps <= math.floor(steps):
        return
    shorter, longer = time.end / math.ceil(steps), time.end / math.floor(steps)
    raise fail("time.dt", f"= {_number(time.dt)} does not divide time.end = {_number(time.end)} "
               f"(end/dt = {steps:.6g}): the run would stop after {whole} steps at t = "
               f"{whole * time.dt:.6g}; use time.dt = time.end / N (e.g. {_number(shorter)} or "
               f"{_number(longer)}), or time.max_steps <= {math.floor(steps)} to stop earlier",
               also=("time.end", "time.max_steps"))


def _check_phases(sections, fail) -> None:
    if not sections["phases"]:
        raise fail("phases", "needs at least one [phases.<name>] table")



_PLATE_KINDS = ("poiseuille", "two_layer_poiseuille")      # plates normal to y, force along x
_GRAVITY_KINDS = ("hydrostatic", "rayleigh_taylor", "dam_break", "rising_bubble")
_TWO_PHASE_KINDS = ("two_layer_poiseuille", "rayleigh_taylor", "dam_break", "rising_bubble")


def _check_analytic(sections, fail) -> None:
    """What each analytic.kind needs of the case, checked here rather than when its
    metrics are computed, after the whole run (or, as a division by zero, not at all)."""
    analytic = sections["analytic"]
    if analytic is None:
        return
    kind = analytic.kind
    if analytic.reference is not None and kind not in REFERENCE_COLUMNS:
        raise fail("analytic.reference", "is only used with analytic.kind = "
                   + " or ".join(json.dumps(k) for k in REFERENCE_COLUMNS)
                   + (f", not {json.dumps(kind)}" if kind is not None else ""),
                   also=("analytic.kind",))
    start, end = analytic.growth_fit_start, analytic.growth_fit_end
    if (start is None) != (end is None):
        given, missing = (("growth_fit_start", "growth_fit_end") if end is None
                          else ("growth_fit_end", "growth_fit_start"))
        raise fail(f"analytic.{given}", f"needs analytic.{missing} too (the fit's window)",
                   also=(f"analytic.{missing}",))
    if start is not None:
        if kind != "rayleigh_taylor":
            raise fail("analytic.growth_fit_start", "is only used with analytic.kind = "
                       "\"rayleigh_taylor\"", also=("analytic.kind",))
        if not start < end <= sections["time"].end:
            # checked here: an empty window failed the fit after the whole run
            raise fail("analytic.growth_fit_end", f"must lie after analytic.growth_fit_start "
                       f"= {start:g} and not after time.end = {sections['time'].end:g}",
                       also=("analytic.growth_fit_start", "time.end"))
    if kind is None:
        return
    needs = f"= {json.dumps(kind)} needs"
    force = sections["forces"].acceleration
    if kind == "lid_driven_cavity":
        if analytic.reference is None:
            raise fail("analytic.kind", f"{needs} analytic.reference (the table of Ghia et al. "
                       f"1982: columns {', '.join(REFERENCE_COLUMNS[kind])})",
                       also=("analytic.reference",))
        if sections["case"].dimension != 2:
            raise fail("analytic.kind", f"{needs} a 2D case (the centrelines of a square "
                       f"cavity), got dimension = {sections['case'].dimension}",
                       also=("case.dimension",))
    if kind in _PLATE_KINDS:
        if sections["domain"].periodic[1]:
            raise fail("analytic.kind", f"{needs} plates normal to y: walls on the y faces "
                       "(domain.periodic[1] = false)", also=("domain.periodic",))
        if force[0] == 0.0:
            raise fail("analytic.kind", f"{needs} a body force along x driving the flow "
                       "between the plates (forces.acceleration[0] != 0)",
                       also=("forces.acceleration",))
    if kind == "poiseuille":
        # the series hold between resting no-slip walls: plates normal to y or, in 3D
        # with the z faces walls too, a duct (metrics.duct_velocity)
        dimension = sections["case"].dimension
        axes = (1, 2) if dimension == 3 and not sections["domain"].periodic[2] else (1,)
        for axis in axes:
            for side, face in ((0, "lower"), (1, "upper")):
                if wall_kind(sections, axis, side) != "noslip":
                    raise fail("analytic.kind", f"{needs} no-slip walls on the "
                               f"{COORDINATES[axis]} faces, got walls.{face}"
                               f"[{axis}] = {json.dumps(wall_kind(sections, axis, side))}",
                               also=("walls",))
                name = f"velocity_{_WALL_FACES[axis][side]}"
                moving = getattr(sections["walls"], name)
                if moving is not None and np.any(moving):
                    raise fail("analytic.kind", f"{needs} walls at rest, got walls.{name}",
                               also=("walls",))
    if kind == "poiseuille" and sections["phases"][0].viscosity == 0.0:
        raise fail("analytic.kind", f"{needs} a viscous fluid (phases."
                   f"{sections['phases'][0].name}.viscosity > 0)", also=("phases",))
    if kind in _GRAVITY_KINDS and not np.any(force):
        raise fail("analytic.kind", f"{needs} a body force (forces.acceleration)",
                   also=("forces.acceleration",))
    interface = sections["interface"]
    if kind in _TWO_PHASE_KINDS and interface.level_set is None and interface.points is None:
        raise fail("analytic.kind", f"{needs} two phases and interface.level_set (or "
                   "interface.points)", also=("interface", "phases"))


# ---------------------------------------------------------------------------
# The schema
# ---------------------------------------------------------------------------

SCHEMA: dict[str, Section] = {
    "case": Section(
        "Identity and dimension of the case.",
        {
            "name": Key("str", "name used in output files and the default output directory "
                        "out/<name>: letters, digits, '_', '.', '+', '-', not \".\" or \"..\"",
                        default=_default_case_name,
                        default_doc="the file's stem"),
            "dimension": Key("int", "number of space dimensions", choices=(2, 3)),
        },
        checks=(_check_case_name,)),
    "parameters": Section(
        "Named constants usable in every expression.",
        free=FreeTable("a named constant, usable in every expression", ("float",),
                       _check_parameter_name,
                       name_doc="an identifier; not x, y, z, t, pi, e or a function name")),
    "domain": Section(
        "The box [lower, upper) and its periodic axes.",
        {
            "lower": Key("float", "lower corner of the box", per_axis=True),
            "upper": Key("float", "upper corner of the box, > lower on every axis", per_axis=True),
            "periodic": Key("bool", "periodic axes", default=True, per_axis=True,
                            default_doc="all `true`"),
        },
        checks=(_check_domain,)),
    "particles": Section(
        "Initial lattice and smoothing length.",
        {
            "spacing": Key("float", "initial lattice spacing dx; every box length must be "
                           f">= {MIN_CELLS_PER_BOX} * spacing, and every periodic one >= twice "
                           f"the halo width {SUPPORT + SEARCH_SKIN:g} h (kernel support + search "
                           f"skin): {2 * (SUPPORT + SEARCH_SKIN):g} * h_over_dx * spacing",
                           range=POSITIVE, fixed=True),
            "h_over_dx": Key("float", "smoothing length h = h_over_dx * spacing", default=1.0,
                             range=Range(0.5, 3.0)),
            "lattice_offset": Key("float", "where the lattice sits in its cells, as a fraction "
                                  "of dx: 0.5 = cell centres, 0 = on the lower cell faces",
                                  default=0.5, range=Range(0.0, 1.0, high_inclusive=False)),
        },
        checks=(_check_particles,)),
    "decomposition": Section(
        "Domain decomposition over MPI ranks.",
        {
            "imbalance": Key("float", "recompute the split when max/mean - 1 of the owned "
                             "particle counts exceeds this", default=0.1,
                             range=Range(0.0, 10.0, low_inclusive=False)),
        }),
    "phases": Section(
        "One [phases.<name>] table per fluid, in order (the first is phase 0).",
        {
            "density": Key("float", "density", range=POSITIVE),
            "viscosity": Key("float", "dynamic viscosity", range=NON_NEGATIVE),
        },
        named=True, required=True, record=Phase, checks=(_check_phases,)),
    "initial": Section(
        "Initial fields, as expressions of x, y[, z].",
        {
            "velocity": Key("expression", "initial velocity components", default="0",
                            per_axis=True, default_doc='all `"0"`'),
            "pressure": Key("expression", "initial pressure", default="0"),
        }),
    "forces": Section(
        "Body forces.",
        {
            "acceleration": Key("float", "body force per unit mass (gravity)", default=0.0,
                                per_axis=True, default_doc="all `0.0`"),
        }),
    "time": Section(
        "Time stepping.",
        {
            "end": Key("float", "final time", range=POSITIVE, fixed=True),
            "dt": Key("float", "fixed time step (<= end, dividing it: end/dt a whole number "
                      "to 1e-9, unless time.max_steps stops the run first); unset: from the "
                      "CFL, viscous and force limits", default=None, range=POSITIVE, fixed=True,
                      default_doc="unset"),
            "cfl": Key("float", "CFL factor of the adaptive step", default=0.25,
                       range=UNIT_INTERVAL),
            "viscous_factor": Key("float", "viscous factor of the adaptive step (the explicit "
                                  "viscous scheme's limit; none with viscosity.scheme = "
                                  "\"implicit\")", default=0.125,
                                  range=UNIT_INTERVAL),
            "force_factor": Key("float", "body-force factor of the adaptive step", default=0.25,
                                range=UNIT_INTERVAL),
            "capillary_factor": Key("float", "capillary factor of the adaptive step with "
                                    "surface tension: dt <= capillary_factor sqrt(rho_mean "
                                    "h^3 / (2 pi sigma)), Brackbill et al. 1992",
                                    default=0.25, range=UNIT_INTERVAL),
            "dt_min": Key("float", "floor of the adaptive step: a step below it stops the run "
                          "(exit 3) naming the limit and the particle that set it",
                          default=None, range=POSITIVE,
                          default_doc=f"unset: {DT_FLOOR_FRACTION:g} × the first adaptive step "
                                      "(after a restart: the first step after it)"),
            "max_steps": Key("int", "stop after this many steps (0: no limit)", default=0,
                             range=NON_NEGATIVE),
            "steady_tolerance": Key("float", "stop before time.end once the relative change of "
                                    "the kinetic energy per unit time over the last "
                                    "time.steady_window, |KE(t) - KE(t - w)| / (w KE(t)), "
                                    "falls below this", default=None, range=POSITIVE,
                                    default_doc="unset (run to time.end)"),
            "steady_window": Key("float", "the time window w of time.steady_tolerance (longer "
                                 "than the step-to-step noise of the kinetic energy)",
                                 default=None, range=POSITIVE, default_doc="`1.0`"),
        },
        checks=(_check_time,)),
    "shifting": Section(
        "Particle shifting after each step, then the Taylor correction (17) of v and p.",
        {
            "enabled": Key("bool", "shift particles after each step", default=True, fixed=True),
            "kind": Key("str", "the shift: \"xu\" (Xu et al. 2009, eqs. 15-16, the paper's) or "
                        "\"fickian\" (Lind et al. 2012: delta r = -A h^2 grad C, C the particle "
                        "concentration; periodic flows only: with walls particles leave the box, README)",
                        default="xu", choices=("xu", "fickian")),
            "coefficient": Key("float", "Xu's coefficient C (alpha = v_max dt)", default=0.1,
                               range=Range(0.0, 0.5, low_inclusive=False), fixed=True),
            "fickian_coefficient": Key("float", "Lind's dimensionless A of D = A h^2 (kind = "
                                       "\"fickian\"); not scaled by dt", default=FICKIAN_DEFAULT,
                                       range=Range(0.0, 2.0, low_inclusive=False)),
            "max_displacement": Key("float", "the longest shift of one particle in one step, in "
                                    "particle spacings (not in the paper: Xu's 1/r^2 weight "
                                    "throws a particle of a close pair far, README); 0: no limit",
                                    default=0.2, range=NON_NEGATIVE),
            "bounded_correction": Key("bool", "keep the Taylor-corrected velocity (17) within "
                                      "the range of the velocities of the particle and its "
                                      "neighbours inside 3h, component by component (a "
                                      "slope limiter, not in the paper: without it the toe "
                                      "of a dam break on no-slip walls runs away, README)",
                                      default=False),
        }),
    "solver": Section(
        "The pressure Poisson solve (PETSc KSP).",
        {
            "ksp_type": Key("str", "PETSc Krylov method (gmres: classical Gram-Schmidt "
                            "refined where needed unless [solver.options] chooses, "
                            "ppe.GMRES_REFINEMENT)", default="cg"),
            "pc_type": Key("str", "PETSc preconditioner", default="hypre"),
            "rtol": Key("float", "relative residual tolerance: CG stops on the true residual "
                        "||b - A p|| / ||b|| unless ksp_norm_type is set in [solver.options] "
                        "(PETSc's default, the preconditioned one, stalls on round-off on the "
                        "singular PPE), other methods on PETSc's default norm", default=1e-8,
                        range=Range(0.0, 1.0, low_inclusive=False, high_inclusive=False)),
            "atol": Key("float", "absolute residual tolerance", default=1e-50,
                        range=NON_NEGATIVE),
            "max_it": Key("int", "iteration limit", default=1000,
                          range=Range(0, None, low_inclusive=False)),
            "density_invariance": Key("float", "alpha of the density-invariance term in the "
                                      "PPE's source (not in the paper; Asai et al. 2012): (12) "
                                      "gains alpha (1 - n_i / n_0) / dt^2, n_i = sum_j W_ij, n_0 "
                                      "the initial lattice's, so that the number density "
                                      "relaxes to n_0 over dt / alpha; 0 = the paper's "
                                      "divergence-free source (README, rising bubble)",
                                      default=0.0, range=Range(0.0, 1.0, high_inclusive=False)),
            "null_space": Key("str", "constant null space of the pressure: auto = always, as "
                              "every face is periodic or a Neumann wall", default="auto",
                              choices=("auto", "constant", "none")),
            "options": FreeTable("extra PETSc options, fed to PETSc's options database; also "
                                 "mpisph's own: mpisph_pc_support (BoomerAMG is set up on the "
                                 "pairs closer than this many h, default 1.8; 3 or more: on the "
                                 "matrix itself), mpisph_pc_reuse (steps that may reuse a "
                                 "set-up, default 8) and mpisph_pc_reuse_extra (a reused set-up "
                                 "is dropped after a solve that took more than this many "
                                 "iterations above the one after the set-up, default 1)",
                                 ("str", "int", "float", "bool"), _check_petsc_option_name,
                                 name_doc="letters, digits and '_' (no leading '-')"),
        }),
    "output": Section(
        "Snapshots and progress.",
        {
            "every": Key("int", "snapshot interval in steps (0: the first and the last step "
                         "only)", default=0, range=NON_NEGATIVE, fixed=True),
            "min_distance_warning": Key("float", "warn once (rank 0) when two particles come "
                                        "closer than this many particles.spacing: particle "
                                        "clustering (0: never); the ghosts of other particles "
                                        "count, a particle's own ghost does not", default=0.5,
                                        range=Range(0.0, 1.0, high_inclusive=False)),
            "progress_seconds": Key("float", "wall-clock interval of the progress line",
                                    default=5.0, range=NON_NEGATIVE),
        }),
    "analytic": Section(
        "Optional reference solution for the summary metrics.",
        {
            "velocity": Key("expression", "exact velocity components", default=None,
                            per_axis=True, variables="spacetime", default_doc="unset"),
            "pressure": Key("expression", "exact pressure", default=None, variables="spacetime",
                            default_doc="unset"),
            "decay_rate": Key("expression", "exact decay rate of the velocity amplitude",
                              default=None, variables="constant", default_doc="unset"),
            "kind": Key("str", "a named benchmark whose metrics go into summary.json: "
                        "\"poiseuille\" (profile error vs the Morris et al. 1997 series; "
                        "plates normal to y, force along x; in 3D with walls on the z faces "
                        "too, the square or rectangular duct's series; no-slip walls at "
                        "rest), \"lid_driven_cavity\" (centreline "
                        "velocities vs analytic.reference), \"hydrostatic\" (the largest speed "
                        "over the run / sqrt(|F| H); pressure errors from analytic.pressure), "
                        "\"two_layer_poiseuille\" (profile error vs the steady two-layer "
                        "solution; plates normal to y, force along x, phase 0 below), "
                        "\"rayleigh_taylor\" (bubble and spike tips over time, the growth "
                        "rate of the fundamental mode, per-phase area errors; gravity along "
                        "the last axis), \"dam_break\" (the surge front of the heavy phase "
                        "along the first axis over time, against analytic.reference; gravity "
                        "along the last axis), \"rising_bubble\" (the light phase's "
                        "centroid, rise velocity and, in 2D, circularity over time against "
                        "analytic.reference, Hysing et al. 2009, in 3D Adelsberger et al. "
                        "2014; gravity along the last axis)", default=None,
                        choices=("poiseuille", "lid_driven_cavity", "hydrostatic",
                                 "two_layer_poiseuille", "rayleigh_taylor", "dam_break",
                                 "rising_bubble"),
                        default_doc="unset"),
            "reference": Key("str", "reference data file of the benchmark, relative to the "
                             "case file (lid_driven_cavity: columns of Ghia et al. 1982; "
                             "dam_break: T = t sqrt(2 g / a) and Z = front / a, Martin & Moyce "
                             "1952, a the column's initial width; rising_bubble: the benchmark "
                             "quantities rise_velocity_max, time_rise_velocity_max, "
                             "centroid_t3 and, where measured (2D), circularity_min, "
                             "time_circularity_min, first row)",
                             default=None, default_doc="unset"),
            "growth_fit_start": Key("float", "rayleigh_taylor: the fundamental mode's growth "
                                    "rate is fitted (amplitude = c sinh(n t)) from this time ...",
                                    default=None, range=NON_NEGATIVE, default_doc="unset (no fit)"),
            "growth_fit_end": Key("float", "... to this time, and compared with linear theory "
                                  "(instability.linear_growth_rate)", default=None,
                                  range=NON_NEGATIVE, default_doc="unset"),
            "history_interval": Key("float", "also record the time-dependent errors (velocity "
                                    "vs analytic.velocity, the Poiseuille profile) each time t "
                                    "passes a multiple of this, into metrics.error_history of "
                                    "summary.json", default=None, range=POSITIVE,
                                    default_doc="unset (the final time only)"),
        },
        optional=True, checks=(_check_analytic,)),
}
"""Every section of a case file, validated in this order (so a section may
rely on earlier ones: expressions use ``[parameters]``)."""


def register_section(name: str, section: Section) -> None:
    """Add a section to :data:`SCHEMA` (validated after the existing ones)."""
    if name in SCHEMA:
        raise ValueError(f"section {name!r} is already registered")
    if not name.isidentifier():
        raise ValueError(f"section name {name!r} is not an identifier")
    SCHEMA[name] = section


# ---------------------------------------------------------------------------
# Two-phase flow: the level-set interface and the prescribed flow (issue #4)
# ---------------------------------------------------------------------------

def _check_interface(sections, fail) -> None:
    interface = sections["interface"]
    given = [k for k in ("level_set", "points") if getattr(interface, k) is not None]
    if len(given) > 1:
        raise fail("interface.points", "cannot be used together with interface.level_set: "
                   "give one of them")
    if given and len(sections["phases"]) != 2:
        raise fail(f"interface.{given[0]}",
                   f"needs exactly two [phases.<name>] tables (phase 0 where phi < 0, "
                   f"phase 1 where phi > 0), got {len(sections['phases'])}")


def _check_flow(sections, fail) -> None:
    flow = sections["flow"]
    if flow.prescribed and flow.velocity is None:
        raise fail("flow.velocity", "is required when flow.prescribed = true")
    if not flow.prescribed and flow.velocity is not None:
        raise fail("flow.velocity", "is only used with flow.prescribed = true")
    if flow.prescribed and sections["solver"].density_invariance:
        raise fail("solver.density_invariance", "is not used with flow.prescribed = true "
                   "(no pressure is solved)", also=("flow.prescribed",))
    if flow.reverse_at:
        if not flow.prescribed:
            raise fail("flow.reverse_at", "is only used with flow.prescribed = true")
        if sections["time"].dt is None:
            raise fail("flow.reverse_at", "needs a fixed time step (time.dt): the reversed "
                       "flow must take as many steps back as it took forward")


register_section("interface", Section(
    "Two-phase interface: a level set phi, negative in phase 0 and positive in phase 1, "
    "carried by the particles and corrected after the shift (eqs. 18-25).",
    {
        "level_set": Key("expression", "initial signed distance phi(x, y[, z]), negative in "
                         "the first phase (eq. 22); needs exactly two phases", default=None,
                         default_doc="unset (one phase)"),
        "points": Key("str", "file of interface points and unit normals, one per line: "
                      "x y [z] nx ny [nz]; phi_i = (x_i - x_b) . n_b of the nearest point b "
                      "(eq. 18); the path is relative to the case file; instead of level_set",
                      default=None, default_doc="unset"),
        "correction": Key("bool", "Taylor-correct phi after the shift and move particles whose "
                          "sign of phi disagrees with their phase to the other phase "
                          "(eqs. 19, 20, 23)", default=True),
        "redistribute_mass": Key("bool", "after a step in which particles changed phase, give "
                                 "every particle of phase P the mass M_P / N_P (eq. 25)",
                                 default=True),
        "area_every": Key("int", "measure the geometric area of each phase (the colour "
                          "function > 1/2 on a fine grid) every this many steps; the first "
                          "and last steps always", default=10, range=NON_NEGATIVE),
        "area_refinement": Key("int", "the area grid is this many times finer than "
                               "particles.spacing", default=4, range=Range(1, 16)),
    },
    checks=(_check_interface,)))

register_section("flow", Section(
    "Prescribed-velocity runs (eq. 21): particles move with a given field by classical "
    "RK4, without a pressure solve; shifting and the interface correction still apply.",
    {
        "prescribed": Key("bool", "move the particles with flow.velocity instead of solving "
                          "the Navier-Stokes equations", default=False),
        "velocity": Key("expression", "the prescribed velocity components u(x, y[, z], t)",
                        default=None, per_axis=True, variables="spacetime",
                        default_doc="unset"),
        "reverse_at": Key("int", "after this step the field reverses sign, u -> -u "
                          "(0: never); needs time.dt", default=0, range=NON_NEGATIVE),
    },
    checks=(_check_flow,)))


# ---------------------------------------------------------------------------
# Solid walls (issue #5)
# ---------------------------------------------------------------------------

_WALL_FACES = (("xmin", "xmax"), ("ymin", "ymax"), ("zmin", "zmax"))   # = walls.FACE_NAMES


def wall_kind(sections, axis: int, side: int) -> str:
    """Kind of a face: walls.lower/upper[axis] if given, else periodic or no-slip
    as domain.periodic[axis] says."""
    kinds = getattr(sections["walls"], ("lower", "upper")[side])
    if kinds is not None:
        return kinds[axis]
    return "periodic" if sections["domain"].periodic[axis] else "noslip"


def _check_walls(sections, fail) -> None:
    walls = sections["walls"]
    periodic = sections["domain"].periodic
    dimension = len(periodic)
    for axis in range(dimension):
        name = COORDINATES[axis]
        for side, key in ((0, "lower"), (1, "upper")):
            kinds = getattr(walls, key)
            if kinds is None:
                continue
            kind = kinds[axis]
            if periodic[axis] and kind != "periodic":
                raise fail(f"walls.{key}", f"[{axis}] = {json.dumps(kind)}, but axis {name} is "
                           f"periodic (domain.periodic[{axis}] = true): make it \"periodic\" or "
                           f"set domain.periodic[{axis}] = false")
            if not periodic[axis] and kind == "periodic":
                raise fail(f"walls.{key}", f"[{axis}] = \"periodic\", but axis {name} is not "
                           f"periodic (domain.periodic[{axis}] = false): non-periodic faces need "
                           f"walls, set walls.lower[{axis}] and walls.upper[{axis}] to "
                           f"\"noslip\" or \"freeslip\"")
    for axis, faces in enumerate(_WALL_FACES):
        for side, face in enumerate(faces):
            velocity = getattr(walls, f"velocity_{face}")
            if velocity is None:
                continue
            key = f"walls.velocity_{face}"
            if axis >= dimension:
                raise fail(key, f"is a face of a 3D box, but dimension = {dimension}")
            kind = wall_kind(sections, axis, side)
            if kind != "noslip":
                raise fail(key, f"sets the velocity of a {kind} face: only no-slip walls move")
            if velocity[axis] != 0.0:
                raise fail(key, f"must be tangential to the wall (component {axis} = 0), "
                           f"got {_number(float(velocity[axis]))}")


register_section("walls", Section(
    "Solid walls on the box faces: per axis, each side is \"periodic\" (must match "
    "domain.periodic) or a wall mirrored by ghost particles (METHOD.md §5): \"noslip\" "
    "(ghost velocity 2 u_wall - u) or \"freeslip\" (normal component mirrored); the "
    "pressure is Neumann at every wall.",
    {
        "lower": Key("str", "kind of the lower face of each axis", default=None,
                     per_axis=True, choices=("periodic", "noslip", "freeslip"),
                     default_doc='`"periodic"` on periodic axes, else `"noslip"`'),
        "upper": Key("str", "kind of the upper face of each axis", default=None,
                     per_axis=True, choices=("periodic", "noslip", "freeslip"),
                     default_doc='`"periodic"` on periodic axes, else `"noslip"`'),
        **{f"velocity_{face}": Key("float", f"velocity of the no-slip wall at the "
                                   f"{'lower' if side == 0 else 'upper'} {COORDINATES[axis]} "
                                   f"face (tangential: component {axis} = 0), e.g. a moving lid",
                                   default=None, per_axis=True, default_doc="at rest")
           for axis, faces in enumerate(_WALL_FACES) for side, face in enumerate(faces)},
        "clearance": Key("float", "particle shifting never brings a particle closer to a "
                         "wall than this, in units of particles.spacing", default=0.1,
                         range=Range(0.0, 0.5, high_inclusive=False)),
        "no_slip_in": Key("str", "where no-slip walls act through their ghosts' velocity "
                          "2 u_wall - u: \"all\" operators (METHOD.md §5: the viscous term, "
                          "div v* and the Taylor correction) or the \"viscous\" term only "
                          "(Adami et al. 2012), div v* and the Taylor correction then seeing "
                          "the ghost's velocity reflected (normal part reversed) as at a "
                          "free-slip wall (measured on the cavities, Poiseuille and the dam "
                          "break: README, Walls)",
                          default="all", choices=("all", "viscous")),
    },
    checks=(_check_walls,)))


# ---------------------------------------------------------------------------
# Checkpoints, restarts and the wall-time limit (issue #6)
# ---------------------------------------------------------------------------

_WALL_LIMIT = re.compile(r"^(\d+):([0-5]\d):([0-5]\d)$")


def parse_wall_limit(text: str) -> float | None:
    """Seconds in ``"HH:MM:SS"`` (hours may exceed 24), or None if malformed or zero."""
    match = _WALL_LIMIT.match(text.strip())
    if not match:
        return None
    hours, minutes, seconds = (int(g) for g in match.groups())
    total = 3600.0 * hours + 60.0 * minutes + seconds
    return total if total > 0 else None


def _check_run(sections, fail) -> None:
    limit = sections["run"].wall_limit
    if limit is not None and parse_wall_limit(limit) is None:
        raise fail("run.wall_limit", f"must be a positive duration \"HH:MM:SS\", "
                   f"got {json.dumps(limit)}")


register_section("checkpoint", Section(
    "Checkpoints: the whole state of the run in OUTDIR/checkpoints/step_NNNNNNN.h5, "
    "continued with --restart FILE or --restart latest on any number of ranks.",
    {
        "every": Key("int", "write a checkpoint every this many steps (0: never)", default=0,
                     range=NON_NEGATIVE, fixed=True),
        "wall_minutes": Key("float", "also write one when this many wall-clock minutes have "
                            "passed since the last (0: never)", default=0.0, range=NON_NEGATIVE),
        "keep": Key("int", "keep the newest this many checkpoints, delete older ones",
                    default=2, range=Range(1, None)),
    }))

register_section("run", Section(
    "The run as a job: SIGTERM, SIGINT and SIGUSR1 always stop it at the end of the "
    "current step with a checkpoint (exit 0).",
    {
        "wall_limit": Key("str", "stop the same way before this much wall time has passed "
                          "since the start, \"HH:MM:SS\"; the margin is twice the longest step "
                          "plus the longest checkpoint write so far", default=None, fixed=True,
                          default_doc="unset (no limit)"),
    },
    checks=(_check_run,)))


register_section("consistency", Section(
    "Kernel consistency corrections.",
    {
        "gradient_correction": Key("bool", "Bonet & Lok (1999) corrected kernel gradients in "
                                   "the gradient and divergence (eqs. 6, 12, 13, 17): exact "
                                   "for linear fields; the Laplacians (7)-(8) are unchanged",
                                   default=False),
        "pressure_gradient": Key("str", "(1/rho) grad p in the projection (13): "
                                 "\"density_averaged\" = sum_j V_j 2/(rho_i + rho_j) (p_j - p_i) "
                                 "grad W, consistent with the Laplacian (8) across a density "
                                 "jump; \"own_density\" = (6) divided by rho_i (the same for "
                                 "one density)", default="density_averaged",
                                 choices=("density_averaged", "own_density")),
        "laplacian_correction": Key("bool", "renormalise the viscous term (7) per particle by "
                                    "s_i = d / sum_j V_j r^2 (-x . grad W) / (r^2 + eta^2), so "
                                    "that it is exact for quadratic fields on a lattice (removes "
                                    "the eta^2 bias, 0.6% at h = dx); the PPE (8) is unchanged",
                                    default=False),
    }))


register_section("viscosity", Section(
    "How the viscous term (7) is stepped, and which viscous stress it is.",
    {
        "stress": Key("str", "\"laplacian\": eq. (7), the paper's, (1/rho) div(mu grad v); "
                      "\"full\": the divergence of the whole stress mu (grad v + grad v^T), "
                      "eq. (7) plus (1/rho) (grad v)^T grad mu (not in the paper; the same where "
                      "mu is uniform: it acts only where phases of different viscosity meet, "
                      "explicit in the explicit scheme; in the implicit one implicit too, the "
                      "velocity components then solved together, README, rising bubble)",
                      default="laplacian", choices=("laplacian", "full")),
        "scheme": Key("str", "\"explicit\": eq. (11), the paper's (the step obeys "
                      "time.viscous_factor h^2 / nu); \"implicit\": backward Euler of the term "
                      "(not in the paper; no viscous limit on the step: one linear solve per "
                      "velocity component a step, or one of all components with stress = "
                      "\"full\" and two viscosities, README, implicit viscosity)",
                      default="explicit", choices=("explicit", "implicit")),
        "ksp_type": Key("str", "PETSc Krylov method of the implicit step (options prefix "
                        "viscous_: -viscous_ksp_type on the command line)", default="bcgs"),
        "pc_type": Key("str", "PETSc preconditioner of the implicit step", default="jacobi"),
        "rtol": Key("float", "relative residual tolerance of the implicit step", default=1e-8,
                    range=Range(0.0, 1.0, low_inclusive=False, high_inclusive=False)),
        "max_it": Key("int", "iteration limit of the implicit step", default=1000,
                      range=Range(0, None, low_inclusive=False)),
        "options": FreeTable("extra PETSc options of the implicit step's solve, named without "
                             "its prefix (ksp_monitor = true acts as -viscous_ksp_monitor); "
                             "the command line's -viscous_* options win",
                             ("str", "int", "float", "bool"), _check_petsc_option_name,
                             name_doc="letters, digits and '_' (no leading '-')"),
    }))


def _check_surface_tension(sections, fail) -> None:
    sigma = sections["surface_tension"].coefficient
    if sigma == 0.0:
        if sections["surface_tension"].redistance_every:
            raise fail("surface_tension.redistance_every", "redistances the level set for "
                       "the surface tension's curvature: it needs surface_tension."
                       "coefficient > 0", also=("surface_tension.coefficient",))
        return
    interface = sections["interface"]
    if interface.level_set is None and interface.points is None:
        raise fail("surface_tension.coefficient", "needs two phases and their interface "
                   "(interface.level_set or interface.points): the force acts on it")
    if sections["flow"].prescribed:
        raise fail("surface_tension.coefficient", "is not used with flow.prescribed = true "
                   "(no momentum equation is solved)", also=("flow.prescribed",))


register_section("surface_tension", Section(
    "Surface tension at the interface (not in the paper): the continuum surface force of "
    "Brackbill et al. (1992) on the level set's curvature, taken as the Laplace jump of "
    "the pressure in the projection (a ghost-fluid form: surface_tension.py, README).",
    {
        "coefficient": Key("float", "the surface tension sigma (force per unit length; "
                           "0: none); the pressure jumps by sigma kappa across the "
                           "interface and the adaptive step obeys time.capillary_factor",
                           default=0.0, range=NON_NEGATIVE),
        "redistance_every": Key("int", "every this many steps the level set the curvature "
                                "comes from is made a signed distance to the interface "
                                "beyond surface_tension.redistance_keep of it (not in the "
                                "paper; the flow winds a material level set up, most inside "
                                "a circulating bubble: redistance.far_field_redistanced); "
                                "0: never", default=0, range=Range(0, None)),
        "redistance_keep": Key("float", "within this many h of the interface the level set "
                               "keeps its own values when it is redistanced (the interface "
                               "does not move)", default=1.5,
                               range=Range(0.0, None, low_inclusive=False)),
    },
    checks=(_check_surface_tension,)))

# ---------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------

def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _describe(value: Any) -> str:
    """A value as 'got ...' names it: 'string "1"', 'boolean true', 'integer 3'."""
    if isinstance(value, bool):
        return f"boolean {'true' if value else 'false'}"
    if isinstance(value, str):
        shown = value if len(value) <= 40 else value[:40] + "..."
        return f"string {json.dumps(shown)}"
    if isinstance(value, int):
        return f"integer {value}" if abs(value) < 10**20 else "a huge integer"
    if isinstance(value, float):
        return f"float {value!r}"
    if isinstance(value, list):
        return f"array of {len(value)}"
    if isinstance(value, dict):
        return "table"
    return f"{type(value).__name__} {_one_line(str(value))[:40]}"


_TYPE_PHRASES = {
    "float": ("a number", "numbers"),
    "int": ("an integer", "integers"),
    "bool": ("a boolean (true or false)", "booleans"),
    "str": ("a string", "strings"),
    "expression": ("an expression (a string)", "expressions"),
}


def _dotted(path: Sequence[str | int]) -> str:
    """('initial', 'velocity', 0) -> 'initial.velocity[0]'."""
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text


def _suggest(name: str, candidates: Iterable[str], prefix: str = "") -> str:
    candidates = list(candidates)
    close = difflib.get_close_matches(name, candidates, n=1, cutoff=0.6)
    if close:
        return f" (did you mean '{prefix}{close[0]}'?)"
    if candidates:
        return f" (valid: {', '.join(candidates)})"
    return ""


# ---------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------

class _Validator:
    """Validates one raw case table, section by section, in SCHEMA order."""

    def __init__(self, source: str, stem: str, override_paths: Iterable[tuple[str, ...]]):
        self.source = source
        self.stem = stem
        self.override_paths = [tuple(p) for p in override_paths]
        self.dimension = 0
        self.parameters: dict[str, float] = {}

    # -- messages ----------------------------------------------------------

    def label(self, path: Sequence[str | int]) -> str:
        """'--set' if ``path`` lies in, or leads to, a value given by --set, else the file."""
        path = tuple(path)
        for given in self.override_paths:
            shorter = min(len(path), len(given))
            if path[:shorter] == given[:shorter]:
                return OVERRIDE_SOURCE
        return self.source

    def error(self, path: Sequence[str | int], problem: str) -> CaseError:
        return CaseError(_one_line(f"{self.label(path)}: {problem}"))

    def key_error(self, path: Sequence[str | int], problem: str) -> CaseError:
        return self.error(path, f"key '{_dotted(path)}' {problem}")

    def fail(self, dotted: str, problem: str, also: Sequence[str] = ()) -> CaseError:
        """For checks: ``fail('time.dt', 'must be ...')``.  ``also``: the other keys the
        problem comes from; the message names --set if any of them came from it (the
        change that broke the case), else the file."""
        path = tuple(dotted.split("."))
        if any(self.label(tuple(key.split("."))) == OVERRIDE_SOURCE for key in also):
            return CaseError(_one_line(f"{OVERRIDE_SOURCE}: key '{_dotted(path)}' {problem}"))
        return self.key_error(path, problem)

    # -- the whole table -----------------------------------------------------

    def validate(self, raw: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """Returns (typed sections, validated raw table with defaults)."""
        for name, value in raw.items():
            if name not in SCHEMA:
                raise self.error((name,), self._unknown_section(name, value))
        typed: dict[str, Any] = {}
        validated: dict[str, Any] = {}
        for name, section in SCHEMA.items():
            value = raw.get(name)
            if value is None:
                if section.required:
                    hint = f" (at least one [{name}.<name>] table)" if section.named else ""
                    raise self.error((name,), f"missing required section [{name}]{hint}")
                if section.optional:
                    typed[name] = None
                    continue
                value = {}
            elif not isinstance(value, dict):
                raise self.error((name,), f"'{name}' must be a table ([{name}]), "
                                 f"got {_describe(value)}")
            typed[name], validated[name] = self.section(name, section, value)
        for section in SCHEMA.values():
            for check in section.checks:
                check(typed, self.fail)
        return typed, validated

    @staticmethod
    def _unknown_section(name: str, value: Any) -> str:
        if isinstance(value, dict):
            return f"unknown section '{name}'" + _suggest(name, SCHEMA)
        # A key written before any [section] header: point at its section.
        owners = [f"{s}.{name}" for s, spec in SCHEMA.items() if name in spec.keys]
        hint = f" (did you mean '{owners[0]}'?)" if owners else _suggest(name, SCHEMA)
        return f"unknown top-level key '{name}'{hint}"

    # -- one section -----------------------------------------------------------

    def section(self, name: str, section: Section, table: dict[str, Any]):
        if section.free is not None:
            values = self.free_table((name,), section.free, table)
            if name == "parameters":  # every later expression may use them
                self.parameters = dict(values)
            return values, dict(values)
        if section.named:
            records, validated = [], {}
            for entry, entry_table in table.items():
                path = (name, entry)
                if not isinstance(entry_table, dict):
                    raise self.error(path, f"'{_dotted(path)}' must be a table "
                                     f"([{_dotted(path)}]), got {_describe(entry_table)}")
                if not _PHASE_NAME.match(entry):
                    raise self.error(path, f"name {json.dumps(entry)} of [{name}.<name>] must be "
                                     "letters, digits, '_' or '-', starting with a letter or '_'")
                values, validated[entry] = self.keys(path, section.keys, entry_table)
                record = section.record or (lambda name, **kw: Settings(_dotted(path), kw))
                records.append(record(name=entry, **values))
            return records, validated
        values, validated = self.keys((name,), section.keys, table)
        if name == "case":  # every later per-axis key has this many entries
            self.dimension = values["dimension"]
        return Settings(name, values), validated

    def keys(self, path: tuple[str, ...], keys: Mapping[str, Key | FreeTable],
             table: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        for key in table:
            if key not in keys:
                prefix = _dotted(path) + "."
                raise self.error(path + (key,), f"unknown key '{prefix}{key}'"
                                 + _suggest(key, keys, prefix))
        typed: dict[str, Any] = {}
        validated: dict[str, Any] = {}
        for key, spec in keys.items():
            key_path = path + (key,)
            if isinstance(spec, FreeTable):
                value = table.get(key, {})
                if not isinstance(value, dict):
                    raise self.key_error(key_path, f"must be a table ([{_dotted(key_path)}]), "
                                         f"got {_describe(value)}")
                typed[key] = self.free_table(key_path, spec, value)
                validated[key] = dict(typed[key])
                continue
            if key in table:
                value = table[key]
            elif spec.default is REQUIRED:
                raise self.error(key_path, f"missing required key '{_dotted(key_path)}'")
            elif spec.default is None:
                typed[key] = None  # optional and unset: left out of the raw table
                continue
            else:
                value = spec.default(self) if callable(spec.default) else spec.default
                if spec.per_axis and not isinstance(value, list):
                    value = [value] * self.dimension
            typed[key], validated[key] = self.value(key_path, spec, value)
        return typed, validated

    def free_table(self, path: tuple[str, ...], spec: FreeTable,
                   table: dict[str, Any]) -> dict[str, Any]:
        values = {}
        for name, value in table.items():
            name_path = path + (name,)
            problem = spec.check_name(name)
            if problem:
                raise self.error(name_path, f"name '{_dotted(name_path)}' {problem}")
            for value_type in spec.value_types:
                if _matches_type(value, value_type):
                    values[name] = self.scalar(name_path, Key(value_type, spec.doc), value)[1]
                    break
            else:
                wanted = " or ".join(_TYPE_PHRASES[t][0] for t in spec.value_types)
                raise self.key_error(name_path, f"must be {wanted}, got {_describe(value)}")
        return values

    # -- one value -------------------------------------------------------------

    def value(self, path: tuple, spec: Key, value: Any) -> tuple[Any, Any]:
        """(typed value, JSON value) of one key."""
        if not spec.per_axis:
            return self.scalar(path, spec, value)
        dimension = self.dimension
        if not isinstance(value, list):
            raise self.key_error(path, f"must be an array of {dimension} "
                                 f"{_TYPE_PHRASES[spec.type][1]}, got {_describe(value)}")
        if len(value) != dimension:
            raise self.key_error(path, f"must have {dimension} entries (dimension = {dimension}), "
                                 f"got {len(value)}")
        pairs = [self.scalar(path + (i,), spec, item) for i, item in enumerate(value)]
        typed = [p[0] for p in pairs]
        plain = [p[1] for p in pairs]
        if spec.type in ("float", "int"):
            array = np.array(typed, dtype=np.float64 if spec.type == "float" else np.int64)
            array.setflags(write=False)
            return array, plain
        if spec.type == "bool":
            return tuple(typed), plain
        return typed, plain

    def scalar(self, path: tuple, spec: Key, value: Any) -> tuple[Any, Any]:
        kind = spec.type
        if not _matches_type(value, kind):
            raise self.key_error(path, f"must be {_TYPE_PHRASES[kind][0]}, got {_describe(value)}")
        if kind == "float":
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                raise self.key_error(path, f"must be finite, got {value!r}")
            self.check_allowed(path, spec, number, value)
            return number, number
        if kind == "int":
            if abs(value) >= 2**63:
                raise self.key_error(path, f"is too large, got {_describe(value)}")
            self.check_allowed(path, spec, value, value)
            return value, value
        if kind == "expression":
            text = value if isinstance(value, str) else repr(value)
            expression = self.expression(path, spec, text)
            return expression, text
        self.check_allowed(path, spec, value, value)
        return value, value

    def check_allowed(self, path: tuple, spec: Key, value: Any, given: Any) -> None:
        if spec.range is not None and not spec.range.contains(value):
            raise self.key_error(path, f"must be {spec.range.phrase()}, got {given!r}")
        if spec.choices is not None and value not in spec.choices:
            allowed = ", ".join(json.dumps(c) for c in spec.choices)
            shown = json.dumps(given) if isinstance(given, str) else repr(given)
            raise self.key_error(path, f"must be one of {allowed}, got {shown}")

    def expression(self, path: tuple, spec: Key, text: str) -> Expression:
        space = COORDINATES[:self.dimension]
        variables = {"space": space, "spacetime": (*space, "t"), "constant": ()}[spec.variables]
        where = f"{self.label(path)}: {_dotted(path)}"
        expression = compile_expression(text, variables=variables, parameters=self.parameters,
                                        where=where)
        if expression.is_constant:
            expression.evaluate_finite()
        return expression


def _matches_type(value: Any, kind: str) -> bool:
    """Whether a TOML value has the right type (bool is not a number; int is a float)."""
    if isinstance(value, bool):
        return kind == "bool"
    if kind == "float":
        return isinstance(value, (int, float))
    if kind == "int":
        return isinstance(value, int)
    if kind == "bool":
        return False
    if kind == "str":
        return isinstance(value, str)
    if kind == "expression":
        return isinstance(value, (str, int, float))
    raise ValueError(f"unknown type {kind!r}")


# ---------------------------------------------------------------------------
# Overrides
# ---------------------------------------------------------------------------

def _toml_limit(exc: Exception) -> str:
    if isinstance(exc, RecursionError):
        return "nested too deeply"
    return str(exc).split(";")[0][:200]


def parse_override(item: str) -> tuple[tuple[str, ...], Any]:
    """``"time.end=0.5"`` -> ``(("time", "end"), 0.5)``.

    The value is read as a TOML value; if it is not one, it is the plain
    string (so ``initial.pressure=sin(x)`` needs no quotes).
    """
    malformed = CaseError(_one_line(f"{OVERRIDE_SOURCE} '{item}': expected KEY=VALUE"))
    key, equals, text = item.partition("=")
    parts = tuple(part.strip() for part in key.split("."))
    if not equals or not key.strip() or not all(parts):
        raise malformed
    text = text.strip()
    try:
        parsed = tomllib.loads("v = " + text)
    except tomllib.TOMLDecodeError:
        parsed = None
    except (ValueError, RecursionError) as exc:
        # tomllib's own limits: integers of > 4300 digits, very deep nesting
        raise CaseError(_one_line(f"{OVERRIDE_SOURCE} {key.strip()!r}: value cannot be read: "
                                  f"{_toml_limit(exc)}")) from None
    if parsed is not None and list(parsed) == ["v"]:
        return parts, parsed["v"]
    return parts, text


def apply_overrides(raw: dict[str, Any], overrides: Iterable[str]) -> list[tuple[str, ...]]:
    """Set each ``KEY=VALUE`` in ``raw`` (in place); returns the key paths set."""
    paths = []
    for item in overrides:
        path, value = parse_override(item)
        table = raw
        for depth, part in enumerate(path[:-1]):
            child = table.setdefault(part, {})
            if not isinstance(child, dict):
                raise CaseError(_one_line(f"{OVERRIDE_SOURCE} '{item}': "
                                          f"'{'.'.join(path[:depth + 1])}' is not a table"))
            table = child
        table[path[-1]] = value
        paths.append(path)
    return paths


# ---------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------

def parse_case(text: str, path: str = "<case>", overrides: Sequence[str] = ()) -> Case:
    """Validate case-file ``text`` (named ``path`` in messages) with ``overrides``."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(_one_line(f"{path}: invalid TOML: {exc}")) from None
    except (ValueError, RecursionError) as exc:
        raise CaseError(_one_line(f"{path}: invalid TOML: {_toml_limit(exc)}")) from None
    overrides = tuple(overrides)
    override_paths = apply_overrides(raw, overrides)
    validator = _Validator(path, Path(path).stem, override_paths)
    sections, validated = validator.validate(raw)
    return Case(path=path, text=text, raw=validated, overrides=overrides, sections=sections)


def load_case(path: str, overrides: Sequence[str] = ()) -> Case:
    """Read, override and validate the case file at ``path``.

    Raises CaseError (one line, naming the file or ``--set``) for any problem.
    """
    path = str(path)
    try:
        with open(path, "rb") as stream:
            data = stream.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        reason = exc.strerror or exc
        raise CaseError(_one_line(f"{path}: cannot read case file: {reason}")) from None
    if len(data) > MAX_FILE_BYTES:
        raise CaseError(f"{path}: cannot read case file: larger than {MAX_FILE_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CaseError(f"{path}: cannot read case file: not UTF-8 text ({exc.reason} "
                        f"at byte {exc.start})") from None
    return parse_case(text, path, overrides)


# ---------------------------------------------------------------------------
# Reference
# ---------------------------------------------------------------------------

def _type_doc(spec: Key | FreeTable) -> str:
    if isinstance(spec, FreeTable):
        return "table of " + " / ".join(spec.value_types)
    if spec.type == "expression":
        kind = f"expression ({EXPRESSION_VARIABLES[spec.variables]})"
    else:
        kind = spec.type
    return f"{kind} × dimension" if spec.per_axis else kind


def _default_doc(spec: Key | FreeTable) -> str:
    if isinstance(spec, FreeTable):
        return "empty"
    if spec.default_doc is not None:
        return spec.default_doc
    if spec.default is REQUIRED:
        return "**required**"
    if spec.default is None:
        return "unset"
    return f"`{_toml_value(spec.default)}`"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def _allowed_doc(spec: Key | FreeTable) -> str:
    if isinstance(spec, FreeTable):
        return f"names: {spec.name_doc}" if spec.name_doc else ""
    if spec.choices is not None:
        return ", ".join(f"`{_toml_value(c)}`" for c in spec.choices)
    if spec.range is not None:
        return f"{spec.range}"
    return ""


def _row(cells: Iterable[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def reference_markdown() -> str:
    """The README's "Case file reference" section, generated from :data:`SCHEMA`."""
    functions = textwrap.wrap(f"{', '.join(FUNCTIONS)} (numpy's, erf and erfc math's elementwise, called by name).", 88)
    lines = [
        "## Case file reference",
        "",
        "<!-- Generated by `python -m mpisph.case --reference`; edit mpisph/case.py, not this. -->",
        "",
        "A case is a TOML file.  Unknown sections and keys are errors (with a suggestion),",
        "as are wrong types (`true` is not a number; `1` is accepted for a float), NaN/inf,",
        "values out of range and arrays whose length is not the `dimension`.",
        "Keys marked ★ have fixed names that other tools rely on.",
        "",
        "Any key can be changed from the command line with `--set KEY=VALUE`, e.g.",
        "`--set time.end=0.5`, `--set phases.water.density=1000`,",
        "`--set initial.pressure=sin(x)`: VALUE is read as a TOML value, or else as a string,",
        "and checked exactly like the file's keys.",
        "",
        "**Expressions** are strings of numbers, the variables of the key (x, y, z, t),",
        f"`{'`, `'.join(CONSTANTS)}`, the `[parameters]`, `+ - * / ** % //`, comparisons",
        "(`< <= > >= == !=`, giving 1 or 0), `a if condition else b`, and the functions",
        *functions,
        "Nothing else is accepted (no attribute access, subscripts, strings or keyword",
        "arguments).",
        "",
    ]
    for name, section in SCHEMA.items():
        heading = f"[{name}.<name>]" if section.named else f"[{name}]"
        notes = []
        if section.required:
            notes.append("required")
        if section.optional:
            notes.append("optional")
        lines.append(f"### `{heading}`" + (f" ({', '.join(notes)})" if notes else ""))
        lines.append("")
        lines.append(section.doc)
        lines.append("")
        if section.free is not None:
            lines.append(f"Free-form: `name = value`, {section.free.doc}; value: "
                         f"{' / '.join(section.free.value_types)}; names: {section.free.name_doc}.")
            lines.append("")
            continue
        lines.append(_row(["Key", "Type", "Default", "Allowed", "Meaning"]))
        lines.append(_row(["---"] * 5))
        for key, spec in section.keys.items():
            star = "★ " if spec.fixed else ""
            shown = f"[{name}.{key}]" if isinstance(spec, FreeTable) else key
            lines.append(_row([f"{star}`{shown}`", _type_doc(spec), _default_doc(spec),
                               _allowed_doc(spec), spec.doc]))
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mpisph.case --reference`` | ``python -m mpisph.case CASE [--set K=V]``."""
    parser = argparse.ArgumentParser(
        prog="python -m mpisph.case",
        description="Print the case-file reference, or check a case file.")
    parser.add_argument("case", nargs="?", help="case file to validate (prints its table as JSON)")
    parser.add_argument("--reference", action="store_true",
                        help="print the markdown reference of the case-file schema")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a key (repeatable)")
    args = parser.parse_args(argv)
    if args.reference:
        sys.stdout.write(reference_markdown())
        return 0
    if args.case is None:
        parser.error("give a case file or --reference")
    try:
        case = load_case(args.case, args.overrides)
    except CaseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(json.dumps(case.raw, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
