"""Safe arithmetic expressions for case files (initial and analytic fields).

A case file may give a field as text such as ``"-cos(2*pi*x)*sin(2*pi*y)"``.
The text is parsed with :func:`ast.parse` and every node is checked against a
whitelist *before* anything is evaluated: numbers, the coordinate/time
variables, ``pi``, ``e``, the case's parameters, arithmetic, comparisons,
``a if cond else b`` and calls to a fixed set of numpy functions.  Nothing else
(attribute access, subscripts, strings, lambdas, keyword arguments, ...) gets
through, and the checked tree is evaluated with empty builtins.

Every rejection is a :class:`~mpisph.errors.CaseError` with a one-line message
``"{where}: {problem}"``.
"""
from __future__ import annotations

import ast
import math
import warnings
from typing import Iterable, Mapping

import numpy as np

from mpisph.errors import CaseError

MAX_LENGTH = 2000
"""Longest expression text accepted, in characters."""

MAX_DEPTH = 40
"""Deepest syntax tree (and bracket nesting) accepted."""

COORDINATES = ("x", "y", "z")
"""Spatial variable names, axis order."""

CONSTANTS: dict[str, float] = {"pi": math.pi, "e": math.e}
"""Named constants usable in every expression."""

# the error function, for boundary layers (Stokes' first problem); numpy has none
_erf = np.vectorize(math.erf, otypes=[float])
_erfc = np.vectorize(math.erfc, otypes=[float])

# name -> (numpy function, number of positional arguments)
FUNCTIONS: dict[str, tuple[np.ufunc | object, int]] = {
    "sin": (np.sin, 1), "cos": (np.cos, 1), "tan": (np.tan, 1),
    "arcsin": (np.arcsin, 1), "arccos": (np.arccos, 1), "arctan": (np.arctan, 1),
    "arctan2": (np.arctan2, 2),
    "sinh": (np.sinh, 1), "cosh": (np.cosh, 1), "tanh": (np.tanh, 1),
    "exp": (np.exp, 1), "log": (np.log, 1), "log10": (np.log10, 1),
    "sqrt": (np.sqrt, 1), "abs": (np.abs, 1), "erf": (_erf, 1), "erfc": (_erfc, 1),
    "floor": (np.floor, 1), "ceil": (np.ceil, 1), "sign": (np.sign, 1),
    "minimum": (np.minimum, 2), "maximum": (np.maximum, 2),
    "hypot": (np.hypot, 2), "heaviside": (np.heaviside, 2),
    "where": (np.where, 3),
}
"""Whitelisted numpy functions (and math.erf, erfc elementwise), called by bare name,
with their arity."""

RESERVED_NAMES = frozenset(COORDINATES) | {"t"} | frozenset(CONSTANTS) | frozenset(FUNCTIONS)
"""Names a case parameter may not take."""

_BINARY_OPERATORS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.Mod, ast.FloorDiv)
_UNARY_OPERATORS = (ast.UAdd, ast.USub)
_COMPARISON_OPERATORS = (ast.Lt, ast.LtE, ast.Gt, ast.GtE, ast.Eq, ast.NotEq)

# What to say about the constructs users most often try; anything else is
# reported by its AST class name.
_CONSTRUCT_PROBLEMS: dict[type, str] = {
    ast.Attribute: "attribute access is not allowed",
    ast.Subscript: "subscripts are not allowed",
    ast.Slice: "slices are not allowed",
    ast.Lambda: "lambda functions are not allowed",
    ast.List: "lists are not allowed",
    ast.Tuple: "tuples are not allowed",
    ast.Set: "sets are not allowed",
    ast.Dict: "dictionaries are not allowed",
    ast.ListComp: "comprehensions are not allowed",
    ast.SetComp: "comprehensions are not allowed",
    ast.DictComp: "comprehensions are not allowed",
    ast.GeneratorExp: "generator expressions are not allowed",
    ast.Starred: "starred arguments are not allowed",
    ast.JoinedStr: "f-strings are not allowed",
    ast.FormattedValue: "f-strings are not allowed",
    ast.NamedExpr: "assignment expressions (:=) are not allowed",
    ast.BoolOp: "'and'/'or' are not allowed (use where(), minimum() or maximum())",
    ast.Await: "await is not allowed",
    ast.Yield: "yield is not allowed",
    ast.YieldFrom: "yield is not allowed",
    ast.BitAnd: "bitwise operators are not allowed",
    ast.BitOr: "bitwise operators are not allowed",
    ast.BitXor: "bitwise operators are not allowed",
    ast.LShift: "bitwise operators are not allowed",
    ast.RShift: "bitwise operators are not allowed",
    ast.Invert: "bitwise operators are not allowed",
    ast.MatMult: "the '@' operator is not allowed",
    ast.Not: "'not' is not allowed (use a comparison)",
    ast.Is: "'is' comparisons are not allowed",
    ast.IsNot: "'is' comparisons are not allowed",
    ast.In: "'in' comparisons are not allowed",
    ast.NotIn: "'in' comparisons are not allowed",
}


def _fail(where: str, problem: str) -> CaseError:
    """A CaseError with the one-line message ``"{where}: {problem}"``."""
    message = f"{where}: {problem}" if where else problem
    return CaseError(" ".join(message.splitlines()))


def _excerpt(text: str, limit: int = 60) -> str:
    """``text`` quoted on one line, shortened to about ``limit`` characters."""
    text = text.strip()
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)


def _bracket_depth(text: str) -> int:
    """Deepest nesting of (), [] and {} in ``text`` (strings are not special-cased)."""
    depth = deepest = 0
    for char in text:
        if char in "([{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in ")]}":
            depth -= 1
    return deepest


def _tree_depth(tree: ast.AST) -> int:
    """Depth of an AST, measured without recursion."""
    deepest = 0
    stack = [(tree, 1)]
    while stack:
        node, depth = stack.pop()
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in ast.iter_child_nodes(node))
    return deepest


class _Checker(ast.NodeTransformer):
    """Rejects every node outside the whitelist and rewrites the rest for numpy.

    Rewrites: numbers become float64 (so ``1/0`` is ``inf`` and ``10**10**10``
    overflows instead of running for ever), comparisons become 0.0/1.0 arrays
    (so they can be added and multiplied), and ``a if c else b`` becomes
    ``where(c, a, b)`` (elementwise, for arrays).
    """

    def __init__(self, where: str, allowed_names: Iterable[str]):
        self.where = where
        self.allowed_names = tuple(allowed_names)
        self.used_names: set[str] = set()
        self.literals: dict[str, np.float64] = {}

    def reject(self, problem: str) -> CaseError:
        return _fail(self.where, problem)

    def generic_visit(self, node: ast.AST) -> ast.AST:
        problem = _CONSTRUCT_PROBLEMS.get(type(node), f"{type(node).__name__} is not allowed")
        raise self.reject(problem)

    def visit_Expression(self, node: ast.Expression) -> ast.AST:
        node.body = self.visit(node.body)
        return node

    def visit_Constant(self, node: ast.Constant) -> ast.AST:
        value = node.value
        if isinstance(value, bool) or value is None or value is Ellipsis:
            raise self.reject(f"the literal {value!r} is not allowed (numbers only)")
        if isinstance(value, str):
            raise self.reject("string literals are not allowed")
        if isinstance(value, bytes):
            raise self.reject("bytes literals are not allowed")
        if isinstance(value, complex):
            raise self.reject("complex numbers are not allowed")
        if not isinstance(value, (int, float)):
            raise self.reject(f"the literal {value!r} is not allowed (numbers only)")
        try:
            number = float(value)
        except OverflowError:
            raise self.reject("a number literal is too large") from None
        return ast.copy_location(self._float_literal(number), node)

    def _float_literal(self, number: float) -> ast.AST:
        # Python floats raise on 1.0/0.0 and 10.0**400; np.float64 gives inf.
        # compile() accepts no np.float64 constants, so each literal becomes a
        # name no user can write ('#3') bound to its float64 value.
        name = f"#{len(self.literals)}"
        self.literals[name] = np.float64(number)
        return ast.Name(id=name, ctx=ast.Load())

    def visit_Name(self, node: ast.Name) -> ast.AST:
        if node.id in FUNCTIONS:
            raise self.reject(f"function '{node.id}' must be called, e.g. {node.id}(x)")
        if node.id not in self.allowed_names:
            allowed = ", ".join(self.allowed_names)
            raise self.reject(f"name '{node.id}' is not allowed (allowed: {allowed})")
        if not isinstance(node.ctx, ast.Load):
            raise self.reject("assignment is not allowed")
        self.used_names.add(node.id)
        return node

    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        if not isinstance(node.op, _BINARY_OPERATORS):
            self.generic_visit(node.op)
        node.left = self.visit(node.left)
        node.right = self.visit(node.right)
        return node

    def visit_UnaryOp(self, node: ast.UnaryOp) -> ast.AST:
        if not isinstance(node.op, _UNARY_OPERATORS):
            self.generic_visit(node.op)
        node.operand = self.visit(node.operand)
        return node

    def visit_Compare(self, node: ast.Compare) -> ast.AST:
        for operator in node.ops:
            if not isinstance(operator, _COMPARISON_OPERATORS):
                self.generic_visit(operator)
        if len(node.ops) > 1:
            # Python evaluates a < b < c with 'and', which fails on arrays.
            raise self.reject("chained comparisons are not allowed (use where())")
        node.left = self.visit(node.left)
        node.comparators = [self.visit(c) for c in node.comparators]
        as_number = self._call("where", [node, self._float_literal(1.0), self._float_literal(0.0)])
        return ast.copy_location(as_number, node)

    def visit_IfExp(self, node: ast.IfExp) -> ast.AST:
        condition = self.visit(node.test)
        if_true = self.visit(node.body)
        if_false = self.visit(node.orelse)
        return ast.copy_location(self._call("where", [condition, if_true, if_false]), node)

    @staticmethod
    def _call(function: str, args: list[ast.AST]) -> ast.Call:
        return ast.Call(func=ast.Name(id=function, ctx=ast.Load()), args=args, keywords=[])

    def visit_Call(self, node: ast.Call) -> ast.AST:
        if not isinstance(node.func, ast.Name):
            if isinstance(node.func, ast.Attribute):
                raise self.reject("attribute access is not allowed")
            raise self.reject("only whitelisted functions may be called, by bare name")
        name = node.func.id
        if name not in FUNCTIONS:
            allowed = ", ".join(FUNCTIONS)
            raise self.reject(f"function '{name}' is not allowed (allowed: {allowed})")
        if node.keywords:
            raise self.reject(f"keyword arguments are not allowed (in a call to '{name}')")
        if any(isinstance(arg, ast.Starred) for arg in node.args):
            raise self.reject("starred arguments are not allowed")
        arity = FUNCTIONS[name][1]
        if len(node.args) != arity:
            plural = "" if arity == 1 else "s"
            raise self.reject(
                f"function '{name}' takes {arity} argument{plural}, got {len(node.args)}")
        node.args = [self.visit(arg) for arg in node.args]
        return node


class Expression:
    """A checked, compiled expression of some of ``x``, ``y``, ``z``, ``t``.

    Call it with arrays: ``expr(x, y, z=0, t=0)`` returns a float64 array of the
    broadcast shape of the arguments (the shape of ``x`` in the usual case).
    """

    def __init__(self, text: str, tree: ast.Expression, variables: tuple[str, ...],
                 parameters: Mapping[str, float], where: str, used_names: set[str],
                 literals: Mapping[str, np.float64]):
        self.text = text
        self.variables = variables
        self.parameters = dict(parameters)
        self.where = where
        self.used_names = frozenset(used_names)
        self._code = compile(tree, filename=f"<{where or 'expression'}>", mode="eval")
        namespace: dict[str, object] = {name: function for name, (function, _) in FUNCTIONS.items()}
        namespace.update({name: np.float64(value) for name, value in CONSTANTS.items()})
        namespace.update({name: np.float64(value) for name, value in self.parameters.items()})
        namespace.update(literals)
        namespace["__builtins__"] = {}
        self._namespace = namespace

    @property
    def is_constant(self) -> bool:
        """True if the expression uses none of its variables."""
        return not (self.used_names & set(self.variables))

    def __call__(self, x=0.0, y=0.0, z=0.0, t=0.0) -> np.ndarray:
        """Values at points ``(x, y, z)`` and time ``t`` (arrays broadcast together)."""
        values = {"x": x, "y": y, "z": z, "t": t}
        arrays = {name: np.asarray(value, dtype=np.float64) for name, value in values.items()}
        shape = np.broadcast_shapes(*(a.shape for a in arrays.values()))
        namespace = dict(self._namespace)
        namespace.update({name: arrays[name] for name in self.variables})
        try:
            with np.errstate(all="ignore"):
                result = eval(self._code, namespace)  # noqa: S307 - tree whitelisted above
        except (ArithmeticError, ValueError, TypeError) as exc:
            raise _fail(self.where, f"cannot evaluate {_excerpt(self.text)}: {exc}") from None
        result = np.asarray(result, dtype=np.float64)
        return np.array(np.broadcast_to(result, shape), dtype=np.float64)

    def evaluate_finite(self, x=0.0, y=0.0, z=0.0, t=0.0) -> np.ndarray:
        """Like calling the expression, but a NaN or inf value raises CaseError.

        The message names the first offending point (in C order), e.g.
        ``"initial.pressure: evaluates to NaN/inf at (x, y) = (0, 0.5)"``.
        """
        result = self(x, y, z, t)
        bad = ~np.isfinite(result)
        if not bad.any():
            return result
        index = np.unravel_index(int(np.argmax(bad)), result.shape)
        arguments = {"x": x, "y": y, "z": z, "t": t}

        def value_at(name: str) -> str:
            value = np.broadcast_to(np.asarray(arguments[name], dtype=np.float64), result.shape)
            return f"{float(value[index]):.6g}"

        axes = [a for a in COORDINATES if a in self.variables]
        places = []
        if axes:
            places.append(f"({', '.join(axes)}) = ({', '.join(value_at(a) for a in axes)})")
        if "t" in self.variables:
            places.append(f"t = {value_at('t')}")
        location = f" at {', '.join(places)}" if places else ""
        raise _fail(self.where, f"evaluates to NaN/inf{location}")

    def __repr__(self) -> str:
        return f"Expression({self.text!r})"

    def __reduce__(self):
        # Code objects do not pickle (MPI broadcast); recompile from the text.
        return (_recompile, (self.text, self.variables, self.parameters, self.where))


def _recompile(text: str, variables: tuple[str, ...], parameters: dict[str, float],
               where: str) -> Expression:
    return compile_expression(text, variables=variables, parameters=parameters, where=where)


def compile_expression(text: str, *, variables: Iterable[str] = ("x", "y", "z", "t"),
                       parameters: Mapping[str, float] | None = None,
                       where: str = "") -> Expression:
    """Check ``text`` against the whitelist and compile it.

    ``variables`` are the names bound at call time (a subset of x, y, z, t);
    ``parameters`` are named constants of the case; ``where`` prefixes every
    error message (e.g. ``"case.toml: initial.velocity[0]"``).

    Raises CaseError with a one-line message for any rejected construct, name,
    syntax error, over-long text or over-deep nesting.
    """
    variables = tuple(variables)
    parameters = dict(parameters or {})
    unknown_variables = set(variables) - set(COORDINATES) - {"t"}
    if unknown_variables:
        raise ValueError(f"variables must be among x, y, z, t, got {sorted(unknown_variables)}")
    for name in parameters:
        if name in RESERVED_NAMES or not name.isidentifier():
            raise _fail(where, f"parameter name {name!r} is not allowed")
    if not isinstance(text, str):
        raise _fail(where, f"expression must be a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise _fail(where, f"expression is too long ({len(text)} characters, limit {MAX_LENGTH})")
    if not text.strip():
        raise _fail(where, "expression is empty")
    if _bracket_depth(text) > MAX_DEPTH:
        raise _fail(where, f"expression is too deeply nested (limit {MAX_DEPTH})")
    # Newlines (TOML multi-line strings) are plain spaces here: nothing in the
    # whitelist is whitespace-sensitive.
    source = " ".join(text.split())
    try:
        with warnings.catch_warnings():  # e.g. SyntaxWarning for '1if x else 2'
            warnings.simplefilter("ignore")
            tree = ast.parse(source, mode="eval")
    except SyntaxError as exc:
        column = f" at column {exc.offset}" if exc.offset else ""
        raise _fail(where, f"invalid expression {_excerpt(text)}: {exc.msg}{column}") from None
    except (RecursionError, MemoryError):
        raise _fail(where, f"expression is too deeply nested (limit {MAX_DEPTH})") from None
    except ValueError as exc:  # e.g. null bytes
        raise _fail(where, f"invalid expression: {exc}") from None
    if _tree_depth(tree) > MAX_DEPTH:
        raise _fail(where, f"expression is too deeply nested (limit {MAX_DEPTH})")
    allowed_names = (*variables, *CONSTANTS, *parameters)
    checker = _Checker(where, allowed_names)
    checked = ast.fix_missing_locations(checker.visit(tree))
    return Expression(text, checked, variables, parameters, where, checker.used_names,
                      checker.literals)
