"""The run lock of an output folder: one weakrect run at a time works in it (``preprocess`` in its
OUTPUT, ``train`` in its ``--out``); the kernel drops it when the process ends, however it ends."""

from __future__ import annotations

import datetime
import fcntl
import gc
import json
import logging
import os
import socket
import sys
from pathlib import Path

from ..errors import OutputBusyError

log = logging.getLogger("weakrect")

STATE_DIR = ".weakrect"  # kept across runs: the run lock (and preprocess's per-video records)
LOCK_FILE = "run.lock"
RUN_FILE = ".weakrect-run.json"  # a preprocess OUTPUT's: the fingerprint of the run that owns the folder
WORK_DIR = ".work"  # a preprocess OUTPUT's caches of a run in progress (features, video key frames)


class RunLock:
    """An exclusive ``flock`` on ``OUT/.weakrect/run.lock``, held by one run for as long as it works in
    OUT: until :meth:`release`, or until the object is garbage collected (the run's function returns),
    or the process ends (the kernel drops the lock of a killed process, so a crash never leaves OUT
    locked)."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self._fd = path, fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)  # closing the only descriptor of the open file releases the flock

    def __del__(self) -> None:
        self.release()


def _holder(path: Path) -> str:
    """Who holds a run lock, as its lock file says."""
    try:
        info = json.loads(path.read_text())
        return f"pid {info['pid']} on {info['host']}, started {info['started']}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a run that has not said who it is yet"


def acquire_lock(out: Path, option: str = "OUTPUT") -> RunLock:
    """Take OUT's run lock without waiting; OutputBusyError naming the other run when it is held
    (``option``: how the command line names OUT, for the message)."""
    path = out / STATE_DIR / LOCK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    for attempt in range(2):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            os.close(fd)
            # a run of this same process that ended in an exception may still be waiting for the garbage
            # collector to drop its lock: collect once and try again
            if attempt == 0 and f"pid {os.getpid()} on {socket.gethostname()}," in _holder(path):
                gc.collect()
                continue
            raise OutputBusyError(
                f"output {out} is in use by another weakrect run ({_holder(path)}); wait for it to finish, "
                f"or choose another {option}"
            ) from None
        except OSError as exc:  # a filesystem without flock (some network mounts): run, unguarded
            log.warning("cannot lock %s (%s): a second run into %s at once would not be stopped", path, exc, out)
            break
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": " ".join(sys.argv),
    }
    data = (json.dumps(info) + "\n").encode()
    os.ftruncate(fd, 0)  # written in place: the lock lives on this very file, it is never renamed over
    os.pwrite(fd, data, 0)
    return RunLock(path, fd)
