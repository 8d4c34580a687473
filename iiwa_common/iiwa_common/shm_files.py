"""Fast DDS shared-memory files that no process uses, and their removal (no rclpy).

Fast DDS keeps its shared-memory ports (``fastrtps_port<N>``, with the lock files ``..._el`` /
``..._sl`` and the named mutex ``sem.fastrtps_port<N>_mutex``) and its writers' data segments
(``fastrtps_<16 hex>`` with ``..._el``) in ``/dev/shm``. A port is removed by the last process
that closes it; a process killed with SIGKILL never closes what it opened, so the ports and
segments it had open stay behind. A participant that later takes the same port number opens the
left-over port as it is, with the queue capacity and health-check timeout of the process that
created it, not its own: a recorder given deep ports (``stiffness_node/config``) gets a default
512-entry port instead and loses what a stall of its process overflows.

:func:`remove_unused_fastdds_files` removes the files that no process maps or holds open (read
from ``/proc``): nothing that runs can use them, so their removal cannot disturb a participant.
Files younger than ``min_age_s`` stay (a participant may be creating them), as do files of other
users and files a process we cannot inspect might use (see :func:`files_in_use`), and a port
whose named mutex another process holds: Fast DDS reopens a port only under that mutex, so the
check and the removal happen while it is held here (:class:`PortMutex`).
"""

from __future__ import annotations

import ctypes
import os
import re
import time
from pathlib import Path
from typing import Any, Container

__all__ = [
    "SHM_DIR",
    "PortMutex",
    "fastdds_file_groups",
    "files_in_use",
    "remove_unused_fastdds_files",
]

#: where Fast DDS keeps its shared memory on Linux
SHM_DIR = Path("/dev/shm")
#: a Fast DDS port or segment file, its lock files, and a port's named mutex (POSIX semaphore)
_FASTDDS_FILE = re.compile(r"^(?:sem\.)?(fastrtps_(?:port\d+|[0-9a-f]{16}))(?:_el|_sl|_mutex)?$")


def fastdds_file_groups(shm_dir: Path = SHM_DIR) -> dict[str, list[Path]]:
    """Return the Fast DDS files in ``shm_dir`` by port or segment (its files, e.g. lock files)."""
    groups: dict[str, list[Path]] = {}
    try:
        names = os.listdir(shm_dir)
    except FileNotFoundError:
        return groups
    for name in names:
        match = _FASTDDS_FILE.match(name)
        if match:
            groups.setdefault(match.group(1), []).append(Path(shm_dir) / name)
    return groups


def files_in_use(
    shm_dir: Path = SHM_DIR, proc_dir: Path = Path("/proc"), exclude_pid: int | None = None
) -> set[str] | None:
    """Return the paths under ``shm_dir`` that a process maps or has open, or None without /proc.

    ``exclude_pid``: a process not to count (this one, while it holds port mutexes).

    Processes whose ``maps`` or ``fd`` cannot be read (another user's, without the privilege) are
    skipped: they cannot write files that only their owner may write (Fast DDS creates them
    ``rw-r--r--``), so a file of ours that such a process uses is one it only reads.
    """
    if not proc_dir.is_dir():
        return None
    prefix = f"{Path(shm_dir)}/"
    used: set[str] = set()
    for entry in os.scandir(proc_dir):
        if not entry.name.isdigit() or entry.name == str(exclude_pid):
            continue
        try:
            with open(f"{entry.path}/maps", errors="replace") as maps:
                for line in maps:
                    start = line.find(prefix)
                    if start >= 0:
                        used.add(line[start:].rstrip("\n").removesuffix(" (deleted)"))
            with os.scandir(f"{entry.path}/fd") as fds:
                for fd in fds:
                    target = os.readlink(fd.path)
                    if target.startswith(prefix):
                        used.add(target)
        except OSError:  # the process exited, or is not ours to inspect
            continue
    return used


class PortMutex:
    """A Fast DDS port's named mutex (the POSIX semaphore ``sem.<port>_mutex``), taken if free.

    Fast DDS opens or creates a port only while it holds this mutex, so while it is held here no
    participant can be reopening the port: the check that no process uses the port and its
    removal happen in between. ``held`` is false when the mutex is busy or cannot be opened.
    """

    _libc: Any = None

    def __init__(self, port: str) -> None:
        libc = PortMutex._load()
        self._sem = libc.sem_open(f"/{port}_mutex".encode(), 0, 0, 0)
        self.held = bool(self._sem) and libc.sem_trywait(self._sem) == 0

    @classmethod
    def _load(cls) -> Any:
        if cls._libc is None:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.sem_open.restype = ctypes.c_void_p
            libc.sem_open.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_uint, ctypes.c_uint]
            for name in ("sem_trywait", "sem_post", "sem_close"):
                getattr(libc, name).argtypes = [ctypes.c_void_p]
            cls._libc = libc
        return cls._libc

    def release(self) -> None:
        """Give the mutex back (if held) and close it."""
        if self._sem:
            if self.held:
                self._libc.sem_post(self._sem)
            self._libc.sem_close(self._sem)
            self._sem = None
            self.held = False


def remove_unused_fastdds_files(
    shm_dir: Path = SHM_DIR,
    min_age_s: float = 10.0,
    proc_dir: Path = Path("/proc"),
    only: Container[str] | None = None,
) -> list[Path]:
    """Remove the unused Fast DDS ports and segments in ``shm_dir``; return the removed files.

    A port or segment goes with its files, and only when none of them is mapped or open by another
    process (:func:`files_in_use`), all are this user's and all are older than ``min_age_s``. A
    port's named mutex stays (another process may be about to take it); in the system's
    ``/dev/shm`` a port with a named mutex goes only while that mutex is held here
    (:class:`PortMutex`): a participant reopening the port meanwhile keeps it. Without
    ``/proc`` nothing is removed. ``only``: the ports and segments to consider (by their names
    ``fastrtps_port<N>``, ``fastrtps_<hex>``; None: all). Files that vanish or cannot be removed
    meanwhile are left out of the result.
    """
    if not proc_dir.is_dir():
        return []
    now = time.time()
    uid = os.getuid()
    candidates: dict[str, list[Path]] = {}
    for key, files in fastdds_file_groups(shm_dir).items():
        if only is not None and key not in only:
            continue
        try:
            stats = [path.lstat() for path in files]
        except FileNotFoundError:
            continue
        if all(st.st_uid == uid and now - st.st_mtime >= min_age_s for st in stats):
            candidates[key] = files
    mutexes = []
    system_shm = Path(shm_dir).resolve() == SHM_DIR.resolve()
    try:
        for key, files in list(candidates.items()):
            if system_shm and any(path.name.startswith("sem.") for path in files):
                mutex = PortMutex(key)
                mutexes.append(mutex)
                if not mutex.held:
                    del candidates[key]  # a participant is opening it
        # after the mutexes: a port opened before is in use now. A mutex is mapped only while it
        # is held or taken, which the mutex itself tells; it stays (others may be opening it).
        used = files_in_use(shm_dir, proc_dir, exclude_pid=os.getpid())
        removed: list[Path] = []
        for files in candidates.values():
            files = [path for path in files if not path.name.startswith("sem.")]
            if used is None or any(str(path) in used for path in files):
                continue
            for path in files:
                try:
                    path.unlink()
                except OSError:
                    continue
                removed.append(path)
        return removed
    finally:
        for mutex in mutexes:
            mutex.release()
