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
users and files a process we cannot inspect might use (see :func:`files_in_use`).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

__all__ = ["SHM_DIR", "fastdds_file_groups", "files_in_use", "remove_unused_fastdds_files"]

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


def files_in_use(shm_dir: Path = SHM_DIR, proc_dir: Path = Path("/proc")) -> set[str] | None:
    """Return the paths under ``shm_dir`` that a process maps or has open, or None without /proc.

    Processes whose ``maps`` or ``fd`` cannot be read (another user's, without the privilege) are
    skipped: they cannot write files that only their owner may write (Fast DDS creates them
    ``rw-r--r--``), so a file of ours that such a process uses is one it only reads.
    """
    if not proc_dir.is_dir():
        return None
    prefix = f"{Path(shm_dir)}/"
    used: set[str] = set()
    for entry in os.scandir(proc_dir):
        if not entry.name.isdigit():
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


def remove_unused_fastdds_files(
    shm_dir: Path = SHM_DIR, min_age_s: float = 10.0, proc_dir: Path = Path("/proc")
) -> list[Path]:
    """Remove the unused Fast DDS ports and segments in ``shm_dir``; return the removed files.

    A port or segment goes with all its files, and only when none of them is mapped or open by a
    process (:func:`files_in_use`), all are this user's and all are older than ``min_age_s``.
    Without ``/proc`` nothing is removed. Files that vanish or cannot be removed meanwhile are
    left out of the result.
    """
    used = files_in_use(shm_dir, proc_dir)
    if used is None:
        return []
    now = time.time()
    uid = os.getuid()
    removed: list[Path] = []
    for files in fastdds_file_groups(shm_dir).values():
        try:
            stats = [path.lstat() for path in files]
        except FileNotFoundError:
            continue
        if any(str(path) in used for path in files):
            continue
        if any(st.st_uid != uid or now - st.st_mtime < min_age_s for st in stats):
            continue
        for path in files:
            try:
                path.unlink()
            except OSError:
                continue
            removed.append(path)
    return removed
