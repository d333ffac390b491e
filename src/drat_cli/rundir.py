"""Run directories: what `drat train` may do with one, decided before anything is written.

A run directory holds `config.yaml`, `metadata.json`, `progress.csv`, `checkpoints/`
(`latest.pt` with everything a resume needs, `iter_NNNNNN.pt` weight snapshots), `tb/`,
`plots/` and, while a process uses it, `.drat.lock` (see `drat_cli.runlock`).

The policy (docs/running.md describes it for users):

- a new run goes into a directory that does not exist or is empty;
- `--resume DIR` continues from `checkpoints/latest.pt` when there is one, after checking
  that `config.yaml` still describes the run the checkpoint was trained with: only keys
  that cannot change the numbers (`RESUMABLE_KEYS`) may differ, or be overridden;
- `--resume DIR` on a run that stopped before its first checkpoint starts it again from
  iteration 0 with its `config.yaml` (the same numbers as a run that never stopped);
- a directory whose checkpoint is missing although later iterations were recorded is
  damaged and left alone.

Every refusal is a `RunError`, `ConfigError` or `CheckpointError` raised before any file
of the directory changes.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from drat_cli import checkpoint, manifest
from drat_cli.compose import _merge, load_resolved, parse_overrides
from drat_cli.config import ConfigError, read_text_file
from drat_cli.config import to_yaml as config_yaml
from drat_cli.runlock import LOCK_FILE

LATEST = "latest.pt"
CHECKPOINTS = "checkpoints"
SNAPSHOT = re.compile(r"^iter_(\d+)\.pt$")
# keys a resume may change: they decide how long the run goes on, when it evaluates (on
# its own random stream, paper Sec. 6 protocol) and what it keeps, never a training number
RESUMABLE_KEYS = ("run.iterations", "run.eval_every", "run.checkpoint_every", "run.tensorboard")
# what makes a directory a run, kept by a restart (metadata.json is written anew)
RUN_IDENTITY = ("config.yaml", "metadata.json")
# the temporary files of drat's own atomic writes (checkpoint.save, write_text_atomic,
# manifest.record: `.NAME.XXXXXXXX.tmp`) and of ProgressCSV's rewrites
TEMP_FILE = re.compile(
    r"^(\.(config\.yaml|metadata\.json|latest\.pt|iter_\d+\.pt|drat-files)\.[^./]+\.tmp"
    r"|progress\.csv\.tmp)$"
)


class RunError(Exception):
    """A run directory that cannot be used as asked (exists already, damaged, unwritable...)."""


def write_text_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file and a rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _contents(run_dir: Path) -> list[Path]:
    return [p for p in run_dir.iterdir() if p.name != LOCK_FILE]


def _os_problem(exc: OSError, path: Path) -> str:
    return f"{exc.strerror or type(exc).__name__}: {exc.filename or path}"


def load_checkpoint(path: Path, quiet: bool = False) -> tuple[dict[str, Any], DictConfig]:
    """A checkpoint with its required entries checked, and the config embedded in it;
    every way either can be wrong is a CheckpointError. `quiet`: no notice when that config
    is an older drat's (a resume has said so of the run's config.yaml already)."""
    payload = checkpoint.load(path)
    checkpoint.require_entries(payload, path)
    try:
        cfg = load_resolved(payload["config"], f"{path} (its embedded config)", quiet=quiet)
    except ConfigError as exc:
        raise checkpoint.CheckpointError(str(exc)) from None
    return payload, cfg


# -- a new run -------------------------------------------------------------------------
def check_new_run_dir(run_dir: Path) -> None:
    """Refuse, without writing, a directory a new run cannot be created in."""
    if run_dir.exists() or run_dir.is_symlink():
        if not run_dir.is_dir():
            raise RunError(f"--run-dir {str(run_dir)!r} is a file, not a directory.")
        if _contents(run_dir):
            raise RunError(existing_run_message(run_dir))
        if not os.access(run_dir, os.W_OK | os.X_OK):
            raise RunError(f"run directory {str(run_dir)!r} is not writable.")
        return
    ancestor = run_dir.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise RunError(
            f"cannot create run directory {str(run_dir)!r}: {str(ancestor)!r} is a file, "
            "not a directory."
        )
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise RunError(
            f"cannot create run directory {str(run_dir)!r}: {str(ancestor)!r} is not writable."
        )


def existing_run_message(run_dir: Path) -> str:
    if (run_dir / "config.yaml").is_file():
        how = (
            f"continue it with `drat train --resume {run_dir}` (a run that stopped before its "
            "first checkpoint starts again from iteration 0)"
        )
    else:
        how = "it is not a drat run directory"
    return (
        f"run directory {str(run_dir)!r} already exists and is not empty; choose another "
        f"--run-dir, or {how}."
    )


def create_run_dir(run_dir: Path) -> None:
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(
            f"cannot create run directory {str(run_dir)!r} ({_os_problem(exc, run_dir)})."
        ) from None


def write_new_run(run_dir: Path, cfg: DictConfig, metadata: dict[str, Any]) -> None:
    """config.yaml first (it is what makes a directory a run), then the rest. Call with the
    directory's lock held."""
    if _contents(run_dir):  # another process got here between the check and the lock
        raise RunError(existing_run_message(run_dir))
    try:
        manifest.record(run_dir, *RUN_IDENTITY)
        write_text_atomic(run_dir / "config.yaml", config_yaml(cfg))
        write_text_atomic(run_dir / "metadata.json", json.dumps(metadata, indent=2) + "\n")
        (run_dir / CHECKPOINTS).mkdir(exist_ok=True)
    except OSError as exc:
        raise RunError(
            f"cannot write the run directory {str(run_dir)!r} ({_os_problem(exc, run_dir)})."
        ) from None


# -- resuming --------------------------------------------------------------------------
def load_run_config(run_dir: Path) -> DictConfig:
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"--resume {str(run_dir)!r} is a file, not a run directory.")
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise RunError(f"{str(run_dir)!r} is not a drat run directory (no config.yaml).")
    return load_resolved(read_text_file(path, "run config"), str(path))


def flat(cfg: DictConfig) -> dict[str, Any]:
    out: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{prefix}.{key}" if prefix else str(key))
        else:
            out[prefix] = node

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return out


def config_changes(old: DictConfig, new: DictConfig) -> list[tuple[str, Any, Any]]:
    """(key, old value, new value) of every key whose value differs, sorted by key."""
    a, b = flat(old), flat(new)
    missing = object()
    return [
        (key, a.get(key, missing), b.get(key, missing))
        for key in sorted(set(a) | set(b))
        if a.get(key, missing) != b.get(key, missing)
    ]


def check_resume_overrides(overrides: list[str]) -> DictConfig | None:
    if not overrides:
        return None
    layer = parse_overrides(list(overrides))
    for override in overrides:
        key = override.split("=", 1)[0].strip()
        if key not in RESUMABLE_KEYS:
            raise ConfigError(
                f"override {override!r} would change the numbers of a run being resumed; "
                f"only these run.* keys may change on --resume: {', '.join(RESUMABLE_KEYS)}. "
                "Start a new run to change anything else."
            )
    return layer


def snapshots(run_dir: Path) -> list[tuple[int, Path]]:
    folder = run_dir / CHECKPOINTS
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = SNAPSHOT.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def recorded_iterations(run_dir: Path) -> list[int]:
    path = run_dir / "progress.csv"
    if not path.is_file():
        return []
    import csv

    try:
        with path.open(newline="") as fh:
            return [int(float(r["iteration"])) for r in csv.DictReader(fh)]
    except (ValueError, KeyError, TypeError, OSError, UnicodeDecodeError, csv.Error):
        raise RunError(
            f"{str(path)!r} is damaged (not a drat progress table); the run directory is "
            "left as it is."
        ) from None


@dataclass
class ResumePlan:
    cfg: DictConfig  # what the run goes on with: config.yaml and the overrides
    payload: dict[str, Any] | None  # checkpoints/latest.pt, or None: start at iteration 0
    done: int  # iterations finished and checkpointed
    rewrite_config: bool  # the overrides changed config.yaml

    @property
    def finished(self) -> bool:
        return self.done >= int(self.cfg.run.iterations)


def plan_resume(run_dir: Path, overrides: list[str]) -> ResumePlan:
    """Everything `--resume` decides, from the files alone; writes nothing. Call with the
    directory's lock held."""
    layer = check_resume_overrides(overrides)
    cfg = load_run_config(run_dir)
    latest = run_dir / CHECKPOINTS / LATEST
    payload = None
    done = 0
    if latest.is_file():
        payload, saved = load_checkpoint(latest, quiet=True)
        refuse_other_plugins(run_dir, latest, saved, cfg)
        changed = [c for c in config_changes(saved, cfg) if c[0] not in RESUMABLE_KEYS]
        if changed:
            shown = "; ".join(
                f"{k}: {_show(a)} in the checkpoint, {_show(b)} in config.yaml"
                for k, a, b in changed
            )
            raise RunError(
                f"{str(run_dir / 'config.yaml')!r} no longer describes the run its checkpoint "
                f"was trained with ({shown}). --resume continues a run exactly, "
                f"so only {', '.join(RESUMABLE_KEYS)} may differ; restore these values, or "
                "start a new run with the new ones."
            )
        done = int(payload["iteration"]) + 1
    else:
        check_restartable(run_dir, latest)
    new = _merge(cfg, layer, "the command-line overrides") if layer is not None else cfg
    if layer is not None:
        from drat_cli.ranges import check_ranges

        check_ranges(new, "the command-line overrides")
    total = int(new.run.iterations)
    if total < done:
        raise RunError(
            f"{str(run_dir)!r} has already done {done} iterations, more than "
            f"run.iterations={total}; nothing was changed. Give run.iterations={done + 1} or "
            "more to continue it."
        )
    return ResumePlan(new, payload, done, rewrite_config=layer is not None and new != cfg)


def refuse_other_plugins(run_dir: Path, latest: Path, saved: DictConfig, cfg: DictConfig) -> None:
    """One line when the checkpoint is another family's, base's, relabeler's or target's
    than config.yaml's (their whole config diff says nothing more useful)."""
    differ = [
        f"{what} {saved[section].name!r} (config.yaml: {cfg[section].name!r})"
        for section, what in (
            ("env", "family"),
            ("base", "base"),
            ("relabel", "relabeler"),
            ("target", "value target"),
        )
        if str(saved[section].name) != str(cfg[section].name)
    ]
    if differ:
        raise RunError(
            f"{str(latest)!r} was written by another kind of run than "
            f"{str(run_dir / 'config.yaml')!r} describes: its {', '.join(differ)}; --resume "
            "continues a run with its own checkpoint, so put the two of one run together."
        )


def _show(value: Any) -> str:
    return "(absent)" if type(value) is object else repr(value)


def check_restartable(run_dir: Path, latest: Path) -> None:
    """A run with no latest.pt may start again only if nothing after iteration 0 exists
    and every file in it is one drat recorded writing (drat_cli.manifest): otherwise its
    files are someone's results, and are never deleted."""
    later = [p.name for k, p in snapshots(run_dir) if k > 0]
    rows = [i for i in recorded_iterations(run_dir) if i > 0]
    if later or rows:
        what = ", ".join(later) if later else f"progress.csv rows up to iteration {max(rows)}"
        raise RunError(
            f"{str(run_dir)!r} has no checkpoint to resume from ({latest} is missing) although "
            f"later iterations were recorded ({what}); the directory looks damaged, so drat "
            "leaves it as it is. Evaluate its snapshots with `drat eval`, or start a new run."
        )
    foreign = unrecorded_files(run_dir)
    if foreign:
        shown = ", ".join(foreign[:8]) + (
            f" and {len(foreign) - 8} more" if len(foreign) > 8 else ""
        )
        raise RunError(
            f"{str(run_dir)!r} stopped before its first checkpoint, and a restart from "
            f"iteration 0 removes what the run wrote; but it also holds files drat did not "
            f"write ({shown}), so drat leaves the directory as it is. Move those files out of "
            "it and run the command again, or start a new run in another directory."
        )


def unrecorded_files(run_dir: Path) -> list[str]:
    """Files under `run_dir` (relative paths, sorted) that no drat command recorded writing:
    not in its manifest, not its lock, config.yaml or metadata.json, not a temporary file of
    drat's own atomic writes."""
    mine = manifest.recorded(run_dir) | set(RUN_IDENTITY) | {LOCK_FILE, manifest.MANIFEST}
    out = []
    for p in sorted(run_dir.rglob("*")):
        if p.is_dir() and not p.is_symlink():
            continue
        rel = str(p.relative_to(run_dir))
        if rel not in mine and not TEMP_FILE.match(p.name):
            out.append(rel)
    return out


def remove_stale_temp_files(run_dir: Path) -> list[Path]:
    """Temporary files of writes a killed process never finished (call with the lock); only
    names drat's own writes use (TEMP_FILE), never a user's file."""
    gone = []
    for folder in (run_dir, run_dir / CHECKPOINTS):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.is_file() and TEMP_FILE.match(p.name):
                p.unlink()
                gone.append(p)
    return gone


def reset_for_restart(run_dir: Path, metadata: dict[str, Any]) -> None:
    """Remove exactly what a run that stopped before its first checkpoint had written (its
    manifest's files, never config.yaml; check_restartable has refused any other file),
    then the folders those files leave empty, and record the new start."""
    keep = set(RUN_IDENTITY)
    folders: set[Path] = set()
    for rel in sorted(manifest.recorded(run_dir) - keep):
        p = run_dir / rel
        if p.is_file() or p.is_symlink():
            p.unlink()
        folders.update(q for q in p.parents if run_dir in q.parents)
    for folder in sorted(folders, key=lambda q: len(q.parts), reverse=True):
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
    (run_dir / CHECKPOINTS).mkdir(exist_ok=True)
    write_text_atomic(run_dir / "metadata.json", json.dumps(metadata, indent=2) + "\n")
