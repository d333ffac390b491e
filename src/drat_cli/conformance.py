"""Check an object against a `typing.Protocol`: its members, their types and signatures.

`isinstance` against a runtime-checkable protocol only asks whether a member exists; a
plugin whose method takes other arguments than drat passes, or whose attribute has the
wrong type, would pass it and fail later inside a training run. These checks say, in one
line per problem, what is missing or wrong and what the protocol's contract for it is
(the member's comment or docstring in `drat_cli.api`).

The calling convention checked is drat's: required parameters are passed by position and
parameters with a default by keyword, or left out.
"""

from __future__ import annotations

import ast
import enum
import inspect
import numbers
import textwrap
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any, ClassVar, Protocol, Union

from drat_cli.api import optional_members


@dataclass(frozen=True)
class Member:
    """One member of a protocol: an attribute (with its type) or a method."""

    name: str
    contract: str  # the one-line contract from the protocol's source
    hint: Any = None  # attributes: the resolved annotation
    method: Callable[..., Any] | None = None  # methods: the protocol's function
    optional: bool = False  # declared with a value: a plugin may leave it out

    @property
    def is_method(self) -> bool:
        return self.method is not None


def _protocol_classes(proto: type) -> list[type]:
    return [
        k
        for k in reversed(proto.__mro__)
        if getattr(k, "_is_protocol", False) and k is not Protocol and k.__module__ != "typing"
    ]


def _attribute_comments(klass: type) -> dict[str, str]:
    """The comment of each annotation of a class body: on its line (`name: type  #
    comment`), else the comment lines right above it."""
    try:
        source = textwrap.dedent(inspect.getsource(klass))
    except (OSError, TypeError):
        return {}
    lines = source.splitlines()
    out = {}
    for node in ast.parse(source).body[0].body:  # type: ignore[attr-defined]
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            line = lines[node.lineno - 1]
            if "#" in line:
                out[node.target.id] = line.split("#", 1)[1].strip()
                continue
            above: list[str] = []
            k = node.lineno - 2
            while k >= 0 and lines[k].strip().startswith("#"):
                above.insert(0, lines[k].strip().lstrip("#").strip())
                k -= 1
            if above:
                out[node.target.id] = " ".join(above)
    return out


@cache
def protocol_members(proto: type) -> tuple[Member, ...]:
    """The attributes and public methods a protocol declares, its bases' included."""
    hints = typing.get_type_hints(proto)
    optional = optional_members(proto)
    comments: dict[str, str] = {}
    methods: dict[str, Callable[..., Any]] = {}
    for klass in _protocol_classes(proto):
        comments.update(_attribute_comments(klass))
        for name, value in vars(klass).items():
            if not name.startswith("_") and inspect.isfunction(value):
                methods[name] = value
    out = [
        Member(name, comments.get(name, ""), hint=hint, optional=name in optional)
        for name, hint in hints.items()
        if not name.startswith("_")
    ]
    for name, fn in methods.items():
        doc = (inspect.getdoc(fn) or "").split("\n\n")[0].replace("\n", " ")
        out.append(Member(name, doc.split(". ")[0].rstrip("."), method=fn))
    return tuple(out)


# -- types ----------------------------------------------------------------------------
def describe_hint(hint: Any) -> str:
    if typing.get_origin(hint) is ClassVar:
        hint = typing.get_args(hint)[0]
    if isinstance(hint, type) and typing.get_origin(hint) is None:
        return hint.__name__
    return str(hint).replace("typing.", "").replace("numpy.", "np.")


def type_problem(value: Any, hint: Any) -> str | None:
    """Why `value` is not of type `hint` (None when it is, or when the hint is not checked)."""
    origin = typing.get_origin(hint)
    if origin is ClassVar:
        return type_problem(value, typing.get_args(hint)[0])
    if hint is Any or isinstance(hint, (str, typing.TypeVar)):
        return None
    if origin in (Union, types.UnionType):
        problems = [type_problem(value, arg) for arg in typing.get_args(hint)]
        return None if any(p is None for p in problems) else _not_a(value, hint)
    if origin is not None:
        if isinstance(origin, type) and not isinstance(value, origin):
            return _not_a(value, hint)
        args = typing.get_args(hint)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            bad = [v for v in value if type_problem(v, args[0]) is not None]
            if bad:
                return f"holds {bad[0]!r}, not a {describe_hint(args[0])}"
        return None
    if hint is type(None):
        return None if value is None else _not_a(value, hint)
    if hint is bool:
        return None if isinstance(value, bool) else _not_a(value, hint)
    if hint is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        return None if ok else _not_a(value, hint)
    if hint is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
        return None if ok else _not_a(value, hint)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            hint(value)
        except ValueError:
            valid = ", ".join(f"{hint.__name__}.{m.name}" for m in hint)
            return f"is {value!r}, not one of {valid}"
        return None
    if isinstance(hint, type):
        return None if isinstance(value, hint) else _not_a(value, hint)
    return None


def _not_a(value: Any, hint: Any) -> str:
    return f"is a {type(value).__name__} ({_short(value)}), not a {describe_hint(hint)}"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# -- signatures -----------------------------------------------------------------------
def call_shape(fn: Callable[..., Any]) -> tuple[list[str], list[str]]:
    """(required positional names, keyword names with defaults) of a protocol method."""
    params = list(inspect.signature(fn).parameters.values())[1:]  # without self
    required = [p.name for p in params if p.default is p.empty and p.kind in _POSITIONAL]
    optional = [p.name for p in params if p.default is not p.empty]
    return required, optional


_POSITIONAL = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)


def signature_problem(owner: Any, name: str, protocol_fn: Callable[..., Any]) -> str | None:
    """Why `owner.name` (an instance's or a class's method) cannot be called the way drat
    calls `protocol_fn`; None when it can (or its signature cannot be read)."""
    attr = getattr(owner, name)
    if not callable(attr):
        return f"`{name}` is a {type(attr).__name__}, not a method"
    try:
        sig = inspect.signature(attr)
    except (TypeError, ValueError):
        return None
    # a plain function looked up on a class still takes `self`
    unbound = isinstance(owner, type) and not isinstance(
        inspect.getattr_static(owner, name), (staticmethod, classmethod)
    )
    required, optional = call_shape(protocol_fn)
    prefix = [None] if unbound else []
    shown = ", ".join([*required, *(f"{o}=..." for o in optional)])
    for kwargs in ({}, {o: None for o in optional}):
        try:
            sig.bind(*prefix, *[None] * len(required), **kwargs)
        except TypeError as exc:
            return f"`{name}{sig}` cannot be called as drat calls it, `{name}({shown})`: {exc}"
    return None


# -- whole objects --------------------------------------------------------------------
def member_problems(
    obj: Any, proto: type, attributes: bool = True, skip: frozenset[str] = frozenset()
) -> list[str]:
    """One line per member of `proto` that `obj` lacks (optional members aside), or has of
    the wrong type or signature. `attributes=False` checks methods only (a class whose
    attributes are set in `__init__`)."""
    problems = []
    for m in protocol_members(proto):
        if m.name in skip or (not attributes and not m.is_method):
            continue
        if not hasattr(obj, m.name):
            if m.optional:
                continue
            kind = "method" if m.is_method else describe_hint(m.hint)
            problems.append(f"lacks `{m.name}` ({kind}): {m.contract}".rstrip(": "))
            continue
        if m.method is not None:
            problem = signature_problem(obj, m.name, m.method)
        else:
            problem = type_problem(getattr(obj, m.name), m.hint)
            problem = problem and f"`{m.name}` {problem}: {m.contract}".rstrip(": ")
        if problem:
            problems.append(problem)
    return problems
