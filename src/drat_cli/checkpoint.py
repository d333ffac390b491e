"""Checkpoints: atomic writes, `torch.load(weights_only=True)` reads, a format version.

A checkpoint is a dict of tensors and plain Python values only, so it loads without
unpickling arbitrary objects. It embeds the resolved config as YAML text, which is all
`drat eval` needs to rebuild the agent.
"""

from __future__ import annotations

import collections
import io
import math
import os
import pickle
import re
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any, cast

import torch

FORMAT = "drat-checkpoint"
FORMAT_VERSION = 2  # 2: one trajectory store, the transfer state inside the base's


# what every checkpoint holds besides the format marker (`spec` is optional: older files)
REQUIRED = ("config", "iteration", "base")


class CheckpointError(Exception):
    """A file that is not a readable drat checkpoint of a supported version, or one that
    does not fit the run it is used for."""


def _refused(path: Path, exc: BaseException) -> str:
    """Why a weights-only load refused `path`, and, for a drat checkpoint, which
    component's state holds what, read from the file's opcodes without unpickling any of
    it (drat_cli.checkpoint_inspect). torch's own text advises weights_only=False: wrong
    advice for a file of unknown origin, so it is not repeated."""
    from drat_cli.checkpoint_inspect import component_of, inspect_refused

    reason = weights_only_reason(exc)
    never = "drat never unpickles such objects, since unpickling a file can run arbitrary code"
    seen = inspect_refused(path)
    if not seen.readable:
        return (
            f"{str(path)!r} is not a checkpoint: it is neither a torch file nor a pickle drat "
            "can read without running it; pass a checkpoint written by `drat train` "
            "(RUN_DIR/checkpoints/latest.pt)."
        )
    entries = seen.entries
    if seen.marker != FORMAT:
        needs = f"{entries[0][1]}" if entries else reason
        return (
            f"{str(path)!r} is not a drat checkpoint: it is a pickle that needs Python "
            f"objects other than tensors and plain values to load ({needs}). {never}; pass "
            "a checkpoint written by `drat train` (RUN_DIR/checkpoints/latest.pt)."
        )
    if not entries:
        return f"{str(path)!r} holds objects a weights-only load refuses ({reason}); {never}."
    where, name = entries[0]
    more = f" (and {len(entries) - 1} more entries)" if len(entries) > 1 else ""
    advice = ""
    if where.startswith("base.transfer"):
        advice = (
            " The iter_NNNNNN.pt snapshots beside it hold no relabeler, target or transfer "
            "state and still evaluate; `drat check` finds such a plugin before a run starts."
        )
    return (
        f"{str(path)!r} cannot be loaded: {component_of(where)} holds objects a "
        f"weights-only load refuses, at {where} ({name}){more}; torch: {reason}. {never}."
        f"{advice}"
    )


def _unreadable(path: Path, exc: BaseException) -> str:
    text = plain_text(str(exc))
    first = text.splitlines()[0] if text else ""
    return (
        f"{str(path)!r} is not a readable drat checkpoint (truncated or a different kind of "
        f"file): {type(exc).__name__}: {first}"
    )


# -- what `torch.load(weights_only=True)` accepts --------------------------------------------
# exact types (a subclass such as numpy.float64 or an Enum is refused), besides tensors
SAFE_LEAVES = (bool, int, float, complex, str, bytes, type(None), torch.Size, torch.dtype)
SAFE_CONTAINERS = (dict, collections.OrderedDict, list, tuple, set)
_ESCAPES = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def plain_text(text: str) -> str:
    """`text` without terminal escape codes (torch's messages carry bold markers)."""
    return _ESCAPES.sub("", text)


def unsafe_values(tree: Any, prefix: str) -> list[str]:
    """Paths (with their types) of the values in `tree` that a weights-only load refuses."""
    if isinstance(tree, torch.Tensor) or type(tree) in SAFE_LEAVES:
        return []
    if isinstance(tree, torch.device):
        return []
    if type(tree) not in SAFE_CONTAINERS:
        kind = type(tree)
        return [f"{prefix} is a {kind.__module__}.{kind.__qualname__}".replace("builtins.", "")]
    out: list[str] = []
    if isinstance(tree, Mapping):
        for key, value in tree.items():
            if not (isinstance(key, torch.Tensor) or type(key) in SAFE_LEAVES):
                out.append(f"{prefix} has a key {key!r} of type {type(key).__qualname__}")
            out.extend(unsafe_values(value, f"{prefix}[{key!r}]"))
    else:
        for i, value in enumerate(tree):
            out.extend(unsafe_values(value, f"{prefix}[{i}]"))
    return out


def weights_only_reason(exc: BaseException) -> str:
    """The line of torch's weights-only refusal that names the cause, without its advice
    to unpickle anyway (wrong for a file of unknown origin) and without escape codes."""
    text = plain_text(str(exc))
    found = re.search(r"WeightsUnpickler error:\s*(.*?)(?: was not an allowed global|\n|$)", text)
    if found:
        return found.group(1).strip().rstrip(".")
    advice = ("Weights only load failed", "Check the documentation", "Please file an issue")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    causes = [ln for ln in lines if not ln.startswith(advice)]
    if causes:
        return causes[0].rstrip(".")
    return lines[-1] if lines else type(exc).__name__


def weights_only_problem(state: Any, what: str) -> str | None:
    """Why `state` would not survive a checkpoint (`torch.save`, then `torch.load` with
    `weights_only=True`), naming the values at fault; None when it round-trips."""
    buf = io.BytesIO()
    try:
        torch.save(state, buf)
        buf.seek(0)
        torch.load(buf, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types; every one means the state is unfit
        found = unsafe_values(state, what)
        if found:
            more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
            return (
                f"{found[0]}{more}, which checkpoints cannot hold: they load with "
                "torch.load(weights_only=True), which takes tensors and plain Python values "
                "only (use torch.as_tensor(x) or x.tolist())"
            )
        return f"{what} does not survive torch.load(weights_only=True): {weights_only_reason(exc)}"
    return None


def save(path: str | Path, payload: dict[str, Any]) -> None:
    """Write `payload` to `path` atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "format_version": FORMAT_VERSION, **payload}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            out = _KeepsWriteErrors(fh)
            try:
                torch.save(data, cast(IO[bytes], out))
            except Exception:
                if out.error is not None:  # torch wraps a failed write in its own error
                    raise out.error from None
                raise
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class _KeepsWriteErrors:
    """A file's `write` and `flush` that remember the OSError a write raised (a full disk:
    ENOSPC), which torch's writer would otherwise report as its own RuntimeError."""

    def __init__(self, fh: Any) -> None:
        self.fh = fh
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            return self.fh.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.fh.flush()


def load(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint, turning every way a file can be wrong into one clear error."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist.")
    if path.is_dir():
        raise CheckpointError(
            f"{str(path)!r} is a folder; pass a checkpoint file such as "
            f"{str(path / 'checkpoints' / 'latest.pt')!r}."
        )
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of foreign files
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" in str(exc).lower():
            raise CheckpointError(_refused(path, exc)) from None
        raise CheckpointError(_unreadable(path, exc)) from None
    except Exception as exc:  # torch raises many types for a bad file; all mean the same here
        raise CheckpointError(_unreadable(path, exc)) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(
            f"{str(path)!r} is a torch file but not a drat checkpoint (no '{FORMAT}' marker)."
        )
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{str(path)!r} has checkpoint format version {version}; this drat reads version "
            f"{FORMAT_VERSION}."
        )
    return data


# -- validation ----------------------------------------------------------------------------
def require_entries(data: Mapping[str, Any], path: str | Path) -> None:
    """The top-level entries every checkpoint has, with the types they must have."""
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise CheckpointError(
            f"{str(path)!r} is a damaged drat checkpoint: it lacks "
            f"{', '.join(repr(k) for k in missing)} (every checkpoint holds "
            f"{', '.join(REQUIRED)}); use another checkpoint of the run, such as an "
            "iter_NNNNNN.pt snapshot beside it for evaluation."
        )
    it = data["iteration"]
    if isinstance(it, bool) or not isinstance(it, int) or it < 0:
        raise CheckpointError(
            f"{str(path)!r} is a damaged drat checkpoint: its 'iteration' is {it!r}, not a "
            "non-negative integer."
        )
    if not isinstance(data["config"], str):
        raise CheckpointError(
            f"{str(path)!r} is a damaged drat checkpoint: its 'config' is a "
            f"{type(data['config']).__name__}, not the run's YAML text."
        )
    for key in ("base",):
        if not isinstance(data[key], Mapping):
            raise CheckpointError(
                f"{str(path)!r} is a damaged drat checkpoint: its {key!r} entry is a "
                f"{type(data[key]).__name__}, not a state dict."
            )


def _items(tree: Any):
    if isinstance(tree, Mapping):
        return list(tree.items())
    if isinstance(tree, (list, tuple)):
        return list(enumerate(tree))
    return []


def nonfinite(tree: Any, prefix: str) -> list[str]:
    """Dotted paths of the floating tensors (and floats) in `tree` holding NaN or ±inf."""
    out: list[str] = []
    if isinstance(tree, torch.Tensor):
        if tree.is_floating_point() or tree.is_complex():
            if not bool(torch.isfinite(tree).all()):
                out.append(prefix)
        return out
    if isinstance(tree, float):
        return [] if math.isfinite(tree) else [prefix]
    for key, value in _items(tree):
        out.extend(nonfinite(value, f"{prefix}.{key}"))
    return out


# state entries added after format 2 whose loaders fill them in when a file lacks them
# (HFR's moves: the encoder buffers' pre-clear contents, the first movable episode)
OPTIONAL_SINCE_V2 = frozenset(
    {"before_clear_tasks", "before_clear_episodes", "before_clear_lengths", "first_movable"}
)


def mismatches(saved: Any, fresh: Any, prefix: str) -> list[str]:
    """How `saved` (from a file) fails to have the structure of `fresh` (a freshly built
    component's state): missing entries, and tensors of another dtype, rank or shape.

    A dimension of size 0 in the fresh tensor is one that grows with data (a buffer's
    filled length), so any saved size is accepted there. Entries only the file has, lists
    of another length, and the entries in OPTIONAL_SINCE_V2 a file may lack, are left to
    the component's own `load_state_dict`.
    """
    if isinstance(fresh, torch.Tensor):
        if not isinstance(saved, torch.Tensor):
            return [f"{prefix} is a {type(saved).__name__}, not a tensor"]
        if saved.dtype != fresh.dtype:
            return [f"{prefix} has dtype {saved.dtype}, this config builds {fresh.dtype}"]
        same = saved.dim() == fresh.dim() and all(
            f == 0 or s == f for s, f in zip(saved.shape, fresh.shape, strict=False)
        )
        if not same:
            return [
                f"{prefix} has shape {list(saved.shape)}, this config builds {list(fresh.shape)}"
            ]
        return []
    if isinstance(fresh, Mapping):
        if not isinstance(saved, Mapping):
            return [f"{prefix} is a {type(saved).__name__}, not a mapping"]
        out = []
        for key, value in fresh.items():
            if key not in saved:
                if key not in OPTIONAL_SINCE_V2:
                    out.append(f"{prefix}.{key} is missing")
            else:
                out.extend(mismatches(saved[key], value, f"{prefix}.{key}"))
        return out
    if isinstance(fresh, (list, tuple)) and isinstance(saved, (list, tuple)):
        if len(saved) != len(fresh):
            return []
        out = []
        for i, (s, f) in enumerate(zip(saved, fresh, strict=True)):
            out.extend(mismatches(s, f, f"{prefix}[{i}]"))
        return out
    return []


def summarise(problems: list[str], limit: int = 4) -> str:
    shown = "; ".join(problems[:limit])
    more = len(problems) - limit
    return shown + (f"; and {more} more" if more > 0 else "")
