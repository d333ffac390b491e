"""Run logs: progress.csv (one row per iteration), optional TensorBoard, a rich live display."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

TIMING_PREFIX = "time/"


class ProgressCSV:
    """Append-only CSV whose columns are fixed by the first row.

    On resume, rows of iterations after the checkpoint are dropped first, so a crash
    between writing a row and writing its checkpoint never duplicates an iteration.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.columns: list[str] | None = None
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as fh:
                header = next(csv.reader(fh), None)
            self.columns = header

    def truncate_after(self, iteration: int) -> None:
        if not self.path.exists():
            return
        with self.path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        kept = [r for r in rows if int(r["iteration"]) <= iteration]
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.columns or [])
            writer.writeheader()
            writer.writerows(kept)
        tmp.replace(self.path)

    def append(self, row: dict[str, Any]) -> None:
        new = self.columns is None
        if new:
            self.columns = list(row)
        assert self.columns is not None
        extra = [k for k in row if k not in self.columns]
        if extra:  # a metric that appears later: rewrite with the wider header
            with self.path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
            self.columns = self.columns + extra
            with self.path.open("w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=self.columns)
                writer.writeheader()
                writer.writerows(rows)
            new = False
        with self.path.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.columns)
            if new:
                writer.writeheader()
            writer.writerow({k: _fmt(row.get(k, "")) for k in self.columns})


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return repr(value)
    return value


def read_progress(path: Path) -> list[dict[str, float]]:
    with Path(path).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for r in rows:
        out.append({k: (float(v) if v not in ("", None) else math.nan) for k, v in r.items()})
    return out


class TensorBoardLog:
    """Scalars to TensorBoard when the `tb` extra is installed (silently off otherwise)."""

    def __init__(self, folder: Path, enabled: bool, console: Console) -> None:
        self.writer = None
        self.files: list[Path] = []  # the event files this writer created
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            console.print(
                "[yellow]run.tensorboard is on but tensorboard is not installed "
                "(pip install 'drat-cli[tb]'); writing progress.csv only.[/]"
            )
            return
        before = set(folder.iterdir()) if folder.is_dir() else set()
        self.writer = SummaryWriter(str(folder))
        self.files = sorted(p for p in folder.iterdir() if p not in before)

    def log(self, row: dict[str, Any], step: int) -> None:
        if self.writer is None:
            return
        for key, value in row.items():
            if isinstance(value, (int, float)) and key not in ("iteration",):
                self.writer.add_scalar(key, value, step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


SHOWN = ("eval/return_test", "eval/return_train")


class LiveDisplay:
    """Iteration, env steps, latest returns, what the base declares and ETA, refreshed once
    per iteration."""

    def __init__(
        self,
        console: Console,
        total: int,
        start: int,
        quiet: bool,
        title: str,
        shown: tuple[str, ...] | None = None,
    ) -> None:
        """`shown`: the keys a base declares for the display (`Base.display`), shown after
        the returns."""
        self.shown = (*SHOWN, *(shown or ()))
        self.console = console
        self.total = total
        self.start_iter = start
        self.quiet = quiet
        self.title = title
        self.t0 = time.perf_counter()
        self.live: Live | None = None
        self.phase = "starting"
        self.last: dict[str, Any] = {}

    def __enter__(self) -> LiveDisplay:
        # a live table only on a terminal; to a log file or CI, `update` prints plain lines
        if not self.quiet and self.console.is_terminal:
            self.live = Live(
                self._render(), console=self.console, refresh_per_second=4, transient=False
            )
            self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def status(self, phase: str) -> None:
        self.phase = phase
        if self.live is not None:
            self.live.update(self._render())

    def update(self, row: dict[str, Any]) -> None:
        self.last = row
        self.phase = "training"
        if self.live is not None:
            self.live.update(self._render())
        elif not self.quiet:
            self.console.print(self.plain_line(row), markup=False, highlight=False, soft_wrap=True)

    def plain_line(self, row: dict[str, Any]) -> str:
        """One line per iteration for output that is not a terminal."""
        done = int(row.get("iteration", self.start_iter - 1)) + 1
        elapsed = time.perf_counter() - self.t0
        finished = done - self.start_iter
        eta = f"{(self.total - done) * elapsed / finished:,.0f} s" if finished > 0 else "?"
        parts = [f"iteration {done}/{self.total}", f"env steps {int(row.get('env_steps', 0)):,}"]
        for key, label in (
            ("eval/return_test", "test return"),
            ("eval/return_train", "train return"),
        ):
            value = row.get(key)
            if isinstance(value, float) and math.isfinite(value):
                parts.append(f"{label} {value:.4g}")
        iteration_s = row.get("time/iteration_s")
        if isinstance(iteration_s, float):
            parts.append(f"{iteration_s:.1f} s")
        parts.append(f"ETA {eta}")
        return " · ".join(parts)

    def _render(self) -> Table:
        table = Table(title=self.title, show_header=False, expand=False)
        table.add_column("what", style="bold")
        table.add_column("value")
        done = int(self.last.get("iteration", self.start_iter - 1)) + 1
        elapsed = time.perf_counter() - self.t0
        finished = done - self.start_iter
        eta = "?"
        if finished > 0:
            remaining = (self.total - done) * elapsed / finished
            eta = f"{remaining:,.0f} s"
        bar_width = 30
        frac = done / max(self.total, 1)
        bar = "█" * int(frac * bar_width) + "░" * (bar_width - int(frac * bar_width))
        table.add_row("iteration", f"{bar} {done}/{self.total}  ({self.phase})")
        table.add_row("env steps", f"{int(self.last.get('env_steps', 0)):,}")
        for key in self.shown:
            value = self.last.get(key)
            if isinstance(value, float) and not math.isnan(value):
                table.add_row(key, f"{value:.4g}")
        table.add_row("elapsed / ETA", f"{elapsed:,.0f} s / {eta}")
        return table
