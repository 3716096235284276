"""What the CLI shows, through rich: live progress bars with an ETA and coloured tables on a
terminal; plain text everywhere else (pipes, CI logs, CliRunner), with no control codes.

Every command prints through these helpers, so that the two modes are decided in one place:

* :func:`console` -- the console of stdout (results, tables) or stderr (progress, messages); it is
  a terminal console only when that stream is a terminal (``NO_COLOR`` and ``TERM=dumb`` are
  honoured there), else a plain one that writes lines unwrapped and without styles.
* :class:`ProgressDisplay` -- rich's live progress bars on a terminal; elsewhere one plain line per
  task at most every :data:`PLAIN_INTERVAL` seconds (or when asked), and nothing when disabled.
* :func:`status` -- a spinner while work without progress events runs, on a terminal only.
* :func:`print_fields` -- aligned ``key  value`` lines.
* :func:`table` / :func:`add_row` / :func:`print_table` -- a table with the first column left-aligned, the others
  right-aligned; ``-`` rules when plain.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any, TextIO

from rich import box
from rich.console import Console
from rich.file_proxy import FileProxy
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

PLAIN_WIDTH = 240  # plain output is not wrapped by the terminal; tables take their natural width up to this
PLAIN_INTERVAL = 10.0  # seconds between two plain progress lines of a task

# a heading rule, and a rule before a row that ends a section (the totals)
_TTY_BOX = box.Box("    \n    \n ── \n    \n ── \n ── \n    \n    \n")
_PLAIN_BOX = box.Box("    \n    \n -- \n    \n -- \n -- \n    \n    \n", ascii=True)

_consoles: dict[bool, Console] = {}


def _stream(err: bool) -> TextIO:
    stream = sys.stderr if err else sys.stdout
    # while a live display redirects the standard streams, write where it writes
    return stream.rich_proxied_file if isinstance(stream, FileProxy) else stream


def is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def console(err: bool = False) -> Console:
    """The console of stdout (``err=False``) or stderr, made for the stream as it is now."""
    stream = _stream(err)
    cached = _consoles.get(err)
    if cached is not None and cached.file is stream:
        return cached
    tty = is_terminal(stream)
    made = Console(
        file=stream,
        force_terminal=tty,
        force_interactive=tty,
        force_jupyter=False,
        color_system="auto" if tty else None,
        width=None if tty else PLAIN_WIDTH,
        markup=False,
        highlight=False,
        emoji=False,
        soft_wrap=not tty,
    )
    _consoles[err] = made
    return made


def echo(message: str = "", err: bool = False, style: str | None = None) -> None:
    """One line of text (never parsed as markup); ``style`` applies on a terminal only."""
    console(err).print(Text(message, style=style or ""))


def table(columns: Sequence[str], title: str | None = None) -> Table:
    """An empty table: the first column left-aligned, the others (numbers) right-aligned."""
    t = Table(box=_TTY_BOX, show_edge=False, pad_edge=False, title=title, title_justify="left", header_style="bold")
    for i, name in enumerate(columns):
        t.add_column(name, justify="left" if i == 0 else "right", no_wrap=i > 0)
    return t


def add_row(t: Table, values: Iterable[Any], end_section: bool = False, style: str | None = None) -> None:
    """A row of any values, shown as text (never markup); ``None`` shows as an empty cell."""
    t.add_row(*(Text("" if v is None else str(v)) for v in values), end_section=end_section, style=style)


def print_table(t: Table, err: bool = False) -> None:
    out = console(err)
    if not out.is_terminal:
        t.box = _PLAIN_BOX
        t.header_style = ""
        if t.title:
            t.title_style = ""
    out.print(t)


def print_fields(items: Iterable[tuple[str, Any]], err: bool = False) -> None:
    """``key  value`` lines, the values aligned."""
    items = list(items)
    width = max((len(k) for k, _ in items), default=0)
    out = console(err)
    for key, value in items:
        line = Text(f"{key:<{width}}  ", style="dim")
        line.append(str(value))
        out.print(line)


def hms(seconds: float | None) -> str:
    """``m:ss`` or ``h:mm:ss``; ``?`` when unknown."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


@contextlib.contextmanager
def status(text: str, enabled: bool = True) -> Iterator[None]:
    """A spinner with ``text`` on stderr while the block runs, on a terminal only (work without a
    progress callback: verifying, exporting)."""
    out = console(err=True)
    if not (enabled and out.is_terminal):
        yield
        return
    with out.status(Text(text)):
        yield


class _PlainTask:
    def __init__(self, description: str, total: float | None, completed: float, fields: dict[str, Any]) -> None:
        self.description, self.total, self.completed, self.fields = description, total, completed, fields
        self.start_completed = completed
        self.t0 = time.monotonic()
        self.last = self.t0

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        done = self.completed - self.start_completed
        rate = done / elapsed if elapsed > 0 else 0.0
        parts = [self.description]
        if self.total:
            parts.append(f"{self.completed:g}/{self.total:g} ({100.0 * self.completed / self.total:.0f}%)")
        elif self.completed:
            parts.append(f"{self.completed:g}")
        info = self.fields.get("info")
        if info:
            parts.append(str(info))
        parts.append(f"elapsed {hms(elapsed)}")
        if self.total and rate > 0:
            parts.append(f"eta {hms((self.total - self.completed) / rate)}")
        return "  ".join(parts)


class ProgressDisplay:
    """Progress bars on stderr: rich's live ones on a terminal, plain lines elsewhere, none when
    ``enabled`` is false. Use as a context manager, or call :meth:`start` and :meth:`stop` (both
    may be called more than once). Tasks are rich's: ``add_task``, ``update`` (``info=`` is the
    text after the counts), ``remove``."""

    def __init__(self, enabled: bool = True, unit: str = "", interval: float = PLAIN_INTERVAL) -> None:
        self.enabled = enabled
        self.interval = interval
        self.live: Progress | None = None
        self._plain: dict[int, _PlainTask] = {}
        self._next = 0
        out = console(err=True)
        if enabled and out.is_terminal:
            self.live = Progress(
                SpinnerColumn(finished_text=" "),
                TextColumn("{task.description}"),
                BarColumn(bar_width=30),
                MofNCompleteColumn(),
                TextColumn(unit),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                TextColumn("eta"),
                TimeRemainingColumn(),
                console=out,
                speed_estimate_period=120.0,
                refresh_per_second=5,
            )

    @property
    def is_live(self) -> bool:
        return self.live is not None

    def start(self) -> ProgressDisplay:
        if self.live is not None and not self.live.live.is_started:
            self.live.start()
        return self

    def stop(self) -> None:
        if self.live is not None and self.live.live.is_started:
            self.live.stop()

    def __enter__(self) -> ProgressDisplay:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def add_task(self, description: str, total: float | None = None, completed: float = 0, info: str = "") -> int:
        if self.live is not None:
            return int(self.live.add_task(description, total=total, completed=int(completed), info=info))
        self._next += 1
        self._plain[self._next] = _PlainTask(description, total, completed, {"info": info})
        return self._next

    def update(
        self,
        task: int,
        *,
        advance: float | None = None,
        completed: float | None = None,
        total: float | None = None,
        description: str | None = None,
        info: str | None = None,
        force: bool = False,
    ) -> None:
        """Change a task; a plain display writes its line when ``force`` or when ``interval`` has
        passed since the task's last line."""
        fields = {} if info is None else {"info": info}
        if self.live is not None:
            self.live.update(
                TaskID(task), advance=advance, completed=completed, total=total, description=description, **fields
            )
            return
        t = self._plain.get(task)
        if t is None:
            return
        if total is not None:
            t.total = total
        if completed is not None:
            t.completed = completed
        if advance is not None:
            t.completed += advance
        if description is not None:
            t.description = description
        t.fields.update(fields)
        now = time.monotonic()
        if self.enabled and (force or now - t.last >= self.interval):
            t.last = now
            echo(t.line(), err=True)

    def remove(self, task: int) -> None:
        if self.live is not None:
            self.live.remove_task(TaskID(task))
        else:
            self._plain.pop(task, None)

    def message(self, text: str) -> None:
        """A line on stderr, above the bars on a terminal."""
        if self.enabled:
            echo(text, err=True)


class StderrHandler(logging.StreamHandler):
    """A logging handler writing to ``sys.stderr`` as it is at each message, so that messages logged
    while a progress bar is live are printed above it (and reach CliRunner's captured stderr)."""

    def __init__(self) -> None:
        super().__init__()

    @property  # type: ignore[override]
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:  # StreamHandler sets it; the property always answers sys.stderr
        pass
