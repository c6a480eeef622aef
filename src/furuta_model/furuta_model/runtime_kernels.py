"""Free-run terms registered with an expression, compiled into the augmented kernels.

An effect registered with ``FreeRun(..., kernel="<expression>")`` (:mod:`furuta_model.registry`) brings
its term as a small expression in its parameter and the state, so no kernel file is edited for it:

* ``subsystem="pendulum"``: an acceleration (rad/s^2) added to beta_ddot;
* ``subsystem="servo"``: a voltage (V) added to the servo's effective input (after the input chain).

The expression may use its own parameter, ``theta`` and ``omega`` (of the previous sample, as the
arm friction's linearisation takes omega), ``beta`` (physical) and ``beta_dot`` (of the current
sample), ``u`` (the effective input of the current sample), numbers, ``+ - * / **``, and the
functions of :data:`FUNCTIONS` (``sg(x, eps) = x / sqrt(x^2 + eps^2)``, the kernels' smoothed sign).
Its value at the parameter's neutral value must be 0 (checked at registration), so the neutral vector
is the paper's model.

The augmented kernels of :mod:`furuta_model._kernels_ext` hold the hook, a block between two marker
lines with no registered term (``N_RUNTIME = 0``: the loops compile the hook away). :func:`kernels`
generates that block for the registered terms (each term's parameter at ``p[N_FULL + i]``, in
registration order: :func:`furuta_model.registry.runtime_terms`), writes ``_kernels_ext``'s source with
the generated block into the kernel cache (``$NUMBA_CACHE_DIR/furuta_terms``, else the user's cache
directory) under a name hashed from that source, and imports it; numba caches its compiled functions
like the package's own, so a second process with the same registrations compiles nothing. The loops,
the stepper and every other function are ``_kernels_ext``'s own source, compiled once more: the step
equations stay written once. An :class:`~furuta_model.effects.EffectStructure` keeps the registrations
it runs, so a spawned worker of a process pool (``identify`` with ``workers``) compiles the same
kernels without the registration; a ``result.json`` naming a runtime registration loads only in a
process that made it (the built-in registrations are everyone's).
"""
from __future__ import annotations

import ast
import hashlib
import importlib.util
import math
import os
import sys
from pathlib import Path
from types import ModuleType
from typing import Any, Mapping, Sequence

import numba

from . import _kernels_ext as _kx
from .errors import InvalidInputError

__all__ = ["FUNCTIONS", "STATE_NAMES", "PHYSICAL_STATE_NAMES", "check_term", "evaluate_term", "kernels",
           "physical_kernels"]

#: State names a term may use (see the module docstring for the samples they belong to).
STATE_NAMES: tuple[str, ...] = ("theta", "omega", "beta", "beta_dot", "u")
#: State names a physical term may use, by where it acts: the state of the current sample, and for an
#: arm term the (delayed) input voltage it is driven by (the pendulum's shooting has no input).
PHYSICAL_STATE_NAMES: dict[str, tuple[str, ...]] = {"servo": ("theta", "omega", "beta", "beta_dot", "u"),
                                                    "pendulum": ("theta", "omega", "beta", "beta_dot")}
#: Functions a term may call -> their compiled spelling.
FUNCTIONS: dict[str, str] = {"sin": "math.sin", "cos": "math.cos", "tan": "math.tan", "tanh": "math.tanh",
                             "exp": "math.exp", "log": "math.log", "sqrt": "math.sqrt", "abs": "abs",
                             "sg": "_sg"}
_BINOPS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow)
_BEGIN = "# -- the terms registered with an expression"
_END = "# -- end of the registered terms"
_LOADED: dict[str, ModuleType] = {}  # by source hash
_BY_TERMS: dict[tuple[Any, ...], ModuleType] = {}  # by the registrations (frozen, hashable)


def _sg(x: float, eps: float) -> float:
    return x / math.sqrt(x * x + eps * eps)


def check_term(expr: str, param: str, state: Sequence[str] = STATE_NAMES) -> ast.Expression:
    """Parse a term's expression; refuse anything but the small language of the module docstring
    (``state``: the state names it may use, :data:`STATE_NAMES` for a free-run term).

    Raises
    ------
    InvalidInputError
        Not an expression, a name or construct not allowed, or the parameter not used.
    """
    if not isinstance(expr, str) or not expr.strip():
        raise InvalidInputError(f"the kernel term of {param!r} must be a non-empty expression string")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except SyntaxError as e:
        raise InvalidInputError(f"the kernel term {expr!r} of {param!r} is not an expression: {e.msg}") from None
    names = set(state) | {param}
    used = False
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            if node.id in FUNCTIONS and not isinstance(node.ctx, ast.Load):
                raise InvalidInputError(f"kernel term {expr!r}: {node.id!r} cannot be assigned")
            used |= node.id == param
            continue
        if isinstance(node, ast.Call):
            if not (isinstance(node.func, ast.Name) and node.func.id in FUNCTIONS) or node.keywords:
                raise InvalidInputError(f"kernel term {expr!r}: only the functions {sorted(FUNCTIONS)} may be "
                                        f"called (positional arguments)")
            want = 2 if node.func.id == "sg" else 1
            if len(node.args) != want:
                raise InvalidInputError(f"kernel term {expr!r}: {node.func.id}() takes {want} argument(s)")
            continue
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise InvalidInputError(f"kernel term {expr!r}: only numbers may be constants, got {node.value!r}")
            continue
        if isinstance(node, ast.BinOp) and not isinstance(node.op, _BINOPS):
            raise InvalidInputError(f"kernel term {expr!r}: operator {type(node.op).__name__} not allowed "
                                    f"(+ - * / ** only)")
        if isinstance(node, ast.UnaryOp) and not isinstance(node.op, (ast.USub, ast.UAdd)):
            raise InvalidInputError(f"kernel term {expr!r}: operator {type(node.op).__name__} not allowed")
        if not isinstance(node, (ast.Expression, ast.BinOp, ast.UnaryOp, ast.Load) + _BINOPS + (ast.USub, ast.UAdd)):
            raise InvalidInputError(f"kernel term {expr!r}: {type(node).__name__} not allowed (numbers, names, "
                                    f"+ - * / ** and {sorted(FUNCTIONS)} only)")
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and node.id not in names and not _is_callee(tree, node):
            raise InvalidInputError(f"kernel term {expr!r}: unknown name {node.id!r} (its parameter {param!r} and "
                                    f"the state {list(state)} only)")
    if not used:
        raise InvalidInputError(f"kernel term {expr!r} does not use its parameter {param!r}")
    return tree


def _is_callee(tree: ast.AST, name: ast.Name) -> bool:
    return any(isinstance(n, ast.Call) and n.func is name for n in ast.walk(tree))


def evaluate_term(expr: str, param: str, value: float, state: Mapping[str, float],
                  names: Sequence[str] = STATE_NAMES) -> float:
    """The term's value in Python (a registration's neutrality check, tests).

    ``state``: ``{theta, omega, beta, beta_dot, u}`` (``names``: those the term may use).
    """
    tree = check_term(expr, param, names)
    env: dict[str, Any] = {k: getattr(math, v[5:]) for k, v in FUNCTIONS.items() if v.startswith("math.")}
    env.update(abs=abs, sg=_sg, __builtins__={})
    env.update({k: float(state[k]) for k in names})
    env[param] = float(value)
    return float(eval(compile(tree, "<kernel term>", "eval"), env))  # noqa: S307 - checked: arithmetic only


class _Compiled(ast.NodeTransformer):
    """A checked term in the kernel's spelling: its parameter -> ``p[index]`` (``index`` an int, or
    source text such as ``"off + 1"``), functions -> FUNCTIONS."""

    def __init__(self, param: str, index: int | str, vec: str = "p") -> None:
        self.param, self.index, self.vec = param, index, vec

    def visit_Call(self, node: ast.Call) -> ast.AST:
        node.args = [self.visit(a) for a in node.args]
        assert isinstance(node.func, ast.Name)
        node.func = ast.parse(FUNCTIONS[node.func.id], mode="eval").body
        return node

    def visit_Name(self, node: ast.Name) -> ast.AST:
        if node.id == self.param:
            idx = ast.Constant(self.index) if isinstance(self.index, int) else ast.parse(self.index, mode="eval").body
            return ast.Subscript(ast.Name(self.vec, ast.Load()), idx, ast.Load())
        return node


def _block(terms: Sequence[Any]) -> str:
    """The hook block of ``_kernels_ext`` for ``terms`` (registrations, in layout order)."""
    servo, pend, valid = [], [], []
    for i, s in enumerate(terms):
        idx = _kx.N_FULL + i
        code = ast.unparse(_Compiled(s.param, idx).visit(check_term(s.free_run.kernel, s.param)).body)
        (servo if s.subsystem == "servo" else pend).append(f"    # {s.identifier}\n    x_{'u' if s.subsystem == 'servo' else 'acc'} = "
                                                         f"x_{'u' if s.subsystem == 'servo' else 'acc'} + ({code})")
        lo = float(s.bounds[0])
        cond = f"math.isfinite(p[{idx}])" + (f" and p[{idx}] >= 0.0" if lo >= 0 else "")
        valid.append(f"    if not ({cond}):\n        return False")
    body = "\n".join(servo + pend)
    return f'''{_BEGIN} (generated by furuta_model.runtime_kernels)
N_RUNTIME = {len(terms)}


@nb.njit(cache=True, inline="always")
def _sg(x, eps):
    return x / math.sqrt(x * x + eps * eps)


@nb.njit(cache=True, inline="always", fastmath=_FM)
def runtime_terms(p, theta, omega, beta, beta_dot, u):
    x_u = 0.0
    x_acc = 0.0
{body}
    return x_u, x_acc


@nb.njit(cache=True, inline="always")
def runtime_valid(p):
{chr(10).join(valid)}
    return True
{_END}
'''


def _source(terms: Sequence[Any]) -> str:
    return _spliced(Path(_kx.__file__).read_text(), _block(terms)).replace("from ._kernels import",
                                                                             "from furuta_model._kernels import")


def _spliced(src: str, block: str) -> str:
    """``src`` with its hook block (from the ``_BEGIN`` marker line to the ``_END`` one) replaced."""
    a, b = src.index(_BEGIN), src.index(_END)
    b = src.index("\n", b) + 1
    return src[:a] + block + src[b:]


def _cache_dir() -> Path:
    """``$NUMBA_CACHE_DIR/furuta_terms``, else the user's cache directory, else (no HOME, as in some CI
    containers) the temporary directory."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base:
        return Path(base) / "furuta_terms"
    xdg = os.environ.get("XDG_CACHE_HOME")
    try:
        root = Path(xdg) if xdg else Path.home() / ".cache"
    except RuntimeError:  # no home directory can be determined
        import tempfile

        root = Path(tempfile.gettempdir())
    return root / "furuta_model" / "furuta_terms"


def kernels(terms: Sequence[Any]) -> ModuleType:
    """The augmented kernels with ``terms`` (registrations with a ``FreeRun.kernel``, in layout order):
    ``_kernels_ext`` itself for none, else its source with the generated hook block (cached on disk by
    the hash of that source, loaded once a process)."""
    if not terms:
        return _kx
    key = tuple(terms)
    if key in _BY_TERMS:
        return _BY_TERMS[key]
    mod = _load(_source(terms), "_kx_terms")
    _BY_TERMS[key] = mod
    return mod


def _load(src: str, stem: str) -> ModuleType:
    """Import the module of source ``src`` from the kernel cache (written there under ``stem`` and the
    hash of ``src``; loaded once a process)."""
    h = hashlib.sha256((src + numba.__version__).encode()).hexdigest()[:16]
    if h in _LOADED:
        return _LOADED[h]
    d = _cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{stem}_{h}.py"
    if not path.is_file() or path.read_text() != src:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(src)
        tmp.replace(path)
    name = f"furuta_model.{stem}_{h}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    _LOADED[h] = mod
    return mod


# -- the physical structure's terms (registry.Physical.kernel), compiled into _kernels_real's source
_BY_PHYS: dict[tuple[Any, ...], ModuleType] = {}


def physical_layout(terms: Sequence[Any]) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """``terms`` (registrations with a ``Physical.kernel``) split into the arm's and the pendulum's, each
    in the given order: the order of their parameters after the fixed vectors (module docstring of
    :mod:`furuta_model._kernels_real`)."""
    servo = tuple(s for s in terms if s.subsystem == "servo")
    return servo, tuple(s for s in terms if s.subsystem != "servo")


def _physical_block(terms: Sequence[Any]) -> str:
    """The hook block of ``_kernels_real`` for ``terms``."""
    servo, pend = physical_layout(terms)

    def body(group: Sequence[Any], off: str) -> str:
        lines = ["    x = 0.0"]
        for j, s in enumerate(group):
            tree = check_term(s.physical.kernel, s.param, PHYSICAL_STATE_NAMES[s.subsystem])
            lines.append(f"    # {s.identifier}\n    x = x + ({ast.unparse(_Compiled(s.param, f'{off} + {j}', 'q').visit(tree).body)})")
        return "\n".join(lines + ["    return x"])

    def checks(group: Sequence[Any], off: str) -> str:
        out = [f"    if {off} >= 0:"]
        for j, s in enumerate(group):
            lo = float(s.physical_bounds[0])
            cond = f"math.isfinite(q[{off} + {j}])" + (f" and q[{off} + {j}] >= 0.0" if lo >= 0 else "")
            out.append(f"        if not ({cond}):\n            return False")
        return "\n".join(out) if group else ""

    return f'''{_BEGIN} (generated by furuta_model.runtime_kernels)
N_RT_SERVO = {len(servo)}
N_RT_PEND = {len(pend)}


@njit(cache=True, inline="always")
def _sg(x, eps):
    return x / math.sqrt(x * x + eps * eps)


@njit(cache=True, inline="always")
def runtime_arm(q, off, u, theta, omega, beta, beta_dot):
{body(servo, "off")}


@njit(cache=True, inline="always")
def runtime_pend(q, off, theta, omega, beta, beta_dot):
{body(pend, "off")}


@njit(cache=True, inline="always")
def runtime_valid(q, off_servo, off_pend):
{checks(servo, "off_servo")}
{checks(pend, "off_pend")}
    return True
{_END}
'''


def physical_kernels(terms: Sequence[Any]) -> ModuleType:
    """The physical structure's kernels with ``terms`` (registrations with a ``Physical.kernel``, in
    the structure's order): :mod:`furuta_model._kernels_real` itself for none, else its source with the
    generated hook block (cached on disk by the hash of that source, loaded once a process)."""
    from . import _kernels_real as _kr

    if not terms:
        return _kr
    key = tuple(terms)
    if key not in _BY_PHYS:
        _BY_PHYS[key] = _load(_spliced(Path(_kr.__file__).read_text(), _physical_block(terms)), "_kr_terms")
    return _BY_PHYS[key]
