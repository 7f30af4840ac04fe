"""Hardening (issue #9): whatever the case file says, the run ends with one line and the
documented exit code -- broken and random case files (property-based, mutations of
runs/taylor_green.toml), a time step far too large, an unwritable output directory, a
rank killed mid-run -- and the memory guard refuses a case before allocating it.  Every
failure mode also runs as a real ``mpirun -n 2`` job (``test_two_ranks_*``) that must end
within FAULT_SECONDS with its exit code and one line, the earlier outputs loadable.

Example counts come from the Hypothesis profile (tests/conftest.py): "ci" (default)
is derandomized and bounded; MPISPH_HYPOTHESIS_PROFILE=nightly runs many more.
"""
from __future__ import annotations

import copy
import datetime
import glob
import math
import os
import re
import signal
import subprocess
import tempfile
import time
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis.errors import InvalidArgument
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from conftest import MPI_ENV, PYTHON, REPO
from test_io import fill_the_disk
from mpisph import resources
from mpisph.case import SCHEMA, Key, load_case, parse_case
from mpisph.errors import CaseError

CASE = os.path.join(REPO, "runs", "taylor_green.toml")
CASE_3D = os.path.join(REPO, "runs", "taylor_green_3d.toml")
with open(CASE, encoding="utf-8") as _stream:
    VALID_TEXT = _stream.read()
VALID = tomllib.loads(VALID_TEXT)
SOURCE = "case.toml"          # how parse_case names the text in messages

CLI_EXAMPLES = max(15, settings.default.max_examples // 10)
"""Command-line examples (one process each): 15 in CI, a tenth of the in-process count nightly."""
CLI_SECONDS = 20.0
"""Time bound of one broken-case run of the command line."""


# ---------------------------------------------------------------------------
# Writing TOML (the standard library only reads it)
# ---------------------------------------------------------------------------

def toml_string(text: str) -> str:
    escaped = []
    for char in text:
        if char in '"\\':
            escaped.append("\\" + char)
        elif ord(char) < 0x20 or ord(char) == 0x7F:     # TOML forbids raw control characters
            escaped.append(f"\\u{ord(char):04x}")
        else:
            escaped.append(char)
    return '"' + "".join(escaped) + '"'


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, datetime.date):
        return value.isoformat()
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{toml_string(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML form for {value!r}")


def toml_document(table: dict[str, Any]) -> str:
    """Top-level values first, then one [section] per table (sub-tables inline)."""
    lines = [f"{toml_string(k)} = {toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    for name, section in table.items():
        if isinstance(section, dict):
            lines.append(f"[{toml_string(name)}]")
            lines.extend(f"{toml_string(k)} = {toml_value(v)}" for k, v in section.items())
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# Mutations of the valid case
# ---------------------------------------------------------------------------

DELETE = object()


@dataclass(frozen=True)
class Mutation:
    """Set (or delete) one entry of the valid case's table."""

    what: str
    path: tuple[str, ...]
    value: Any = DELETE

    def apply(self, raw: dict[str, Any]) -> dict[str, Any]:
        out = copy.deepcopy(raw)
        table = out
        for part in self.path[:-1]:
            if not isinstance(table.get(part), dict):
                table[part] = {}          # a value on the way becomes a table
            table = table[part]
        if self.value is DELETE:
            table.pop(self.path[-1], None)
        else:
            table[self.path[-1]] = self.value
        return out

    def text(self) -> str:
        return toml_document(self.apply(VALID))

    def override(self) -> str | None:
        """The same change as ``--set KEY=VALUE``; None for a deletion or a key it cannot spell."""
        spellable = all(part and part == part.strip() and not set(part) & set(".=")
                        for part in self.path)
        if self.value is DELETE or not spellable:
            return None
        return f"{'.'.join(self.path)}={toml_value(self.value)}"


def _schema_keys() -> list[tuple[tuple[str, ...], Key]]:
    keys = []
    for name, section in SCHEMA.items():
        if section.free is not None:
            continue
        prefix = (name, "fluid") if section.named else (name,)
        keys.extend((prefix + (key,), spec) for key, spec in section.keys.items()
                    if isinstance(spec, Key))
    return keys


SCHEMA_KEYS = _schema_keys()
DIMENSION = VALID["case"]["dimension"]
FLOAT_KEYS = [(p, s) for p, s in SCHEMA_KEYS if s.type == "float"]
RANGED_KEYS = [(p, s) for p, s in SCHEMA_KEYS if s.range is not None]
CHOICE_KEYS = [(p, s) for p, s in SCHEMA_KEYS if s.choices is not None]
EXPRESSION_PATHS = [("initial", "velocity", 0), ("initial", "velocity", 1), ("initial", "pressure"),
                    ("analytic", "velocity", 0), ("analytic", "velocity", 1),
                    ("analytic", "decay_rate")]
REQUIRED_PATHS = [("case",), ("case", "dimension"), ("domain",), ("domain", "lower"),
                  ("domain", "upper"), ("particles",), ("particles", "spacing"), ("phases",),
                  ("phases", "fluid", "density"), ("phases", "fluid", "viscosity"), ("time",),
                  ("time", "end")]

names = st.text(max_size=12)
finite = st.floats(allow_nan=False, allow_infinity=False)
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
tables = st.dictionaries(names, st.integers(-9, 9), max_size=2)
dates = st.dates()
scalars = st.one_of(st.booleans(), st.integers(-10**6, 10**6), st.floats(), names, dates)
toml_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                           | st.dictionaries(names, inner, max_size=3), max_leaves=8)

_WRONG = {
    "float": [st.booleans(), names, st.lists(st.integers(), max_size=3), tables, dates],
    "int": [st.booleans(), finite, names, st.lists(st.integers(), max_size=3), tables, dates],
    "bool": [st.integers(), st.floats(), names, st.lists(st.booleans(), max_size=3), tables, dates],
    "str": [st.booleans(), st.integers(), st.floats(), st.lists(names, max_size=3), tables, dates],
    "expression": [st.booleans(), st.lists(names, max_size=3), tables, dates],
}
_GOOD = {"float": st.floats(-10, 10), "int": st.integers(0, 9), "bool": st.booleans(),
         "str": st.sampled_from(["a", "cg"]), "expression": st.sampled_from(["0", "x", "1.5"])}


def _wrong_value(spec: Key) -> st.SearchStrategy:
    wrong = st.one_of(_WRONG[spec.type])
    if not spec.per_axis:
        return wrong
    good = _GOOD[spec.type]
    return st.one_of(
        st.one_of(_WRONG["float"] if spec.type == "bool" else _WRONG["bool"]).filter(
            lambda v: not isinstance(v, list)),                                  # not an array
        st.lists(good, max_size=5).filter(lambda v: len(v) != DIMENSION),        # wrong length
        st.tuples(wrong, good, st.booleans()).map(lambda t: [t[0], t[1]] if t[2] else [t[1], t[0]]),
    )


@st.composite
def wrong_types(draw) -> Mutation:
    path, spec = draw(st.sampled_from(SCHEMA_KEYS))
    return Mutation("wrong type", path, draw(_wrong_value(spec)))


def _outside(spec: Key) -> st.SearchStrategy:
    r, options = spec.range, []
    if spec.type == "int":
        if r.low is not None:
            top = math.ceil(r.low) - 1 if r.low_inclusive else math.floor(r.low)
            options.append(st.integers(max_value=top, min_value=-2**70))
        if r.high is not None:
            bottom = math.floor(r.high) + 1 if r.high_inclusive else math.ceil(r.high)
            options.append(st.integers(min_value=bottom, max_value=2**70))
        options.append(st.integers(min_value=2**63, max_value=10**30))        # beyond int64
        return st.one_of(options)
    if r.low is not None:
        options.append(st.floats(max_value=r.low, exclude_max=r.low_inclusive, allow_nan=False,
                                 allow_infinity=False))
    if r.high is not None:
        options.append(st.floats(min_value=r.high, exclude_min=r.high_inclusive, allow_nan=False,
                                 allow_infinity=False))
    return st.one_of(options)


@st.composite
def bad_numbers(draw) -> Mutation:
    """Out of range (negative, huge), not a choice, NaN or infinite."""
    kind = draw(st.sampled_from(["range", "choice", "non-finite"]))
    if kind == "range":
        path, spec = draw(st.sampled_from(RANGED_KEYS))
        return Mutation("out of range", path, draw(_outside(spec)))
    if kind == "choice":
        path, spec = draw(st.sampled_from(CHOICE_KEYS))
        value = (draw(st.integers().filter(lambda v: v not in spec.choices)) if spec.type == "int"
                 else draw(names.filter(lambda v: v not in spec.choices)))
        return Mutation("not a choice", path, value)
    path, spec = draw(st.sampled_from(FLOAT_KEYS))
    value = draw(non_finite)
    if spec.per_axis:
        value = draw(st.permutations([value, 0.5]))
    return Mutation("non-finite", path, value)


@st.composite
def missing_or_unknown(draw) -> Mutation:
    kind = draw(st.sampled_from(["missing", "unknown key", "unknown section", "top-level key"]))
    if kind == "missing":
        return Mutation("missing", draw(st.sampled_from(REQUIRED_PATHS)))
    value = draw(toml_values)
    if kind == "unknown key":
        path = draw(st.sampled_from([p[:-1] for p, _ in SCHEMA_KEYS]))
        known = SCHEMA[path[0]].keys
        key = draw(names.filter(lambda k: k not in known))
        return Mutation("unknown key", path + (key,), value)
    name = draw(names.filter(lambda k: k not in SCHEMA))
    if kind == "unknown section":
        return Mutation("unknown section", (name,), draw(tables))
    return Mutation("top-level key", (name,), draw(scalars))


@st.composite
def bad_geometry(draw) -> Mutation:
    """An empty domain, a spacing larger than the box, or more particles than allowed."""
    kind = draw(st.sampled_from(["empty domain", "spacing larger than the box", "too many particles"]))
    if kind == "empty domain":
        axis = draw(st.integers(0, DIMENSION - 1))
        upper = list(VALID["domain"]["upper"])
        upper[axis] = VALID["domain"]["lower"][axis] - draw(st.floats(0, 1e300))
        return Mutation(kind, ("domain", "upper"), upper)
    if kind == "spacing larger than the box":
        return Mutation(kind, ("particles", "spacing"),
                        draw(st.floats(0.25, 1e300, exclude_min=True)))
    return Mutation(kind, ("particles", "spacing"), draw(st.floats(0, 2e-5, exclude_min=True)))


UNSAFE = [
    "__import__('os').system('true')", "x.real", "().__class__.__bases__[0].__subclasses__()",
    "(lambda: 1)()", "[x for x in (1, 2)]", "sin(x=1)", "x[0]", "open('/etc/passwd')",
    "eval('1')", "exec('1')", "globals()", "__builtins__", "'a'", "b'a'", "(y := 1)",
    "x and y", "not x", "x @ y", "{1: 2}", "{1}", "f'{x}'", "...", "None", "True", "1j",
    "x is y", "x in y", "~x", "x << 1", "import os", "x; y", "yield x", "getattr(x, 'real')",
    "sin(*x)", "sin", "x = 1", "print(1)", "sin(x, y)", "where(x)", "", "x +", "\x00",
]
NON_FINITE_CONSTANTS = ["nan", "inf", "1e400", "0/0", "1/0", "log(0)", "sqrt(-1)", "exp(1000)",
                        "10**400", "U/0", "-1e400*2", "arccos(2)"]


@st.composite
def unsafe_expressions(draw) -> Mutation:
    """Unsafe constructs, very long or deeply nested text, NaN/inf constants."""
    kind = draw(st.sampled_from(["unsafe", "long", "deep", "non-finite constant"]))
    path = draw(st.sampled_from(EXPRESSION_PATHS))
    if kind == "unsafe":
        context = draw(st.sampled_from(["{}", "1 + {}", "sin({})", "({}) * x", "where(x < 0.5, {}, 0)"]))
        text = context.format(draw(st.sampled_from(UNSAFE)))
    elif kind == "long":
        text = "x+" * draw(st.integers(1000, 5000)) + "x"
    elif kind == "deep":
        depth = draw(st.integers(41, 3000))
        text = draw(st.sampled_from(["(" * depth + "x" + ")" * depth, "-" * depth + "x",
                                     "sin(" * depth + "x" + ")" * depth, "x**" * depth + "x"]))
    else:
        path = draw(st.sampled_from([("initial", "pressure"), ("analytic", "decay_rate"),
                                     ("initial", "velocity", 0)]))
        text = draw(st.sampled_from(NON_FINITE_CONSTANTS))
    section, key, *index = path
    value = text
    if index:
        value = list(VALID[section][key])
        value[index[0]] = text
    return Mutation(kind + " expression", (section, key), value)


BROKEN = st.one_of(wrong_types(), bad_numbers(), missing_or_unknown(), bad_geometry(),
                   unsafe_expressions())
"""Mutations every one of which parse_case must refuse."""


# ---------------------------------------------------------------------------
# In-process: parse_case refuses with one CaseError line, and raises nothing else.
# These are pure (text in, CaseError out, no MPI): marked serial so that under
# mpirun every rank does not repeat the same examples.
# ---------------------------------------------------------------------------

def refusal(text: str, overrides: tuple[str, ...] = ()) -> str:
    """parse_case's message for a case it must refuse; any other outcome fails the test."""
    with pytest.raises(CaseError) as info:
        parse_case(text, SOURCE, overrides)
    return checked_message(info.value)


def checked_message(error: CaseError) -> str:
    message = str(error)
    try:
        note(f"message: {message}")
    except InvalidArgument:      # called from a plain (non-hypothesis) test
        pass
    assert message.splitlines() == [message], "a CaseError message must be one line"
    assert message.startswith((f"{SOURCE}: ", "--set")), message
    return message


def outcome(text: str, overrides: tuple[str, ...] = ()) -> str | None:
    """parse_case's message, or None when the case is valid: never another exception."""
    try:
        parse_case(text, SOURCE, overrides)
    except CaseError as error:
        return checked_message(error)
    return None


@pytest.mark.serial
def test_the_toml_writer_round_trips_the_valid_case():
    assert tomllib.loads(toml_document(VALID)) == VALID
    assert parse_case(toml_document(VALID), SOURCE).raw == parse_case(VALID_TEXT, SOURCE).raw


def _assert_refused_in_file_and_by_set(mutation: Mutation) -> None:
    note(f"{mutation.what}: {mutation.path} = {mutation.value!r}")
    from_file = refusal(mutation.text())
    override = mutation.override()
    if override is not None:
        from_set = refusal(VALID_TEXT, (override,))
        # the same problem, named as coming from the command line
        assert from_set == "--set" + from_file[len(SOURCE):]


@pytest.mark.serial
@given(wrong_types())
def test_wrong_types_are_refused(mutation):
    _assert_refused_in_file_and_by_set(mutation)


@pytest.mark.serial
@given(bad_numbers())
def test_out_of_range_huge_negative_and_non_finite_numbers_are_refused(mutation):
    _assert_refused_in_file_and_by_set(mutation)


@pytest.mark.serial
@given(missing_or_unknown())
def test_missing_and_unknown_sections_and_keys_are_refused(mutation):
    _assert_refused_in_file_and_by_set(mutation)


# case.py's particle count overflows to inf for a tiny spacing (numpy warns; inf is refused)
@pytest.mark.serial
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@given(bad_geometry())
def test_empty_domains_and_unusable_spacings_are_refused(mutation):
    _assert_refused_in_file_and_by_set(mutation)


@pytest.mark.serial
@given(unsafe_expressions())
def test_unsafe_long_deep_and_non_finite_expressions_are_refused(mutation):
    _assert_refused_in_file_and_by_set(mutation)


@pytest.mark.serial
@given(path=st.sampled_from([p for p, _ in SCHEMA_KEYS]) | st.lists(names, min_size=1, max_size=3).map(tuple),
       value=toml_values)
def test_any_value_anywhere_is_accepted_or_refused_in_one_line(path, value):
    mutation = Mutation("random value", path, value)
    outcome(mutation.text())
    if mutation.override() is not None:
        outcome(VALID_TEXT, (mutation.override(),))


@st.composite
def text_edits(draw) -> str:
    lines = VALID_TEXT.splitlines(keepends=True)
    kind = draw(st.sampled_from(["drop line", "repeat line", "insert", "truncate", "replace"]))
    at = draw(st.integers(0, len(lines) - 1))
    if kind == "drop line":
        return "".join(lines[:at] + lines[at + 1:])
    if kind == "repeat line":
        return "".join(lines[:at + 1] + lines[at:])
    offset = draw(st.integers(0, len(VALID_TEXT)))
    if kind == "truncate":
        return VALID_TEXT[:offset]
    junk = draw(st.text(min_size=1, max_size=8) | st.sampled_from(["[", "]", "=", '"', "\n[x]\n", "#"]))
    end = offset + (1 if kind == "replace" else 0)
    return VALID_TEXT[:offset] + junk + VALID_TEXT[end:]


@pytest.mark.serial
@given(text_edits())
def test_edited_text_is_accepted_or_refused_in_one_line(text):
    outcome(text)


@pytest.mark.serial
@given(st.lists(st.builds(lambda key, value: f"{key}={value}",
                          st.sampled_from([".".join(p) for p, _ in SCHEMA_KEYS]) | names,
                          toml_values.map(toml_value) | names), min_size=1, max_size=3))
def test_random_overrides_are_accepted_or_refused_in_one_line(overrides):
    outcome(VALID_TEXT, tuple(overrides))


# Known gaps, found by the strategies above with larger values; strict, so a fix shows up.

@pytest.mark.serial
@pytest.mark.parametrize("where", ["file", "--set"])
def test_integer_beyond_the_digit_limit_is_a_case_error(where):
    digits = "9" * 5000
    if where == "file":
        refusal(VALID_TEXT.replace("end = 1.0", f"end = {digits}"))
    else:
        refusal(VALID_TEXT, (f"time.end={digits}",))


@pytest.mark.serial
@pytest.mark.parametrize("where", ["file", "--set"])
def test_deeply_nested_toml_is_a_case_error(where):
    nested = "[" * 2000 + "]" * 2000
    if where == "file":
        refusal(VALID_TEXT.replace("end = 1.0", f"end = {nested}"))
    else:
        refusal(VALID_TEXT, (f"time.end={nested}",))


# ---------------------------------------------------------------------------
# The real command line
# ---------------------------------------------------------------------------

def run_mpisph(*args, timeout: float = 60, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "mpisph", *args], capture_output=True, text=True,
                          encoding="utf-8", errors="backslashreplace", cwd=REPO,
                          timeout=timeout, env=dict(os.environ, **(env or {})))


def run_mpirun(n: int, *args, timeout: float = 60, env: dict | None = None):
    return subprocess.run(["mpirun", "-n", str(n), PYTHON, "-m", "mpisph", *args],
                          capture_output=True, text=True, cwd=REPO, timeout=timeout,
                          env=dict(os.environ, **MPI_ENV, **(env or {})))


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("mpisph: error: ")]


@pytest.mark.serial
@settings(max_examples=CLI_EXAMPLES, deadline=None, derandomize=settings.default.derandomize,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(mutation=BROKEN, by_set=st.booleans())
def test_broken_case_on_the_command_line(mutation, by_set):
    note(f"{mutation.what}: {mutation.path} = {mutation.value!r}")
    with tempfile.TemporaryDirectory(prefix="mpisph-hardening-") as tmp:
        case = os.path.join(tmp, "case.toml")
        overrides = (mutation.override(),) if by_set and mutation.override() else ()
        with open(case, "w", encoding="utf-8") as stream:
            stream.write(VALID_TEXT if overrides else mutation.text())
        with pytest.raises(CaseError) as expected:
            load_case(case, overrides)
        out = os.path.join(tmp, "out")
        started = time.monotonic()
        result = run_mpisph(case, "-o", out, *(a for o in overrides for a in ("--set", o)),
                            timeout=2 * CLI_SECONDS)
        elapsed = time.monotonic() - started
        assert result.returncode == 2, result.stderr
        assert result.stderr.splitlines() == [f"mpisph: error: {expected.value}"]
        assert "Traceback" not in result.stdout + result.stderr
        assert not os.path.exists(out)
        assert elapsed < CLI_SECONDS


@pytest.mark.serial
def test_time_step_far_too_large_stops_with_exit_3(tmp_path):
    started = time.monotonic()
    result = run_mpisph(CASE, "-o", str(tmp_path / "out"), "--set", "time.dt=0.5",
                        "--set", "time.end=1.0", timeout=60)
    assert time.monotonic() - started < 30
    assert result.returncode == 3, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) == 1, result.stderr
    # the step and what failed: particles moving past the kernel support within the
    # step (caught before the pressure solve), the KSP reason, or the non-finite field
    assert re.search(r"(step 1: particles moved [\d.e+]+ h within the step"
                     r"|pressure solve failed at step 1: KSP \w+ DIVERGED_\w+"
                     r"|non-finite [xvp] at step 1)", errors[0]), errors[0]
    others = [line for line in result.stderr.splitlines() if line not in errors]
    assert all(line.startswith("mpisph: warning: ") for line in others), result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.serial
def test_time_step_too_large_on_two_ranks_gives_one_line(tmp_path):
    started = time.monotonic()
    result = run_mpirun(2, CASE, "-o", str(tmp_path / "out"), "--set", "time.dt=0.05")
    assert time.monotonic() - started < 30
    assert result.returncode == 3, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and re.search(r"at step \d+: KSP \w+ DIVERGED_\w+", errors[0]), result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.serial
def test_blow_up_that_the_solver_survives_stops_with_exit_3(tmp_path):
    result = run_mpisph(CASE, "-o", str(tmp_path / "out"), "--set", "time.dt=0.5",
                        "--set", "time.end=1.0", "--set", 'solver.ksp_type="gmres"', timeout=60)
    assert result.returncode == 3, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and "step 1: particles moved" in errors[0], result.stderr


@pytest.mark.serial
def test_unknown_petsc_solver_type_is_a_case_error(tmp_path):
    result = run_mpisph(CASE, "-o", str(tmp_path / "out"), "--set", 'solver.ksp_type="bogus"',
                        "--set", "time.end=0.0025", timeout=60)
    assert result.returncode == 2, result.stderr
    assert error_lines(result.stderr) == result.stderr.splitlines()
    assert "bogus" in result.stderr


# ---------------------------------------------------------------------------
# Faults: an unwritable output directory, a rank killed mid-run
# ---------------------------------------------------------------------------

@pytest.mark.serial
@pytest.mark.parametrize("where", ["under a regular file", "a regular file", "in /proc"])
def test_unwritable_output_directory_exits_4(tmp_path, where):
    regular = tmp_path / "file"
    regular.write_text("not a directory\n")
    out = {"under a regular file": str(regular / "out"), "a regular file": str(regular),
           "in /proc": "/proc/mpisph-hardening-out"}[where]
    result = run_mpisph(CASE, "-o", out, "--set", "time.end=0.0025", timeout=60)
    assert result.returncode == 4, result.stderr
    assert result.stderr.splitlines() == error_lines(result.stderr)
    assert len(error_lines(result.stderr)) == 1 and out in result.stderr
    assert regular.read_text() == "not a directory\n"


def _descendants(root: int) -> list[int]:
    """Pids of every process below ``root``, from /proc (no psutil)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stream:
                    parent = int(stream.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(parent, []).append(int(entry))
    found, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _mpi_rank(pid: int) -> int | None:
    """The MPI rank of an mpisph process, None for any other process."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as stream:
            command = stream.read().split(b"\0")
        with open(f"/proc/{pid}/environ", "rb") as stream:
            environment = stream.read().split(b"\0")
    except OSError:
        return None
    if b"mpisph" not in command:
        return None
    for item in environment:
        if item.startswith(b"OMPI_COMM_WORLD_RANK="):
            return int(item.split(b"=", 1)[1])
    return None


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stream:
            return stream.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.serial
def test_rank_killed_mid_run_ends_the_whole_job(tmp_path):
    out = tmp_path / "out"
    job = subprocess.Popen(["mpirun", "-n", "2", PYTHON, "-m", "mpisph", CASE, "-o", str(out),
                            "--set", "time.end=1.0"], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, cwd=REPO,
                           env=dict(os.environ, **MPI_ENV), start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        rows = 0
        while rows < 3 and time.monotonic() < deadline and job.poll() is None:
            try:
                rows = (out / "diagnostics.csv").read_text().count("\n") - 1
            except OSError:
                pass
            time.sleep(0.05)
        assert rows >= 3 and job.poll() is None, "the job did not reach step 3"
        ranks = {_mpi_rank(pid): pid for pid in _descendants(job.pid)}
        assert {0, 1} <= set(ranks), ranks
        os.kill(ranks[1], signal.SIGKILL)
        killed = time.monotonic()
        _, stderr = job.communicate(timeout=30)
        assert job.returncode != 0
        while _alive(ranks[0]) and time.monotonic() - killed < 30:
            time.sleep(0.05)                       # mpirun may return before rank 0 is gone
        assert not _alive(ranks[0]), "rank 0 outlived the job"
        assert time.monotonic() - killed < 30
        assert "Traceback" not in stderr
    finally:
        try:
            os.killpg(job.pid, signal.SIGKILL)     # whatever is left of the job's own session
        except ProcessLookupError:
            pass
        job.wait()


# ---------------------------------------------------------------------------
# Every failure mode on two ranks: exit code, one line naming the cause, no traceback,
# within a time bound, and the outputs written before the failure intact and loadable
# ---------------------------------------------------------------------------

POISEUILLE = os.path.join(REPO, "runs", "poiseuille.toml")
FAULT_SECONDS = 30.0
"""Time bound of one failing run on 2 ranks (measured 3-5 s; the machine is shared)."""
TINY = ["--set", "particles.spacing=0.1", "--set", "output.every=2", "--set", "checkpoint.every=2"]
"""10 x 10 particles, a snapshot and a checkpoint every second step."""
ADAPTIVE_TEXT = re.sub(r"(?m)^dt = .*\n", "", VALID_TEXT)
"""Taylor-Green with the adaptive step (time.dt unset)."""
MPIRUN_NOISE = ("Traceback", "PETSC ERROR", "Segmentation", "core dumped")


@dataclass
class Failure:
    code: int
    error: str            # the one mpisph error line (empty for a killed rank)
    stderr: str
    outdir: str
    seconds: float


def fail_on_two_ranks(tmp_path, *args, case: str = CASE, env: dict | None = None,
                      outdir=None) -> Failure:
    """Run ``mpirun -n 2 python -m mpisph CASE -o OUT ARGS`` that must fail; check the
    time bound and that it ends with at most one mpisph error line and no crash report."""
    outdir = str(outdir or tmp_path / "out")
    started = time.monotonic()
    result = run_mpirun(2, case, "-o", outdir, *args, env=env, timeout=2 * FAULT_SECONDS)
    seconds = time.monotonic() - started
    assert seconds < FAULT_SECONDS, f"{seconds:.1f} s\n{result.stderr}"
    assert result.returncode != 0, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) <= 1, result.stderr
    assert not any(word in result.stderr for word in MPIRUN_NOISE), result.stderr
    mine = [line for line in result.stderr.splitlines() if line.startswith("mpisph:")]
    assert all(line in errors or line.startswith("mpisph: warning: ") for line in mine), mine
    return Failure(result.returncode, errors[0] if errors else "", result.stderr, outdir, seconds)


def failed_step(failure: Failure, code: int, pattern: str) -> int:
    """The step the one error line names; the line must match ``pattern`` (a regex whose
    group 'step' is the step) and the exit code must be ``code``."""
    assert failure.code == code, failure.stderr
    match = re.search(pattern, failure.error)
    assert match, failure.error
    return int(match.group("step"))


def assert_outputs_intact(outdir: str, before: int, particles: int = 100,
                          failure_snapshot: bool = True) -> None:
    """Every snapshot and checkpoint of a step < ``before`` loads with its step and all
    particles; no temporary file is left; the newest checkpoint is the last one due
    (every second step) and a restart could open it."""
    from mpisph import checkpoint
    from mpisph.io import read_snapshot
    from conftest import COMM
    snapshots = sorted(glob.glob(os.path.join(outdir, "snapshots", "step_*.h5")))
    steps = [int(re.search(r"step_(\d+)", p).group(1)) for p in snapshots]
    assert steps == list(range(0, before, 2)), steps
    for path, step in zip(snapshots, steps):
        snap = read_snapshot(path)
        assert snap["attrs"]["step"] == step and sorted(snap["id"]) == list(range(particles))
    assert not glob.glob(os.path.join(outdir, "*", "*.tmp")), os.listdir(outdir)
    saved = checkpoint.list_checkpoints(outdir)
    due = [s for s in range(2, before, 2)][-2:]          # checkpoint.keep = 2 (default)
    assert [s for s, _ in saved] == due, saved
    if saved:
        newest = checkpoint.Checkpoint.open(COMM, saved[-1][1])
        assert newest.step == due[-1] and newest.attrs["n_global"] == particles
    failures = glob.glob(os.path.join(outdir, "snapshots", "failure_step_*.h5"))
    if failure_snapshot:
        assert failures == [os.path.join(outdir, "snapshots", f"failure_step_{before:07d}.h5")]
        snap = read_snapshot(failures[0])
        assert snap["attrs"]["step"] == before and len(snap["id"]) == particles
    else:
        assert failures == []


def adaptive_case(tmp_path) -> str:
    path = tmp_path / "adaptive.toml"
    path.write_text(ADAPTIVE_TEXT)
    return str(path)


@pytest.mark.serial
def test_two_ranks_a_time_step_far_too_large_stops_at_its_step(tmp_path):
    # without the shift limit: with it the 20 steps at this dt finish (the 1/r^2 kicks
    # of the blow-up are what the limit caps), and the point here is a solve that
    # diverges
    failure = fail_on_two_ranks(tmp_path, *TINY, "--set", "time.dt=0.05",
                                "--set", "shifting.max_displacement=0")
    step = failed_step(failure, 3, r"at step (?P<step>\d+): KSP cg DIVERGED_\w+ \(-\d+\) after "
                                   r"\d+ iterations .*; state written to \S+failure_step_\d+\.h5$")
    assert step > 2                      # it ran a while: there is something to keep
    assert_outputs_intact(failure.outdir, step)
    # warned once (rank 0), with the figures: CFL 0.25 h / v_max, h = 0.1, v_max = sin(0.4 pi)
    all_warnings = [line for line in failure.stderr.splitlines() if line.startswith("mpisph: warning")]
    # the blow-up may also cluster particles first: that warning too comes once at most
    assert sum("particle clustering" in line for line in all_warnings) <= 1
    warnings = [line for line in all_warnings if "particle clustering" not in line]
    limit = 0.25 * 0.1 / math.sin(0.4 * math.pi)
    assert warnings == [f"mpisph: warning: time.dt = 0.05 exceeds the CFL/viscous/force limit "
                        f"{limit:.4g} (METHOD.md §4); the run may be inaccurate or unstable"]


@pytest.mark.serial
def test_two_ranks_the_ksp_iteration_limit_stops_the_run(tmp_path):
    failure = fail_on_two_ranks(tmp_path, *TINY, "--set", "solver.max_it=1",
                                "--set", "solver.rtol=1e-12")
    step = failed_step(failure, 3, r"pressure solve failed at step (?P<step>1): KSP cg "
                                   r"DIVERGED_MAX_IT \(-3\) after 1 iterations")
    assert_outputs_intact(failure.outdir, step)


@pytest.mark.serial
def test_two_ranks_an_adaptive_step_below_its_floor_names_the_fastest_particle(tmp_path):
    # a uniform stream along x accelerating as exp(30 t), fastest where sin(2 pi y) = 1:
    # the CFL step 0.25 h / v falls below 0.01 once v > 2.5, at step 3
    failure = fail_on_two_ranks(tmp_path, *TINY, "--set", "checkpoint.every=1",
                                "--set", "time.dt_min=0.01", "--set", "flow.prescribed=true",
                                "--set", 'flow.velocity=["exp(30*t)*(1 + 0.5*sin(2*pi*y))", "0"]',
                                case=adaptive_case(tmp_path))
    match = re.fullmatch(r"mpisph: error: step (?P<step>3) \(t = [\d.]+\): the time step "
                         r"(?P<dt>[\d.e-]+) is below its floor 0\.01 \(time\.dt_min\), set by "
                         r"the CFL limit: particle id (?P<id>\d+) at \((?P<x>[\d.e-]+), "
                         r"(?P<y>[\d.e-]+)\) moves at (?P<speed>[\d.]+); state written to "
                         r"\S+failure_step_0000003\.h5", failure.error)
    assert match and failure.code == 3, failure.error
    assert float(match["dt"]) == pytest.approx(0.25 * 0.1 / float(match["speed"]), rel=1e-3)
    assert 2.5 < float(match["speed"]) and abs(float(match["y"]) - 0.25) < 0.06  # sin(2 pi y) ~ 1
    from mpisph.io import read_snapshot
    snap = read_snapshot(os.path.join(failure.outdir, "snapshots", "failure_step_0000003.h5"))
    speed = np.linalg.norm(snap["v"], axis=1)
    assert speed[list(snap["id"]).index(int(match["id"]))] == pytest.approx(speed.max())
    from mpisph import checkpoint
    assert [s for s, _ in checkpoint.list_checkpoints(failure.outdir)] == [1, 2]


@pytest.mark.serial
def test_two_ranks_nan_from_a_case_expression_mid_run_names_step_key_and_place(tmp_path):
    # finite until t = 0.0126, between steps 5 and 6 (dt = 0.0025): NaN at step 6
    failure = fail_on_two_ranks(tmp_path, *TINY, "--set", "flow.prescribed=true",
                                "--set", 'flow.velocity=["sqrt(0.0126 - t)", "0"]')
    step = failed_step(failure, 3, r"^mpisph: error: step (?P<step>6): --set: flow\.velocity\[0\]: "
                                   r"evaluates to NaN/inf at \(x, y\) = \([\d.e-]+, [\d.e-]+\), "
                                   r"t = 0\.01\d+; state written to")
    assert_outputs_intact(failure.outdir, step)


@pytest.mark.serial
def test_two_ranks_nan_initial_expression_is_refused_before_any_output(tmp_path):
    failure = fail_on_two_ranks(tmp_path, *TINY, "--set", 'initial.pressure="log(x - 0.5)"')
    assert failure.code == 2
    assert re.fullmatch(r"mpisph: error: \S+/taylor_green\.toml: --set: initial\.pressure: evaluates to NaN/inf at "
                        r"\(x, y\) = \([\d.e-]+, [\d.e-]+\)", failure.error), failure.error
    assert not os.path.exists(failure.outdir)


@pytest.mark.serial
def test_two_ranks_a_particle_through_a_wall_names_it(tmp_path):
    # no-slip plates at y = 0 and 1; the fluid is carried down at speed 1, unshifted:
    # the lowest row (y = 0.05) crosses y = 0 during step 5 (dt = 0.012), to y = -0.01
    # (time.max_steps: 0.012 does not divide the case's time.end)
    failure = fail_on_two_ranks(tmp_path, *TINY, "--set", "domain.upper=[1.0, 1.0]",
                                "--set", "time.dt=0.012", "--set", "time.max_steps=10",
                                "--set", "shifting.enabled=false",
                                "--set", "flow.prescribed=true", "--set", 'flow.velocity=["0", "-1"]',
                                case=POISEUILLE)
    step = failed_step(failure, 3, r"^mpisph: error: particle id (?P<id>\d+) left the box through "
                                   r"a wall at step (?P<step>5) \(t = 0\.06\): at \(0\.\d+, "
                                   r"-0\.01\d*\); state written to")
    ident = int(re.search(r"particle id (\d+)", failure.error).group(1))
    assert ident % 10 == 0               # the row nearest the wall (ids run along y fastest)
    assert_outputs_intact(failure.outdir, step)


@pytest.mark.serial
def test_two_ranks_a_rank_that_raises_ends_the_job_naming_it(tmp_path):
    failure = fail_on_two_ranks(tmp_path, *TINY, env={"MPISPH_INJECT_FAULT": "1:5"})
    assert failure.code == 1
    assert failure.error == ("mpisph: error: rank 1: internal error: InjectedFault: fault "
                             "injected at step 5 (set MPISPH_DEBUG=1 for the traceback)")
    assert_outputs_intact(failure.outdir, 5, failure_snapshot=False)


@pytest.mark.serial
def test_two_ranks_an_error_inside_petsc_on_one_rank_ends_the_job_without_a_hang(tmp_path):
    """PETSc failing inside the solve on one rank (hypre's set-up did, for a blown-up run,
    while the other rank waited inside hypre for ever): that rank names the step, the
    PETSc error and the stage, and aborts the job; what was written is kept."""
    failure = fail_on_two_ranks(tmp_path, *TINY, env={"MPISPH_INJECT_FAULT": "1:5:petsc"})
    assert failure.code == 3, failure.stderr
    assert failure.error == ("mpisph: error: rank 1: pressure solve failed at step 5: PETSc "
                             "error 76 in the preconditioner set-up (KSP cg, PC hypre); the "
                             "particle field has most likely blown up (a smaller time step?); "
                             "no failure snapshot (the other ranks may be inside the solve): "
                             "the run is aborted, what it wrote is kept")
    assert_outputs_intact(failure.outdir, 5, failure_snapshot=False)


@pytest.mark.serial
def test_two_ranks_a_rank_killed_ends_the_job_with_128_plus_the_signal(tmp_path):
    failure = fail_on_two_ranks(tmp_path, *TINY, env={"MPISPH_INJECT_FAULT": "1:5:kill"})
    assert failure.code == 128 + signal.SIGKILL, failure.stderr
    assert failure.error == ""           # the rank says nothing; mpirun names it
    assert re.search(r"process rank 1 .* exited on signal 9 \(Killed\)", failure.stderr), \
        failure.stderr
    assert_outputs_intact(failure.outdir, 5, failure_snapshot=False)


@pytest.mark.serial
def test_two_ranks_an_unwritable_output_directory_exits_4_before_any_work(tmp_path):
    regular = tmp_path / "file"
    regular.write_text("not a directory\n")
    failure = fail_on_two_ranks(tmp_path, *TINY, outdir=regular / "out")
    assert failure.code == 4
    assert re.fullmatch(rf"mpisph: error: {re.escape(str(regular))}/out: cannot use as output "
                        r"directory: Not a directory", failure.error), failure.error
    assert regular.read_text() == "not a directory\n"


@pytest.mark.serial
def test_two_ranks_a_full_disk_at_a_snapshot_exits_4_and_keeps_the_earlier_outputs(tmp_path):
    # the snapshot of step 4 goes to a .tmp name that is /dev/full (ENOSPC on write):
    # found on rank 0 before the collective HDF5 open, which would crash at exit
    outdir = tmp_path / "out"
    (outdir / "snapshots").mkdir(parents=True)
    (outdir / "snapshots" / "step_0000004.h5.tmp").symlink_to("/dev/full")
    failure = fail_on_two_ranks(tmp_path, *TINY)
    assert failure.code == 4
    assert failure.error == (f"mpisph: error: {outdir}/snapshots/step_0000004.h5: cannot write "
                             "snapshot: No space left on device")
    assert_outputs_intact(str(outdir), 4, failure_snapshot=False)


def test_a_full_disk_at_the_diagnostics_ends_the_run_with_its_output_error(comm, mpi_tmp_path):
    """In-process on every rank count: diagnostics.csv's rows meet a full disk (rank 0's
    file swapped for /dev/full after step 2).  Every rank leaves the Simulation with the
    OutputError (exit 4), not with the OSError of closing the file whose buffer still held
    the failed row, on rank 0 alone (measured on a 2 MB tmpfs: an internal error, exit 1);
    the rows written before are kept."""
    import io as textio
    from conftest import PETSc
    from mpisph.errors import OutputError
    from mpisph.simulation import Simulation
    case = parse_case(VALID_TEXT, SOURCE, ["particles.spacing=0.1", "time.max_steps=6",
                                           "output.every=0"])
    path = os.path.join(mpi_tmp_path, "diagnostics.csv")
    with pytest.raises(OutputError) as info:
        with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True,
                        out=textio.StringIO()) as sim:
            writer = sim.diagnostics
            write_row = writer.write_row

            def write_then_fill(values):
                write_row(values)
                if values["step"] == 2:
                    fill_the_disk(writer)   # rank 0's file
            writer.write_row = write_then_fill
            sim.run()
    assert str(info.value) == f"{path}: cannot write diagnostics: No space left on device"
    assert info.value.exit_code == 4
    assert [line.split(",")[0] for line in open(path).read().splitlines()] == ["step", "1", "2"]


def test_the_default_dt_floor_is_a_millionth_of_the_first_step(comm, mpi_tmp_path):
    """In-process on every rank count: a particle flung to 1e7 collapses the CFL step below
    1e-6 of the first one; every rank raises the same line, naming that particle."""
    import io as textio
    from conftest import PETSc
    from mpisph.errors import SolverError
    from mpisph.simulation import Simulation
    case = parse_case(ADAPTIVE_TEXT, SOURCE, ["particles.spacing=0.1"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=textio.StringIO()) as sim:
        first = sim.next_dt(sim.max_speed())
        assert first == pytest.approx(0.25 * 0.1 / sim.max_speed())
        mine = np.flatnonzero(sim.particles["id"] == 37)
        sim.particles["v"][mine] = [1e7, 0.0]
        with pytest.raises(SolverError) as info:
            sim.next_dt(sim.max_speed())
    message = str(info.value)
    assert comm.allgather(message) == [message] * comm.size
    floor = f"{1e-6 * first:.4g}"
    assert re.fullmatch(rf"step 1 \(t = 0\): the time step 2\.5e-09 is below its floor {floor} "
                        rf"\(1e-06 x the first step {first:.4g}\), set by the CFL limit: particle "
                        r"id 37 at \(0\.3, 0\.7\) moves at 1e\+07", message), message


def test_growing_ksp_iterations_are_warned_once_on_rank_0(comm, mpi_tmp_path, capsys):
    import io as textio
    from conftest import PETSc
    from mpisph.simulation import Simulation
    case = parse_case(VALID_TEXT, SOURCE, ["particles.spacing=0.1"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=textio.StringIO()) as sim:
        sim.ksp_iterations = [5] * 20
        sim.step = 21
        capsys.readouterr()
        sim.warn_ksp_growth(10)              # at most 10 iterations: never a warning
        sim.ksp_iterations.append(10)
        assert capsys.readouterr().err == ""
        sim.warn_ksp_growth(40, reused=True)  # a reused set-up's count: not judged
        assert capsys.readouterr().err == ""
        sim.warn_ksp_growth(11)              # more than twice the first steps' median
        sim.warn_ksp_growth(40)
    err = capsys.readouterr().err
    expected = ("mpisph: warning: step 21: the pressure solve took 11 KSP iterations, against 5 "
                "in the first steps: the particle distribution or the time step may be degrading\n")
    assert err == (expected if comm.rank == 0 else "")


@pytest.mark.serial
def test_a_fixed_dt_below_the_floor_is_a_case_error():
    message = refusal(VALID_TEXT, ("time.dt_min=0.01",))
    assert message.endswith("'time.dt' = 0.0025 is below time.dt_min = 0.01"), message
    assert outcome(VALID_TEXT, ("time.dt_min=0.001",)) is None


@pytest.mark.serial
def test_an_unknown_fault_injection_mode_is_refused(tmp_path):
    result = run_mpisph(CASE, "-o", str(tmp_path / "out"), *TINY,
                        env={"MPISPH_INJECT_FAULT": "0:2:explode"})
    assert result.returncode == 2, result.stderr
    assert result.stderr.splitlines() == ["mpisph: error: MPISPH_INJECT_FAULT=0:2:explode: the "
                                          "mode must be 'raise', 'kill' or 'petsc'"]
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------
# The memory guard
# ---------------------------------------------------------------------------

MEASURED_BYTES_PER_PARTICLE = {1.0: 1713, 1.25: 2560, 1.5: 3496, 2.0: 5698}
"""ru_maxrss slope of Taylor-Green on 1 rank, N = 10 000 -> 40 000 (resources.py docstring)."""


@pytest.mark.parametrize("h_over_dx", sorted(MEASURED_BYTES_PER_PARTICLE))
def test_memory_model_reproduces_the_measurements(h_over_dx):
    case = load_case(CASE, [f"particles.h_over_dx={h_over_dx}", "particles.spacing=0.005"])
    estimate = resources.estimate_memory(case, 1, 0.5 * case.h)
    assert estimate.particles == 40000
    per_particle = estimate.bytes_per_rank / estimate.particles
    assert per_particle == pytest.approx(MEASURED_BYTES_PER_PARTICLE[h_over_dx], rel=0.07)


def test_memory_model_in_3d_and_without_a_pressure_solve():
    case = load_case(CASE_3D)
    estimate = resources.estimate_memory(case, 1, 0.5 * case.h)
    assert estimate.particles == 32 ** 3
    # measured 5 743 B per particle (resources.py): the guard errs on the safe side
    assert 1.0 <= estimate.bytes_per_rank / estimate.particles / 5743 <= 1.3
    assert estimate.pairs_per_particle == pytest.approx(180, rel=0.01)   # the case file's figure
    prescribed = load_case(CASE, ["flow.prescribed=true", 'flow.velocity=["1", "0"]'])
    assert resources.estimate_memory(prescribed, 1, 0.01).matrix_entries_per_row == 0


def test_memory_guard_refuses_on_every_rank_and_names_enough_ranks(monkeypatch, comm):
    monkeypatch.setenv(resources.MEMORY_LIMIT_VARIABLE, "0.01")      # 10.2 MiB per rank
    case = load_case(CASE, ["particles.spacing=0.005"])
    with pytest.raises(CaseError) as info:
        resources.check_memory(comm, case, 0.5 * case.h)
    message = str(info.value)
    assert message.splitlines() == [message]
    assert comm.allgather(message) == [message] * comm.size      # collective: the same line
    match = re.fullmatch(r".*taylor_green\.toml: case needs about ([\d.]+) MiB per rank \(4e\+04 "
                         r"particles on \d+ rank\(s\), 38 neighbours each\) but 10\.2 MiB are "
                         r"available: use at least (\d+) ranks .*", message)
    assert match, message
    ranks, available = int(match.group(2)), 0.01 * resources.GIB
    assert resources.estimate_memory(case, ranks, 0.5 * case.h).bytes_per_rank <= available
    assert resources.estimate_memory(case, ranks - 1, 0.5 * case.h).bytes_per_rank > available


def test_memory_guard_passes_a_case_that_fits_and_rejects_a_bad_limit(monkeypatch, comm):
    case = load_case(CASE)
    monkeypatch.setenv(resources.MEMORY_LIMIT_VARIABLE, "1")
    assert resources.check_memory(comm, case, 0.5 * case.h).bytes_per_rank < 2 ** 30
    monkeypatch.setenv(resources.MEMORY_LIMIT_VARIABLE, "lots")
    with pytest.raises(CaseError, match="MPISPH_MEMORY_LIMIT_GB must be a number of GiB >= 0, "
                                        "got 'lots'"):
        resources.check_memory(comm, case, 0.5 * case.h)
    monkeypatch.delenv(resources.MEMORY_LIMIT_VARIABLE)
    measured = resources.available_memory_per_rank(comm)
    assert measured is None or 0 < measured <= resources.node_available_memory()


@pytest.mark.serial
def test_case_too_large_for_memory_is_refused_before_allocating(tmp_path):
    out = tmp_path / "out"
    started = time.monotonic()
    result = run_mpisph(CASE, "-o", str(out), "--set", "particles.spacing=0.001", timeout=60,
                        env={resources.MEMORY_LIMIT_VARIABLE: "1"})
    assert time.monotonic() - started < CLI_SECONDS      # 1e6 particles are never made
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and re.match(
        r"mpisph: error: \S+taylor_green\.toml: case needs about 1\.7 GiB per rank .* but "
        r"1\.0 GiB are available: use at least 2 ranks", lines[0]), result.stderr
    assert not out.exists()
