"""The list of files drat wrote into a run directory, so a restart removes exactly those.

`RUN_DIR/.drat-files` holds one relative path per line (files only; the folders drat
made are the parents of its files). Every writer of a run directory records what it
creates before it creates it (`record`), and the list is rewritten atomically, so a kill
at any moment leaves it listing at least every file drat made. A file the list does not
name is the user's: a restart never removes it, and refuses while it is there. The
module imports nothing heavy: `drat plot` records its PNGs without loading torch.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

MANIFEST = ".drat-files"


def _path(run_dir: Path) -> Path:
    return Path(run_dir) / MANIFEST


def recorded(run_dir: Path) -> set[str]:
    """The relative paths drat recorded writing into `run_dir` (empty: no list)."""
    try:
        text = _path(run_dir).read_text()
    except (OSError, UnicodeDecodeError):
        return set()
    return {line for line in text.splitlines() if line and not line.startswith("#")}


def is_run_dir(run_dir: Path) -> bool:
    return _path(run_dir).is_file()


def record(run_dir: Path, *paths: Path | str) -> None:
    """Add `paths` (absolute, or relative to `run_dir`) to the list, if they are new."""
    run_dir = Path(run_dir)
    rel = set()
    for p in paths:
        p = Path(p)
        rel.add(str(p.relative_to(run_dir)) if p.is_absolute() else str(p))
    have = recorded(run_dir)
    if rel <= have:
        return
    lines = ["# files drat wrote into this run directory (a restart removes only these)"]
    lines += sorted(have | rel)
    fd, tmp = tempfile.mkstemp(prefix=f"{MANIFEST}.", suffix=".tmp", dir=run_dir)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        os.replace(tmp, _path(run_dir))
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def record_if_run(run_dir: Path, *paths: Path | str) -> None:
    """`record`, where `run_dir` already has a list (outputs a command writes beside a
    run, such as `drat plot`'s PNGs and `drat eval`'s eval.json); silent when it cannot."""
    if is_run_dir(run_dir):
        try:
            record(run_dir, *paths)
        except OSError:
            pass
