"""The safe expression compiler: values, whitelist, limits, one-line errors."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpisph.errors import CaseError
from mpisph.expressions import MAX_DEPTH, MAX_LENGTH, compile_expression

X = np.linspace(0.0, 1.0, 7)
Y = np.linspace(-1.0, 2.0, 7)


def rejection(text: str, **kwargs) -> str:
    """The one-line message of compiling ``text``, which must fail."""
    with pytest.raises(CaseError) as info:
        compile_expression(text, where="initial.velocity[0]", **kwargs)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("initial.velocity[0]: ")
    return message


# -- values ------------------------------------------------------------------

def test_taylor_green_velocity_matches_numpy():
    expression = compile_expression("-cos(2*pi*x)*sin(2*pi*y)")
    expected = -np.cos(2 * np.pi * X) * np.sin(2 * np.pi * Y)
    np.testing.assert_allclose(expression(X, Y), expected, rtol=0, atol=1e-15)


def test_power_binds_tighter_than_unary_minus_and_right_to_left():
    assert compile_expression("-x**2")(3.0) == -9.0
    assert compile_expression("2**3**2")(0.0) == 512.0
    assert compile_expression("(2**3)**2")(0.0) == 64.0


def test_operators_follow_python_semantics_elementwise():
    expression = compile_expression("x % 0.25 + x // 0.25 - y / 2")
    expected = X % 0.25 + X // 0.25 - Y / 2
    np.testing.assert_allclose(expression(X, Y), expected, rtol=1e-15)


def test_if_else_is_elementwise():
    expression = compile_expression("1 if x < 0.5 else -2*y")
    np.testing.assert_array_equal(expression(X, Y), np.where(X < 0.5, 1.0, -2 * Y))


def test_where_and_comparisons_as_numbers():
    assert compile_expression("where(x >= 1, 3, 4)")(np.array([0.0, 1.0])).tolist() == [4.0, 3.0]
    # comparisons give 1.0/0.0, so they combine arithmetically
    counted = compile_expression("(x < 0.5) * 10 - (x != 0)")(np.array([0.0, 0.25, 0.75]))
    assert counted.tolist() == [10.0, 9.0, -1.0]


def test_two_argument_functions():
    expression = compile_expression(
        "hypot(x, y) + maximum(x, y) - arctan2(y, x) + heaviside(x - 0.5, 0.5)")
    expected = np.hypot(X, Y) + np.maximum(X, Y) - np.arctan2(Y, X) + np.heaviside(X - 0.5, 0.5)
    np.testing.assert_allclose(expression(X, Y), expected, rtol=1e-14)


def test_the_error_function_elementwise():
    """erf and erfc (math's, elementwise: numpy has none), e.g. Stokes' first problem
    U erfc(y / (2 sqrt(nu t))); erfc(inf) = 0 where t = 0 would divide."""
    expression = compile_expression("erf(x) + 2 * erfc(y / (2 * sqrt(t)))")
    x, y = np.array([-1.0, 0.0, 0.5]), np.array([0.1, 0.2, 0.3])
    expected = [math.erf(a) + 2 * math.erfc(b / (2 * math.sqrt(0.04))) for a, b in zip(x, y)]
    np.testing.assert_allclose(expression(x, y, np.zeros(3), 0.04), expected, rtol=1e-14)
    assert compile_expression("erfc(x)")(np.array(np.inf)).item() == 0.0
    assert compile_expression("erf(x)")(0.5) == pytest.approx(math.erf(0.5), rel=1e-15)


def test_parameters_and_time():
    expression = compile_expression("U*exp(-8*pi**2*nu*t)*sin(2*pi*x)",
                                    parameters={"U": 2.0, "nu": 0.01})
    expected = 2.0 * np.exp(-8 * np.pi**2 * 0.01 * 0.3) * np.sin(2 * np.pi * X)
    np.testing.assert_allclose(expression(X, Y, t=0.3), expected, rtol=1e-14)


def test_constant_broadcasts_to_shape_of_x_as_float64():
    expression = compile_expression("2*e")
    points = np.zeros((4, 3))
    value = expression(points, points)
    assert value.shape == (4, 3)
    assert value.dtype == np.float64
    assert np.all(value == 2 * np.e)
    assert expression.is_constant
    assert not compile_expression("0*x").is_constant
    assert compile_expression("U", parameters={"U": 1.0}).is_constant


def test_result_is_a_fresh_writable_array():
    value = compile_expression("1")(np.zeros(3))
    value[0] = 5.0  # broadcast views are read-only; the result must not be
    assert value.tolist() == [5.0, 1.0, 1.0]


def test_text_is_kept_and_expression_pickles():
    expression = compile_expression("U*x", parameters={"U": 3.0}, where="w")
    assert expression.text == "U*x"
    copy = pickle.loads(pickle.dumps(expression))
    assert copy(2.0) == 6.0 and copy.where == "w"


def test_multiline_text_is_accepted():
    assert compile_expression("x +\n 1")(1.0) == 2.0


def test_division_by_zero_and_overflow_give_inf_not_exceptions():
    assert np.isinf(compile_expression("1/0")(0.0))
    assert np.isinf(compile_expression("10**10**10")(0.0))
    assert np.isnan(compile_expression("x % 0")(1.0))


def test_evaluate_finite_names_first_bad_point():
    expression = compile_expression("1/(x - 0.5)", variables=("x", "y"), where="initial.pressure")
    with pytest.raises(CaseError) as info:
        expression.evaluate_finite(np.array([0.0, 0.5, 0.5]), np.array([1.0, 2.0, 3.0]))
    assert str(info.value) == "initial.pressure: evaluates to NaN/inf at (x, y) = (0.5, 2)"
    finite = expression.evaluate_finite(np.array([0.0, 1.0]), np.zeros(2))
    np.testing.assert_allclose(finite, [-2.0, 2.0])


def test_evaluate_finite_includes_z_and_t_when_they_are_variables():
    expression = compile_expression("log(z - t)", variables=("x", "y", "z", "t"), where="a")
    with pytest.raises(CaseError, match=r"at \(x, y, z\) = \(1, 2, 0\.25\), t = 0\.25$"):
        expression.evaluate_finite(np.array([0.0, 1.0]), np.array([0.0, 2.0]),
                                   np.array([1.0, 0.25]), t=0.25)


# -- the whitelist ---------------------------------------------------------------

@pytest.mark.parametrize("text, fragment", [
    ("__import__('os')", "function '__import__' is not allowed"),
    ("x.real", "attribute access is not allowed"),
    ("().__class__", "attribute access is not allowed"),
    ("sin.__call__(x)", "attribute access is not allowed"),
    ("lambda: 1", "lambda functions are not allowed"),
    ("[x]", "lists are not allowed"),
    ("(x, y)", "tuples are not allowed"),
    ("{x: 1}", "dictionaries are not allowed"),
    ("[i for i in x]", "comprehensions are not allowed"),
    ("sum(i for i in x)", "function 'sum' is not allowed"),
    ("x[0]", "subscripts are not allowed"),
    ('"s"', "string literals are not allowed"),
    ("b'1'", "bytes literals are not allowed"),
    ("f'{x}'", "f-strings are not allowed"),
    ("1j", "complex numbers are not allowed"),
    ("True", "the literal True is not allowed"),
    ("None", "the literal None is not allowed"),
    ("open('f')", "function 'open' is not allowed"),
    ("eval('1')", "function 'eval' is not allowed"),
    ("sin(x=1)", "keyword arguments are not allowed"),
    ("sin(*x)", "starred arguments are not allowed"),
    ("(y:=1)", "assignment expressions (:=) are not allowed"),
    ("x and y", "'and'/'or' are not allowed"),
    ("not x", "'not' is not allowed"),
    ("x & 1", "bitwise operators are not allowed"),
    ("x @ y", "the '@' operator is not allowed"),
    ("x is y", "'is' comparisons are not allowed"),
    ("0 < x < 1", "chained comparisons are not allowed"),
    ("sin(x, y)", "function 'sin' takes 1 argument, got 2"),
    ("where(x)", "function 'where' takes 3 arguments, got 1"),
    ("sin", "function 'sin' must be called"),
    ("foo + 1", "name 'foo' is not allowed (allowed: x, y, t, pi, e, U, nu)"),
    ("z", "name 'z' is not allowed"),
    ("x +", "invalid expression 'x +'"),
    ("", "expression is empty"),
])
def test_unsafe_or_unknown_constructs_are_rejected(text, fragment):
    message = rejection(text, variables=("x", "y", "t"), parameters={"U": 1.0, "nu": 0.01})
    assert fragment in message


def test_too_long_text_is_rejected_before_parsing():
    text = "+".join(["x"] * 1500)  # 2999 characters
    assert len(text) > MAX_LENGTH
    assert "too long (2999 characters, limit 2000)" in rejection(text)
    assert compile_expression("+".join(["x"] * 20))(1.0) == 20.0


@pytest.mark.parametrize("text", [
    "(" * 200 + "x" + ")" * 200,
    "(" * 41 + "x" + ")" * 41,
    "-" * 500 + "x",
    "-" * 1999 + "x",
    "sin(" * 60 + "x" + ")" * 60,
    "x" + "**x" * 60,
])
def test_deep_nesting_is_rejected(text):
    assert len(text) <= MAX_LENGTH
    assert "too deeply nested" in rejection(text)


def test_moderate_nesting_is_accepted():
    assert compile_expression("(" * (MAX_DEPTH // 2) + "x" + ")" * (MAX_DEPTH // 2))(2.0) == 2.0
    assert compile_expression("-" * 10 + "x")(2.0) == 2.0


def test_parameters_may_not_shadow_reserved_names():
    for name in ("x", "pi", "sin", "t"):
        with pytest.raises(CaseError, match="parameter name"):
            compile_expression("1", parameters={name: 1.0})


def test_message_without_where_has_no_prefix():
    with pytest.raises(CaseError) as info:
        compile_expression("x.y")
    assert str(info.value) == "attribute access is not allowed"


# -- property: nothing but CaseError escapes ----------------------------------------

TOKENS = ["x", "y", "t", "pi", "e", "U", "1", "2.5", "0", "1e308", "+", "-", "*", "/", "**",
          "%", "//", "(", ")", "<", "==", ",", " if ", " else ", "sin(", "where(", "maximum(",
          "sqrt(", "log(", "heaviside(", "foo", ".", "[", "]", "'", ":", "=", " and ", "lambda",
          " "]


ATOMS = st.sampled_from(["x", "y", "t", "pi", "e", "U", "0", "1", "2.5", "1e308", "-3"])


def _grow(inner):
    """Well-formed expressions one level up, so many examples get evaluated."""
    return st.one_of(
        st.tuples(inner, st.sampled_from(["+", "-", "*", "/", "**", "%", "//", "<", "!="]), inner)
        .map(lambda p: f"({p[0]} {p[1]} {p[2]})"),
        st.tuples(st.sampled_from(["sin", "sqrt", "log", "exp", "floor", "abs"]), inner)
        .map(lambda p: f"{p[0]}({p[1]})"),
        st.tuples(st.sampled_from(["maximum", "arctan2", "heaviside", "hypot"]), inner, inner)
        .map(lambda p: f"{p[0]}({p[1]}, {p[2]})"),
        st.tuples(inner, inner, inner).map(lambda p: f"({p[0]} if {p[1]} else {p[2]})"),
        inner.map(lambda a: f"-{a}"),
    )


WELL_FORMED = st.recursive(ATOMS, _grow, max_leaves=12)


@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.one_of(
    WELL_FORMED,
    st.lists(st.sampled_from(TOKENS), max_size=25).map("".join),
    st.text(alphabet="xyt0123456789.+-*/%()<>=!, eipsn_[]'\"", max_size=40),
))
def test_random_text_compiles_or_raises_case_error(text):
    try:
        expression = compile_expression(text, variables=("x", "y", "t"), parameters={"U": 1.5})
    except CaseError as error:
        assert "\n" not in str(error)
        return
    value = expression(X, Y, t=0.5)  # evaluation never raises either
    assert value.shape == X.shape and value.dtype == np.float64
