"""ROS domain ids that no other process on this machine uses at the same time.

Tests and fault runs start whole suites side by side (pytest-xdist workers,
two CI runs on one box, a tool beside a test run). Nodes in one ROS domain
discover each other, so two suites sharing a domain exchange states and
commands: a simulator then applies another run's command for its step, valid
in every field, and its trajectory silently diverges. An id derived from the
process id cannot rule that out (two processes map to the same id modulo the
range), so an id is reserved with an advisory file lock: the lock is held
while the id is in use and released by `release()` or by the process ending,
however it ends.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

# Fast DDS maps domain d to UDP ports 7400 + 250 d, valid up to d = 232; 0 is
# every ROS installation's default, left to interactive use
FIRST_ID, LAST_ID = 1, 200
LOCK_DIR = Path(tempfile.gettempdir()) / "mfd-ros-domains"


class DomainReservation:
    """One reserved domain id; `release()` (or leaving the `with` block) gives it back."""

    def __init__(self, domain_id: int, fd: int):
        self.domain_id = domain_id
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None

    def __enter__(self) -> "DomainReservation":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def reserve_domain_id(lock_dir: Path | None = None) -> DomainReservation:
    """The first free id in FIRST_ID..LAST_ID, starting at one derived from the pid (less contention).

    Raises RuntimeError naming the lock directory when every id is held.
    """
    folder = Path(lock_dir or LOCK_DIR)
    if not folder.is_dir():
        folder.mkdir(parents=True, exist_ok=True)
        try:  # shared by every user of the machine, like /tmp itself
            os.chmod(folder, 0o1777)
        except OSError:
            pass
    count = LAST_ID - FIRST_ID + 1
    start = os.getpid() % count
    for i in range(count):
        domain_id = FIRST_ID + (start + i) % count
        try:
            fd = os.open(folder / f"{domain_id}.lock", os.O_RDONLY | os.O_CREAT, 0o666)
        except OSError:  # another user's lock file we may not open: not ours to take
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        return DomainReservation(domain_id, fd)
    raise RuntimeError(f"ROS domain ids: all {count} ids {FIRST_ID}..{LAST_ID} are held (locks in {folder})")


def ros_env(domain_id: int | None, base: dict | None = None) -> dict:
    """The environment of a node process: `domain_id` (None: the inherited one), localhost discovery
    unless set, and lines logged as they come."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONUNBUFFERED"] = "1"  # lines reach the parent as they are logged
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env
