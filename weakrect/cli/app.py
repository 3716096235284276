"""The `weakrect` command group: the one place that turns weakrect's typed errors into one clear
message and an exit code (0 success, 1 failure during work, 2 bad input or usage, 130 Ctrl-C, 143
SIGTERM, which stops as Ctrl-C does)."""

from __future__ import annotations

import errno
import logging
import signal
import sys
import threading
from typing import Any

import click

from .._version import __version__
from ..errors import Terminated, WeakrectError
from .ui import StderrHandler


class WeakrectGroup(click.Group):
    """Runs a command and maps weakrect's errors (and Ctrl-C) to a message and an exit code."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except WeakrectError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)
        except OSError as exc:  # the file system refused: a path that cannot be written, a full disk
            bad_path = exc.errno in _BAD_PATH_ERRNOS
            hint = None if bad_path else ctx.meta.get("failure_hint")  # a full disk: what was done is kept
            click.echo(f"error: {_os_error_text(exc)}" + (f" {hint}" if hint else ""), err=True)
            sys.exit(2 if bad_path else 1)
        except KeyboardInterrupt as exc:
            hint = ctx.meta.get("interrupt_hint")
            hint = hint() if callable(hint) else hint  # some hints depend on what the work left behind
            what = "terminated (SIGTERM)." if isinstance(exc, Terminated) else "interrupted."
            click.echo(f"\n{what}" + (f" {hint}" if hint else ""), err=True)
            sys.exit(143 if isinstance(exc, Terminated) else 130)
        finally:
            if threading.current_thread() is threading.main_thread():
                # the work is over: a SIGTERM during the interpreter's shutdown just ends it
                signal.signal(signal.SIGTERM, signal.SIG_DFL)


# a path the user gave that cannot be used as given (exit 2); any other OSError (a full disk, an I/O
# error) is a failure during work (exit 1)
_BAD_PATH_ERRNOS = {
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.EEXIST,
    errno.ENOENT,
    errno.ENAMETOOLONG,
    errno.ELOOP,
}


def _os_error_text(exc: OSError) -> str:
    """``strerror: path`` (and the second path of a rename), or the message itself (h5py's)."""
    if exc.strerror and exc.filename is not None:
        other = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        return f"{exc.strerror}: {exc.filename}{other}"
    return str(exc)


def _terminate(signum: int, frame: Any) -> None:
    raise Terminated


@click.group(cls=WeakrectGroup, context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(__version__, prog_name="weakrect")
@click.option("-v", "--verbose", is_flag=True, help="Show debug messages.")
def main(verbose: bool) -> None:
    """Weak rectification of handheld video for self-supervised depth training.

    \b
    preprocess  raw video folders -> sharded HDF5 dataset of rectified pairs
    inspect     verify a dataset, draw a contact sheet
    config      print a dataset's or a run's settings as TOML (for --config)
    stats       rotational vs translational flow, before and after rectification
    train/eval  a compact SC-Depth trainer on the shards, and depth evaluation
    export      write a dataset in the layout of the authors' SC-Depth trainer
    experiment  the reproducible synthetic training check
    synth       render a synthetic sequence with exact poses and depth
    """
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(levelname)s: %(message)s",
        handlers=[StderrHandler()],  # sys.stderr as it is at each message: above a live progress bar
    )
    # other libraries' INFO lines (dask's, torch's FakeTensor cache statistics at exit) are not ours
    for name in ("distributed", "torch"):
        logging.getLogger(name).setLevel(logging.WARNING)
    if threading.current_thread() is threading.main_thread():
        # SIGTERM stops as Ctrl-C does (training saves first), never with a native stack dump
        signal.signal(signal.SIGTERM, _terminate)
