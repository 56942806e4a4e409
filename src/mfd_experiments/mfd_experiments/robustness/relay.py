"""Commands between coordinator and simulator: a relay that drops or delays them, and the rule they must follow.

`CommandRelay` sits between the coordinator's remapped command topic and the
simulator's; `expected_sources` is the documented rule of which command the
simulator applies when commands come late or never (docs/model.md §6,
SCHEMAS.md), against which the relay runs are checked.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from mfd_msgs_py import COMMAND_TOPIC, decode_command

RAW_COMMAND_TOPIC = "/mfd/command_raw"
HOLD_STEPS = 5  # the coordinator node's default: a command is valid for 5 steps


class StepTrace:
    """Per step of a simulator session: (step, source, valid_from_step of the applied command or None)."""

    def __init__(self, session):
        self.session = session
        self.steps: list[tuple[int, str, int | None]] = []
        session.observers.append(lambda out: self.steps.append((out.record.step, out.source, out.applied_from)))

    @property
    def accepted(self) -> int:
        return self.session.accepted


def expected_sources(fates: dict, steps: int, hold: int = HOLD_STEPS) -> list[tuple[int, str, int | None]]:
    """What the simulator applies at each step when the command for step i arrives `fates[i]` steps late (None: never).

    The documented rule (docs/model.md §6, SCHEMAS.md): the command computed
    for this step if it is there ("fresh"), else the latest earlier command
    whose window (hold steps) still covers the step ("held"), else the
    plant's default command.
    """
    out = []
    for j in range(steps):
        if fates.get(j, 0) == 0:
            out.append((j, "fresh", j))
            continue
        live = [i for i in range(max(0, j - hold + 1), j) if fates.get(i, 0) is not None and i + fates.get(i, 0) <= j]
        out.append((j, "held", max(live)) if live else (j, "default", None))
    return out


def drop_fate(seed: int, rate: float = 0.1) -> Callable[[int], int | None]:
    return lambda k: None if np.random.default_rng([seed, k]).random() < rate else 0


def delay_fate(seed: int, max_delay: int = 3) -> Callable[[int], int | None]:
    return lambda k: int(np.random.default_rng([seed, k, 1]).integers(0, max_delay + 1))


class CommandRelay:
    """RAW_COMMAND_TOPIC -> /mfd/command, dropping or delaying each command as `fate(step)` says.

    `fate(k)` is the delay in plant steps of the command computed for step k,
    or None to drop it.  Delayed commands are published once the simulator
    waits at step k + delay, one at a time, each taken by the simulator before
    the next (the command topic keeps only the last message).
    """

    def __init__(self, node, fate: Callable[[int], int | None]):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String

        from mfd_msgs_py import qos_profile

        self._String = String
        self.fate = fate
        self.inbox: deque = deque()
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, RAW_COMMAND_TOPIC, lambda m: self.inbox.append(m.data), qos)
        self.pub = node.create_publisher(String, COMMAND_TOPIC, qos_profile(COMMAND_TOPIC))
        self.pending: list[tuple[int, int, str]] = []  # (due step, valid_from, text)
        self.fates: dict[int, int | None] = {}

    def pump(self, ros, sim, trace: StepTrace) -> None:
        """Pass on what is due while the simulator waits for a step's command; expire its wait if none will come."""
        if not sim.waiting_for_command:
            return
        k = sim.session.step
        for item in sorted(p for p in self.pending if p[0] <= k):
            self.pending.remove(item)
            before = (trace.accepted, sim.rejected)
            self.pub.publish(self._String(data=item[2]))
            if not ros.spin_until(lambda before=before: (trace.accepted, sim.rejected) != before, 10.0):
                raise RuntimeError(f"delayed command for step {item[1]} was not delivered")
        while self.inbox:
            text = self.inbox.popleft()
            i = decode_command(text, None).valid_from_step
            if i in self.fates:
                continue  # a repeated answer (the same state again): its fate is decided
            d = self.fates[i] = self.fate(i)
            if d == 0:
                self.pub.publish(self._String(data=text))
            elif d is not None:
                self.pending.append((i + d, i, text))
        if k in self.fates and self.fates[k] != 0 and not any(p[0] <= k for p in self.pending):
            sim.expire_lockstep()
