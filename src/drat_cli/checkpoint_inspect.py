"""What a checkpoint that `torch.load(weights_only=True)` refuses holds, from its opcodes alone.

torch names the refused global (`numpy._core.multiarray._reconstruct`) but not where in
the checkpoint it sits, and so not which component wrote it. This module never unpickles
a byte of the file, with any unpickler: it reads the pickle's opcodes (`pickletools.genops`)
and follows them on a stack of inert stand-ins. Containers are rebuilt as lists of
entries, every global becomes a `Global` name (nothing is imported), and every call,
`BUILD` or persistent id becomes a `Call` node that only records its arguments. Nothing
the file names is ever called, so nothing of it can run. The tree this yields names the
entries whose objects a weights-only load refuses.

A file is read as torch writes it: a zip archive's `*/data.pkl` member, or the legacy
format's records (magic number, protocol, system info, then the object), or, for any
other file, a single pickle. A file that cannot be followed this way (not a pickle, an
opcode this reader does not model, a stack that does not add up) is reported as
unreadable, without details.
"""

from __future__ import annotations

import io
import pickletools
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, cast

# where each component's state sits in a checkpoint (the bases keep the transfer's state
# under `transfer`), most specific first
COMPONENTS = (
    ("base.transfer.relabeler", "the relabeler's state"),
    ("base.transfer.target", "the value target's state"),
    ("base.transfer", "the transfer component's state"),
    ("base", "the base's state"),
)
# torch's legacy format starts with this number as its first pickle (serialization.py)
LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
MAX_PICKLE_BYTES = 256 << 20  # a pickle stream longer than this is not inspected
MAX_DEPTH = 200  # deeper nesting is not walked (no recursion limit can be reached)


class Unreadable(Exception):
    """The bytes are not a pickle this reader can follow."""


@dataclass(eq=False)
class Global:
    """A global the pickle names (`module.name`); never imported."""

    name: str


@dataclass(eq=False)
class Call:
    """What calling (or building, or a persistent id) would have made; holds the arguments
    only so that what they hold is walked too."""

    name: str
    parts: list[Any] = field(default_factory=list)


@dataclass(eq=False)
class Entries:
    """A dict rebuilt as (key, value) pairs: keys may be stand-ins, which are not hashable."""

    pairs: list[tuple[Any, Any]] = field(default_factory=list)

    def get(self, key: str) -> Any:
        for k, v in self.pairs:
            if isinstance(k, str) and k == key:
                return v
        return None


@dataclass(eq=False)
class Sequence_:
    """A list, tuple or set rebuilt as a list (appends go to lists and sets alike)."""

    items: list[Any] = field(default_factory=list)


class _Mark:
    pass


MARK = _Mark()
# dict-like globals whose construction is followed by SETITEMS (OrderedDict, defaultdict)
DICT_GLOBALS = frozenset({"collections.OrderedDict", "collections.defaultdict"})
_VALUE_OPS = {
    "INT",
    "BININT",
    "BININT1",
    "BININT2",
    "LONG",
    "LONG1",
    "LONG4",
    "STRING",
    "BINSTRING",
    "SHORT_BINSTRING",
    "BINBYTES",
    "SHORT_BINBYTES",
    "BINBYTES8",
    "UNICODE",
    "SHORT_BINUNICODE",
    "BINUNICODE",
    "BINUNICODE8",
    "FLOAT",
    "BINFLOAT",
}


def _call(fn: Any, args: list[Any]) -> Any:
    name = fn.name if isinstance(fn, Global) else "(a computed callable)"
    if name in DICT_GLOBALS:
        return Entries()
    return Call(name, [fn, *args])


def _pop_mark(stack: list[Any]) -> list[Any]:
    for i in range(len(stack) - 1, -1, -1):
        if stack[i] is MARK:
            items = stack[i + 1 :]
            del stack[i:]
            return items
    raise Unreadable("MARK missing")


def follow(stream: BinaryIO) -> Any:
    """The inert tree of one pickle read from `stream` (left just after its STOP)."""
    stack: list[Any] = []
    memo: dict[int, Any] = {}
    try:
        for op, raw, _pos in pickletools.genops(stream):
            name, arg = op.name, cast(Any, raw)
            if name in _VALUE_OPS:
                stack.append(arg)
            elif name == "BYTEARRAY8":
                stack.append(bytes(arg))
            elif name in ("PROTO", "FRAME"):
                continue
            elif name == "STOP":
                if len(stack) != 1:
                    raise Unreadable("stack at STOP")
                return stack[0]
            elif name == "NONE":
                stack.append(None)
            elif name in ("NEWTRUE", "NEWFALSE"):
                stack.append(name == "NEWTRUE")
            elif name == "MARK":
                stack.append(MARK)
            elif name in ("EMPTY_LIST", "EMPTY_TUPLE", "EMPTY_SET"):
                stack.append(Sequence_())
            elif name == "EMPTY_DICT":
                stack.append(Entries())
            elif name in ("LIST", "TUPLE", "FROZENSET"):
                stack.append(Sequence_(_pop_mark(stack)))
            elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
                n = int(name[-1])
                if len(stack) < n:
                    raise Unreadable(name)
                items = stack[-n:]
                del stack[-n:]
                stack.append(Sequence_(items))
            elif name == "DICT":
                items = _pop_mark(stack)
                stack.append(Entries(list(zip(items[::2], items[1::2], strict=False))))
            elif name == "APPEND":
                value = stack.pop()
                _add_items(stack[-1], [value])
            elif name in ("APPENDS", "ADDITEMS"):
                items = _pop_mark(stack)
                _add_items(stack[-1], items)
            elif name == "SETITEM":
                value, key = stack.pop(), stack.pop()
                _set_items(stack[-1], [key, value])
            elif name == "SETITEMS":
                items = _pop_mark(stack)
                _set_items(stack[-1], items)
            elif name == "POP":
                stack.pop()
            elif name == "POP_MARK":
                _pop_mark(stack)
            elif name == "DUP":
                stack.append(stack[-1])
            elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
                memo[int(arg)] = stack[-1]
            elif name == "MEMOIZE":
                memo[len(memo)] = stack[-1]
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                stack.append(memo[int(arg)])
            elif name == "GLOBAL":
                module, _, attr = str(arg).partition(" ")
                stack.append(Global(f"{module}.{attr}"))
            elif name == "STACK_GLOBAL":
                attr, module = stack.pop(), stack.pop()
                if not (isinstance(attr, str) and isinstance(module, str)):
                    raise Unreadable("STACK_GLOBAL of non-strings")
                stack.append(Global(f"{module}.{attr}"))
            elif name in ("REDUCE", "NEWOBJ"):
                args, fn = stack.pop(), stack.pop()
                stack.append(_call(fn, [args]))
            elif name == "NEWOBJ_EX":
                kwargs, args, fn = stack.pop(), stack.pop(), stack.pop()
                stack.append(_call(fn, [args, kwargs]))
            elif name == "OBJ":
                items = _pop_mark(stack)
                if not items:
                    raise Unreadable("OBJ without a class")
                stack.append(_call(items[0], items[1:]))
            elif name == "INST":
                module, _, attr = str(arg).partition(" ")
                stack.append(_call(Global(f"{module}.{attr}"), _pop_mark(stack)))
            elif name == "BUILD":
                state = stack.pop()
                target = stack[-1]
                if isinstance(target, Call):
                    target.parts.append(state)
                else:  # BUILD on a plain container: keep what the state holds walkable
                    stack[-1] = Call("(built)", [target, state])
            elif name == "PERSID":
                stack.append(Call("(persistent id)", [arg]))
            elif name == "BINPERSID":
                stack.append(Call("(persistent id)", [stack.pop()]))
            elif name in ("EXT1", "EXT2", "EXT4"):
                stack.append(Global(f"(copyreg extension {arg})"))
            elif name in ("NEXT_BUFFER", "READONLY_BUFFER"):
                stack.append(Call("(out-of-band buffer)"))
            else:
                raise Unreadable(f"opcode {name}")
    except Unreadable:
        raise
    except Exception as exc:  # a malformed stream: any way the opcodes fail to add up
        raise Unreadable(f"{type(exc).__name__}: {exc}") from None
    raise Unreadable("no STOP")


def _add_items(target: Any, items: list[Any]) -> None:
    if isinstance(target, Sequence_):
        target.items.extend(items)
    elif isinstance(target, Call):  # a list subclass or a set built by a call
        target.parts.extend(items)
    else:
        raise Unreadable("APPEND to a non-list")


def _set_items(target: Any, items: list[Any]) -> None:
    if len(items) % 2:
        raise Unreadable("odd SETITEMS")
    pairs = list(zip(items[::2], items[1::2], strict=True))
    if isinstance(target, Entries):
        target.pairs.extend(pairs)
    elif isinstance(target, Call):
        target.parts.extend(items)
    else:
        raise Unreadable("SETITEM on a non-dict")


def read_tree(path: str | Path) -> Any:
    """The inert tree of the object a torch checkpoint (or any pickle) at `path` holds."""
    path = Path(path)
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
            if len(names) != 1:
                raise Unreadable("no single data.pkl in the archive")
            info = zf.getinfo(names[0])
            if info.file_size > MAX_PICKLE_BYTES:
                raise Unreadable("data.pkl too large")
            return follow(io.BytesIO(zf.read(info)))
    with path.open("rb") as fh:
        first = follow(fh)
        if type(first) is not int or first != LEGACY_MAGIC:
            return first  # a plain pickle: the object itself
        follow(fh)  # protocol version
        follow(fh)  # system information
        return follow(fh)


@dataclass
class Inspection:
    """What the opcodes of a refused file say: `readable` False when they could not be
    followed; else its `format` entry (None: none) and (dotted path, refused global) of
    every entry a weights-only load refuses."""

    readable: bool
    marker: Any = None
    entries: list[tuple[str, str]] = field(default_factory=list)


def inspect_refused(path: str | Path, allowed: frozenset[str] | None = None) -> Inspection:
    """Read `path`'s opcodes (see the module's docstring); `allowed` are the globals a
    weights-only load accepts (default: torch's own list, read as names only)."""
    try:
        tree = read_tree(path)
    except (Unreadable, OSError, zipfile.BadZipFile, RecursionError):
        return Inspection(readable=False)
    names = allowed if allowed is not None else allowed_globals()
    marker = tree.get("format") if isinstance(tree, Entries) else None
    return Inspection(True, marker, refused_in(tree, names))


def allowed_globals() -> frozenset[str]:
    """The `module.name` of each global torch's weights-only unpickler accepts (its private
    lists, read for their names; empty when torch moved them, so every global is named)."""
    try:
        from torch import _weights_only_unpickler as wo

        return frozenset(wo._get_allowed_globals()) | frozenset(wo._get_user_allowed_globals())
    except (ImportError, AttributeError):
        return frozenset()


def refused_in(tree: Any, allowed: frozenset[str]) -> list[tuple[str, str]]:
    """(dotted path, global) of each entry holding a global outside `allowed` in `tree`, in
    file order, with the first such global; a global inside a call is reported at the entry
    that holds the call. Iterative, visits
    each node once (a pickle's memo can share or cycle nodes)."""
    out: list[tuple[str, str]] = []
    named: set[str] = set()  # one global per entry: the first (an array names several)
    seen: set[int] = set()
    todo: list[tuple[Any, str, int, bool]] = [(tree, "", 0, False)]
    while todo:
        node, where, depth, in_call = todo.pop()
        if id(node) in seen or depth > MAX_DEPTH:
            continue
        if isinstance(node, (Call, Entries, Sequence_)):
            seen.add(id(node))
        children: list[tuple[Any, str]] = []
        if isinstance(node, Global):
            where = where or "(top level)"
            if node.name not in allowed and where not in named:
                named.add(where)
                out.append((where, node.name))
        elif isinstance(node, Call):  # what a call's arguments hold belongs to its entry
            children = [(part, where) for part in node.parts]
            in_call = True
        elif isinstance(node, Entries):
            for key, value in node.pairs:
                label = str(key) if isinstance(key, (str, int, float, bool)) else "(key)"
                children.append((key, where))
                children.append((value, where if in_call else f"{where}.{label}".lstrip(".")))
        elif isinstance(node, Sequence_):
            children = [
                (v, where if in_call else f"{where}[{i}]") for i, v in enumerate(node.items)
            ]
        todo.extend((child, w, depth + 1, in_call) for child, w in reversed(children))
    return out


def component_of(path: str) -> str:
    """Which component's state a dotted checkpoint path lies in."""
    for prefix, what in COMPONENTS:
        if path == prefix or path.startswith((prefix + ".", prefix + "[")):
            return what
    return "the checkpoint's own entries"
