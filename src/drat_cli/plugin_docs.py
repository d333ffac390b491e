"""The reference section of docs/plugins.md, generated from `drat_cli.plugin`'s docstrings.

`python -m drat_cli.plugin_docs` rewrites the section between the two markers of
docs/plugins.md; `python -m drat_cli.plugin_docs --check` exits 1 when the committed
section differs from the generated one (tests/test_plugin_api_docs.py runs the same
comparison, and fails when a public name lacks a docstring).

Every name in `drat_cli.plugin.__all__` gets a heading, its kind and signature, its
docstring, and for classes their fields (with the comment written beside each in the
source) and public methods (signature and the first paragraph of their docstring). Values
without a docstring of their own (`PLUGIN_GROUPS`, `Batch`) are documented in
`drat_cli.plugin.VALUE_DOCS`.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import enum
import inspect
import io
import sys
import textwrap
import tokenize
from collections.abc import Callable
from pathlib import Path
from typing import Any

BEGIN = (
    "<!-- BEGIN drat_cli.plugin reference: generated from the docstrings by "
    "`python -m drat_cli.plugin_docs`; do not edit by hand -->"
)
END = "<!-- END drat_cli.plugin reference -->"
DOCS_FILE = Path(__file__).resolve().parents[2] / "docs" / "plugins.md"

# the reference's sections, in order; a public name in none of them goes to the last
GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "Protocols: what drat calls on each kind of plugin",
        (
            "PLUGIN_GROUPS",
            "TaskFamily",
            "GoalFamily",
            "AnalyticFamily",
            "MujocoFamily",
            "Backend",
            "VecEnv",
            "Relabeler",
            "ValueTarget",
            "DynamicsModel",
            "Base",
            "CriticView",
            "WindowCritic",
        ),
    ),
    (
        "Data types",
        (
            "TaskSet",
            "StepOut",
            "Episodes",
            "EpisodeStore",
            "TransferMode",
            "TransferBatch",
            "Batch",
            "TransferWindows",
            "TargetOutput",
            "WindowValues",
            "TransferRows",
        ),
    ),
    (
        "Building blocks of families, relabelers and targets",
        (
            "FamilyConfig",
            "TaskFamilyBase",
            "XYGoalRewards",
            "MujocoFamilyConfig",
            "MujocoTaskFamily",
            "RelabelerDefaults",
            "transfer_batch",
            "step_rewards",
            "reward_matrix",
            "dense_rewards",
            "PreparedWindows",
            "UnweightedTarget",
        ),
    ),
    (
        "What a base is built from",
        (
            "SampleTransfer",
            "TransferSettings",
            "TaskBuffers",
            "transition_fields",
            "evaluation_tasks",
        ),
    ),
    ("Device helpers", ("resolve_device", "to_device", "randn_like_on")),
)
OTHER = "Other public names"


def own_doc(obj: Any) -> str | None:
    """The docstring `obj` itself carries (not one inherited, not a dataclass's generated
    signature, not a NamedTuple's generated one); None when it has none."""
    if isinstance(obj, type):
        doc = obj.__dict__.get("__doc__")
        name = obj.__name__
        if isinstance(doc, str) and doc.startswith(f"{name}(") and doc.rstrip().endswith(")"):
            return None  # dataclass / NamedTuple: `Name(field, ...)`, generated
    elif callable(obj):
        doc = getattr(obj, "__doc__", None)
    else:
        return None
    if not isinstance(doc, str) or not doc.strip():
        return None
    return inspect.cleandoc(doc)


def documentation(name: str) -> str | None:
    """The text the reference shows for the public name `name` (None: undocumented)."""
    from drat_cli import plugin

    if name in plugin.VALUE_DOCS:
        return plugin.VALUE_DOCS[name]
    return own_doc(getattr(plugin, name))


def undocumented() -> list[str]:
    """The public names without documentation."""
    from drat_cli import plugin

    return [n for n in plugin.__all__ if documentation(n) is None]


# -- signatures -----------------------------------------------------------------------
def _annotation(a: Any) -> str:
    if a is inspect.Parameter.empty:
        return ""
    return a if isinstance(a, str) else inspect.formatannotation(a)


def signature(fn: Callable[..., Any], drop_self: bool = False) -> str:
    """`(a: int, b: str = 'x') -> T` with annotations as written (no quotes)."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return "(...)"
    parts = []
    seen_kw_only = False
    params = list(sig.parameters.values())
    if drop_self and params and params[0].name in ("self", "cls"):
        params = params[1:]
    for p in params:
        if p.kind is p.KEYWORD_ONLY and not seen_kw_only:
            parts.append("*")
            seen_kw_only = True
        stars = "*" if p.kind is p.VAR_POSITIONAL else "**" if p.kind is p.VAR_KEYWORD else ""
        text = stars + p.name
        ann = _annotation(p.annotation)
        if ann:
            text += f": {ann}"
        if p.default is not inspect.Parameter.empty:
            text += f" = {_default(p.default)}"
        parts.append(text)
    out = f"({', '.join(parts)})"
    ret = _annotation(sig.return_annotation)
    return out + (f" -> {ret}" if ret else "")


def _default(value: Any) -> str:
    if value is dataclasses.MISSING:
        return "..."
    text = repr(value)
    return "..." if " at 0x" in text else text


# -- class members from the source ------------------------------------------------------
@dataclasses.dataclass
class Member:
    name: str
    text: str  # `name: type = default` or `name(args) -> ret`
    doc: str  # its comment or the first paragraph of its docstring


def _class_source(cls: type) -> tuple[ast.ClassDef, dict[int, str]] | None:
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return None
    tree = ast.parse(source)
    node = tree.body[0]
    if not isinstance(node, ast.ClassDef):
        return None
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    return node, comments


def _start(node: ast.stmt) -> int:
    decorators = getattr(node, "decorator_list", [])
    return min([node.lineno, *(d.lineno for d in decorators)])


def _field_comments(node: ast.ClassDef, comments: dict[int, str]) -> dict[str, str]:
    """The comment of each field of the class body: on its own line(s), and the comment
    lines around it that belong to it (a block above a field without a comment of its
    own is that field's; otherwise a block continues the field before it)."""
    body = node.body
    fields: dict[int, str] = {}  # index in body -> field name
    for i, stmt in enumerate(body):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            fields[i] = stmt.target.id
        elif (
            isinstance(stmt, ast.Assign)
            and len(stmt.targets) == 1
            and isinstance(stmt.targets[0], ast.Name)
        ):
            fields[i] = stmt.targets[0].id
    own: dict[int, list[str]] = {}
    for i in fields:
        stmt = body[i]
        end = stmt.end_lineno or stmt.lineno
        own[i] = [comments[ln] for ln in range(stmt.lineno, end + 1) if ln in comments]
    extra: dict[int, list[str]] = {i: [] for i in fields}
    for i in range(len(body) + 1):  # the gap before body[i] (after the last one at the end)
        lo = (body[i - 1].end_lineno or body[i - 1].lineno) + 1 if i else node.lineno + 1
        hi = _start(body[i]) - 1 if i < len(body) else max(comments, default=0)
        block = [comments[ln] for ln in range(lo, hi + 1) if ln in comments]
        if not block:
            continue
        if i in fields and not own[i]:
            extra[i] = block + extra[i]
        elif i - 1 in fields:
            extra[i - 1] += block
        elif i in fields:
            extra[i] = block + extra[i]
    return {fields[i]: " ".join(own[i] + extra[i]) for i in fields}


def _first_paragraph(doc: str | None) -> str:
    if not doc:
        return ""
    text = inspect.cleandoc(doc).split("\n\n")[0]
    return " ".join(line.strip() for line in text.splitlines())


def class_members(cls: type) -> tuple[list[Member], list[Member]]:
    """(fields, methods) the class itself defines, in source order."""
    found = _class_source(cls)
    if found is None:
        return [], []
    node, comments = found
    notes = _field_comments(node, comments)
    fields, methods = [], []
    for stmt in node.body:
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            name = stmt.target.id
            if name.startswith("_"):
                continue
            text = f"{name}: {ast.unparse(stmt.annotation)}"
            if stmt.value is not None:
                text += f" = {ast.unparse(stmt.value)}"
            fields.append(Member(name, text, notes.get(name, "")))
        elif isinstance(stmt, ast.Assign) and isinstance(cls, enum.EnumMeta):
            for target in stmt.targets:
                if isinstance(target, ast.Name) and not target.id.startswith("_"):
                    text = f"{target.id} = {ast.unparse(stmt.value)}"
                    fields.append(Member(target.id, text, notes.get(target.id, "")))
        elif isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = stmt.name
            if name.startswith("_") and name != "__init__":
                continue
            obj = cls.__dict__.get(name)
            if isinstance(obj, property):
                fn = obj.fget
                ret = _annotation(inspect.signature(fn).return_annotation) if fn else ""
                text = f"property {name}" + (f" -> {ret}" if ret else "")
            elif isinstance(obj, classmethod | staticmethod):
                fn = obj.__func__
                kind = "classmethod" if isinstance(obj, classmethod) else "staticmethod"
                sig = signature(fn, drop_self=isinstance(obj, classmethod))
                text = f"{kind} {name}{sig}"
            else:
                fn = obj
                text = f"{name}{signature(fn, drop_self=True)}" if fn is not None else name
            if fn is None:
                continue
            methods.append(Member(name, text, _first_paragraph(getattr(fn, "__doc__", None))))
    return fields, methods


# -- rendering --------------------------------------------------------------------------
def _kind(obj: Any) -> str:
    if isinstance(obj, type):
        if getattr(obj, "_is_protocol", False):
            return "protocol"
        if isinstance(obj, enum.EnumMeta):
            return "enum"
        if dataclasses.is_dataclass(obj):
            return "dataclass"
        if issubclass(obj, tuple) and hasattr(obj, "_fields"):
            return "named tuple"
        return "class"
    if callable(obj):
        return "function"
    return "value"


def _bases(cls: type) -> str:
    names = [
        b.__name__
        for b in cls.__bases__
        if b not in (object, tuple, enum.Enum, str) and b.__name__ not in ("Protocol", "Generic")
    ]
    return f" (extends {', '.join(f'`{n}`' for n in names)})" if names else ""


def render_name(name: str) -> str:
    from drat_cli import plugin

    obj = getattr(plugin, name)
    doc = documentation(name) or "(undocumented)"
    kind = _kind(obj)
    where = getattr(obj, "__module__", None)
    lines = [f"### `{name}`", ""]
    if kind == "value":
        lines += [f"*value* · `drat_cli.plugin.{name}`", "", doc]
        return "\n".join(lines)
    origin = f" · defined in `{where}`" if where and where != "drat_cli.plugin" else ""
    if kind == "function":
        lines += [f"*function*{origin}", "", "```python", f"{name}{signature(obj)}", "```"]
        lines += ["", doc]
        return "\n".join(lines)
    lines += [f"*{kind}*{_bases(obj)}{origin}", "", doc]
    if name in plugin.NOTES:
        lines += ["", plugin.NOTES[name]]
    fields, methods = class_members(obj)
    if fields:
        lines += ["", "Fields:" if kind != "enum" else "Members:", ""]
        for m in fields:
            lines.append(f"- `{m.text}`" + (f": {m.doc}" if m.doc else ""))
    if methods:
        lines += ["", "Methods:", ""]
        for m in methods:
            lines.append(f"- `{m.text}`" + (f": {m.doc}" if m.doc else ""))
    return "\n".join(lines)


def grouped() -> list[tuple[str, list[str]]]:
    from drat_cli import plugin

    public = list(plugin.__all__)
    out = [(title, [n for n in names if n in public]) for title, names in GROUPS]
    placed = {n for _, names in out for n in names}
    rest = [n for n in public if n not in placed]
    if rest:
        out.append((OTHER, rest))
    return [(t, names) for t, names in out if names]


def render() -> str:
    """The whole generated section, markers included."""
    parts = [
        BEGIN,
        "",
        "## Reference: `drat_cli.plugin`",
        "",
        "Every public name of `drat_cli.plugin`, from its docstring (shapes are written "
        "`[M, T, ...]`: M rows, T steps). Import them from `drat_cli.plugin`; the rest of "
        "`drat_cli` is internal.",
    ]
    for title, names in grouped():
        parts += ["", f"### {title}", ""]
        parts.append(" · ".join(f"[`{n}`](#{_anchor(n)})" for n in names))
        for n in names:
            parts += ["", render_name(n).replace("### ", "#### ", 1)]
    parts += ["", END]
    return "\n".join(parts) + "\n"


def _anchor(name: str) -> str:
    return name.lower()


def committed_section(text: str) -> str | None:
    """The section between the markers of `text`, markers included (None: no markers)."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        return None
    return text[start : end + len(END)] + "\n"


def updated(text: str) -> str:
    """`text` with its section replaced by the generated one (appended when it has none)."""
    section = render()
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        return text.rstrip("\n") + "\n\n" + section
    tail = text[end + len(END) :]
    return text[:start] + section + tail.lstrip("\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drat_cli.plugin_docs", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--file", type=Path, default=DOCS_FILE, help="docs/plugins.md")
    parser.add_argument(
        "--check", action="store_true", help="exit 1 when the file's section is not current"
    )
    args = parser.parse_args(argv)
    missing = undocumented()
    if missing:
        print(f"public names without a docstring: {', '.join(missing)}", file=sys.stderr)
        return 1
    text = args.file.read_text(encoding="utf-8")
    new = updated(text)
    if args.check:
        if new != text:
            print(
                f"{args.file}: the reference section is not current; run "
                "`python -m drat_cli.plugin_docs`",
                file=sys.stderr,
            )
            return 1
        return 0
    if new != text:
        args.file.write_text(new, encoding="utf-8")
        print(f"{args.file}: reference section rewritten")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
