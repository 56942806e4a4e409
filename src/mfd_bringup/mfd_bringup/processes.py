"""Child processes of the suite: started with a name, output prefixed, stopped politely.

Each child runs in its own session, so a Ctrl-C in the terminal reaches only
the suite, which then stops the children in the order that loses nothing
(simulator, coordinator, then the recorder, which must see the last messages
and finalise its bag).  Stopping is SIGINT (rclpy shuts the node down and
`run_node` closes it), then SIGKILL after a grace period.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from typing import TextIO


class Child:
    def __init__(self, name: str, argv: list[str], env: dict, out: TextIO | None = None, quiet: bool = False):
        self.name = name
        self.argv = argv
        self.out = out or sys.stderr
        self.quiet = quiet
        self.lines: list[str] = []  # kept for the error report when a child fails
        self.proc = subprocess.Popen(
            argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        self._reader = threading.Thread(target=self._forward, name=f"out-{name}", daemon=True)
        self._reader.start()

    def _forward(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            del self.lines[:-200]
            if not self.quiet:
                print(f"[{self.name}] {line}", end="", file=self.out, flush=True)

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def interrupt(self) -> None:
        if self.running:
            try:
                self.proc.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass

    def stop(self, grace_s: float = 10.0) -> int:
        """SIGINT, wait up to `grace_s`, then SIGKILL; returns the exit code."""
        self.interrupt()
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            print(f"[suite] {self.name} did not stop after {grace_s:g} s, killing it", file=self.out)
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self._reader.join(2.0)
        return self.proc.returncode


def wait_any(children: list[Child], stop: threading.Event, deadline: float | None) -> Child | None:
    """Until one child exits (returned), `stop` is set or the deadline passes (None)."""
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        for c in children:
            if not c.running:
                return c
        stop.wait(0.1)
    return None
