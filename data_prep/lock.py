"""An advisory lock on a prep output folder, so that two runs into one `--out` never
interleave.

A run that writes shards (assembles) holds the lock exclusively for its whole run;
array-job slices (--task-index, staging only) hold it shared, so the slices of one
array run side by side but never next to an assembling run. The lock is flock(2) on
OUT/.prep.lock: the kernel drops it when the process dies (kill -9 included), so a
crashed run never leaves a stale lock behind. Linux emulates flock on NFS with POSIX
byte-range locks; a filesystem without locking support (some Lustre mounts) or a
platform without fcntl gets a warning and an unprotected run. amm_lightning.encode_latents
takes the same lock on its output folder; the holder note names the tool that holds it.
"""

from __future__ import annotations

import errno
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

try:
    import fcntl
except ImportError:  # not POSIX (Windows): runs are not protected, said once per run
    fcntl = None

LOCK_NAME = ".prep.lock"
POLL_SECONDS = 0.2
_BUSY = (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK)


class OutputBusy(RuntimeError):
    """Another run (data_prep, encode_latents) holds the output folder and the wait timed out."""


@contextmanager
def output_lock(out_dir: str | Path, exclusive: bool = True, timeout: float | None = None,
                log: Callable[[str], None] | None = None, tool: str = "data_prep") -> Iterator[None]:
    """Hold OUT/.prep.lock for the block. Waits for another holder (forever when
    timeout is None, else up to timeout seconds, 0 = do not wait) and then raises
    OutputBusy naming the holder. ``tool`` names this run in the holder note."""
    path = Path(out_dir) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    named = False
    try:
        if _acquire(fd, path, exclusive, timeout, log) and exclusive:
            # who holds it, for the message another run prints while it waits
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{tool}: pid {os.getpid()} on {socket.gethostname()} since "
                          f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
            named = True
        yield
    finally:
        if named:
            os.ftruncate(fd, 0)
        os.close(fd)  # releases the lock


def _acquire(fd: int, path: Path, exclusive: bool, timeout: float | None,
             log: Callable[[str], None] | None) -> bool:
    """True when locked, False when the filesystem cannot lock (warned)."""
    if fcntl is None:
        if log:
            log(f"warning: no file locking on this platform: {path.parent} is not protected "
                f"against another run into the same folder")
        return False
    mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
    deadline = None if timeout is None else time.monotonic() + max(0.0, float(timeout))
    waiting = False
    while True:
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
            if waiting and log:
                log(f"got the lock on {path}")
            return True
        except OSError as e:
            if e.errno not in _BUSY:
                if log:
                    log(f"warning: cannot lock {path} ({e.strerror}): this run is not "
                        f"protected against another run into the same folder")
                return False
        tool, holder = _holder(path)
        if deadline is not None and time.monotonic() >= deadline:
            raise OutputBusy(f"{path.parent}: another {tool} run is using this output folder "
                             f"({holder}); wait for it to finish or choose another --out")
        if not waiting and log:
            log(f"waiting for another {tool} run to finish with {path.parent} ({holder})")
        waiting = True
        time.sleep(POLL_SECONDS)


def _holder(path: Path) -> tuple[str, str]:
    """(tool, "held by ...") from the holder note "<tool>: pid N on HOST since T"."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        text = ""
    tool, sep, rest = text.partition(": ")
    if not sep or " " in tool:  # a note without the tool (an older data_prep)
        tool, rest = "data_prep", text
    return tool, (f"held by {rest}" if rest else "held by array-job slices")
