"""Fast DDS shared-memory files that no process uses are removed, whole; used, young ones stay.

Against the real ``/proc``: a child process maps one port's file and holds another port's lock
file open, as a live participant does.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from iiwa_common.shm_files import (
    SHM_DIR,
    PortMutex,
    fastdds_file_groups,
    files_in_use,
    remove_unused_fastdds_files,
)

#: a port and a writer's segment, each with the files Fast DDS makes for it
PORT_FILES = ("fastrtps_port{n}", "fastrtps_port{n}_el", "sem.fastrtps_port{n}_mutex")
SEGMENT_FILES = ("fastrtps_{hex}", "fastrtps_{hex}_el")

HOLDER = r"""
import mmap, sys, time
mapped, opened = sys.argv[1], sys.argv[2]
with open(mapped, "r+b") as f:
    view = mmap.mmap(f.fileno(), 0)  # stays mapped after the file is closed
lock = open(opened, "ab")
print("holding", flush=True)
sys.stdin.read()
"""


def make_files(folder: Path, names: list[str], age_s: float) -> list[Path]:
    paths = []
    for name in names:
        path = folder / name
        path.write_bytes(b"\0" * 4096)
        os.utime(path, (time.time() - age_s,) * 2)
        paths.append(path)
    return paths


def port(folder: Path, n: int, age_s: float = 60.0) -> list[Path]:
    return make_files(folder, [f.format(n=n) for f in PORT_FILES], age_s)


def segment(folder: Path, hex16: str, age_s: float = 60.0) -> list[Path]:
    return make_files(folder, [f.format(hex=hex16) for f in SEGMENT_FILES], age_s)


@pytest.fixture
def holder(tmp_path):
    """Start a process that maps one file and keeps another open: ``holder(mapped, opened)``."""
    processes = []

    def start(mapped: Path, opened: Path) -> subprocess.Popen:
        process = subprocess.Popen(
            [sys.executable, "-c", HOLDER, str(mapped), str(opened)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        processes.append(process)
        assert process.stdout.readline().strip() == "holding"
        return process

    yield start
    for process in processes:
        process.stdin.close()
        process.wait(timeout=10)


def test_groups_a_port_with_its_lock_and_mutex_and_a_segment_with_its_lock(tmp_path):
    files = port(tmp_path, 7003) + segment(tmp_path, "0123456789abcdef")
    (tmp_path / "fastrtps_port7003.txt").write_text("not Fast DDS's")
    (tmp_path / "other_segment").write_text("")
    groups = fastdds_file_groups(tmp_path)
    assert {key: sorted(paths) for key, paths in groups.items()} == {
        "fastrtps_port7003": sorted(files[:3]),
        "fastrtps_0123456789abcdef": sorted(files[3:]),
    }


def test_only_files_no_process_uses_and_old_enough_are_removed(tmp_path, holder):
    unused_port = port(tmp_path, 7002)
    unused_segment = segment(tmp_path, "00333ca6ecb1c8d7")
    mapped_port = port(tmp_path, 7003)  # its port file mapped by a live process
    open_port = port(tmp_path, 7004)  # its lock file held open by a live process
    young_port = port(tmp_path, 7005, age_s=1.0)  # perhaps being created right now
    bystander = make_files(tmp_path, ["fastrtps_port7006.log", "my_data"], age_s=60.0)
    holder(mapped_port[0], open_port[1])

    in_use = files_in_use(tmp_path)
    assert in_use is not None
    assert {str(mapped_port[0]), str(open_port[1])} <= in_use
    assert not {str(p) for p in unused_port + unused_segment} & in_use

    removed = remove_unused_fastdds_files(tmp_path, min_age_s=10.0)
    # an unused port's named mutex stays: another process may be about to take it
    assert sorted(removed) == sorted(unused_port[:2] + unused_segment)
    assert not any(path.exists() for path in removed) and unused_port[2].exists()
    # a used port keeps all its files, also those no process has open
    for path in mapped_port + open_port + young_port + bystander:
        assert path.exists(), path


def test_files_a_process_used_are_removed_once_it_has_exited(tmp_path, holder):
    files = port(tmp_path, 7010)
    process = holder(files[0], files[1])
    assert remove_unused_fastdds_files(tmp_path, min_age_s=0.0) == []
    process.stdin.close()
    process.wait(timeout=10)
    assert sorted(remove_unused_fastdds_files(tmp_path, min_age_s=0.0)) == sorted(files[:2])


def test_without_proc_nothing_is_removed(tmp_path):
    files = port(tmp_path, 7020)
    no_proc = tmp_path / "no_proc"
    assert files_in_use(tmp_path, proc_dir=no_proc) is None
    assert remove_unused_fastdds_files(tmp_path, min_age_s=0.0, proc_dir=no_proc) == []
    assert all(path.exists() for path in files)


def test_a_missing_folder_has_no_files(tmp_path):
    assert fastdds_file_groups(tmp_path / "absent") == {}
    assert remove_unused_fastdds_files(tmp_path / "absent") == []


# ----------------------------------------------------- a port's named mutex, in the real /dev/shm
#: no port of a participant has this number (ports are 16-bit): the test's own
TEST_PORT = "fastrtps_port99999"

MUTEX_HOLDER = r"""
import ctypes, sys
libc = ctypes.CDLL(None, use_errno=True)
libc.sem_open.restype = ctypes.c_void_p
libc.sem_open.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_uint, ctypes.c_uint]
libc.sem_wait.argtypes = [ctypes.c_void_p]
libc.sem_post.argtypes = [ctypes.c_void_p]
sem = libc.sem_open(sys.argv[1].encode(), 0, 0, 0)
assert sem and libc.sem_wait(sem) == 0
print("holding", flush=True)
sys.stdin.read()
libc.sem_post(sem)
"""


@pytest.fixture
def test_port():
    """The test port's files in /dev/shm, dated a minute back, with a real named mutex."""
    libc = PortMutex._load()
    libc.sem_open.restype = ctypes.c_void_p
    sem = libc.sem_open(f"/{TEST_PORT}_mutex".encode(), os.O_CREAT, 0o644, 1)
    assert sem, "sem_open"
    libc.sem_close(sem)
    files = [SHM_DIR / TEST_PORT, SHM_DIR / f"{TEST_PORT}_el", SHM_DIR / f"sem.{TEST_PORT}_mutex"]
    for path in files[:2]:
        path.write_bytes(b"\0" * 4096)
    then = time.time() - 60.0
    for path in files:
        os.utime(path, (then, then))
    yield files
    for path in files:
        path.unlink(missing_ok=True)


def test_a_port_whose_mutex_a_process_holds_stays_until_it_is_free(test_port):
    holder = subprocess.Popen(
        [sys.executable, "-c", MUTEX_HOLDER, f"/{TEST_PORT}_mutex"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "holding"
        # a participant opening the port holds its mutex (and maps only that): the port stays
        assert not PortMutex(TEST_PORT).held
        assert remove_unused_fastdds_files(only={TEST_PORT}) == []
        assert all(path.exists() for path in test_port)
    finally:
        holder.stdin.close()
        holder.wait(timeout=10)
    assert sorted(remove_unused_fastdds_files(only={TEST_PORT})) == sorted(test_port[:2])
    assert not any(path.exists() for path in test_port[:2]) and test_port[2].exists()
    mutex = PortMutex(TEST_PORT)  # given back, free
    assert mutex.held
    mutex.release()


def test_a_free_mutex_is_given_back_when_the_port_is_in_use(test_port, holder):
    holder(test_port[0], test_port[1])  # a participant that has the port open
    assert remove_unused_fastdds_files(only={TEST_PORT}) == []
    mutex = PortMutex(TEST_PORT)  # given back: free again
    try:
        assert mutex.held
    finally:
        mutex.release()
