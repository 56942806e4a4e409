"""A coordinator node's side of the lease (`mfd_coordinator.lease`): heartbeats, a command publisher while holding.

The node solves every state whatever its role and hands each answer to
`publish`.  While the lease is held and fresh the answer goes out at once;
otherwise it is kept, the newest only, and sent when this node takes the
lease over, unless a command for a later step was already seen on
/mfd/command, or one for that step and a newer state came too: the step the
old holder did not answer is answered within one heartbeat of the takeover,
and no step twice.  A command seen for the kept step with no newer state
behind it is sent again: the simulator steps within milliseconds of its
command, while a takeover comes a timeout after the old holder fell silent,
so it never got that command (a holder killed while publishing reaches some
readers and not others, and a dead writer resends nothing).  The /mfd/command publisher
exists only while the lease is held, so the ROS graph shows exactly one
commanding node.

Threads: heartbeats, the timer and /mfd/command arrive on the executor's
thread, answers on the solve thread; one lock orders them.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from std_msgs.msg import String

from mfd_coordinator.lease import ACTIVE, STANDBY, Claim, Lease
from mfd_msgs_py import (
    COMMAND_TOPIC,
    LEASE_TOPIC,
    decode_command,
    decode_lease,
    encode_lease,
    from_ros,
    qos_profile,
    to_ros,
)

Log = Callable[[str, str], None]

RANKS = {"primary": 0, "standby": 1}


class LeaseKeeper:
    def __init__(self, node, network: str, role: str, timeout_s: float, log: Log):
        if role not in RANKS:
            raise ValueError(f"role: {role!r} is not one of {', '.join(RANKS)}")
        self.node, self.network, self.role, self.timeout_s, self.log = node, network, role, timeout_s, log
        self.lease: Lease | None = None
        self.rejected = 0  # heartbeats and commands that did not decode
        self.withheld = 0  # answers not sent (not holding), counted
        self.flushed = 0  # answers sent at a takeover
        self._lock = threading.Lock()
        self._pub = None
        self._kept: tuple[int, str] | None = None  # the newest answer not sent
        self._commanded = -1  # the latest step a command was seen for, from any coordinator
        self._state_step = -1  # the step of the newest state the node received
        self._entities: list = []
        self._timer = None

    # -- lifecycle: started on activate, stopped on deactivate ------------------------
    def start(self) -> None:
        n = self.node
        self.lease = Lease(n.get_name(), RANKS[self.role], self.timeout_s, time.monotonic())
        self._beat_pub = n.create_publisher(String, LEASE_TOPIC, qos_profile(LEASE_TOPIC, "publisher"))
        self._entities = [
            n.create_subscription(String, LEASE_TOPIC, self._on_lease, qos_profile(LEASE_TOPIC)),
            n.create_subscription(String, COMMAND_TOPIC, self._on_command, qos_profile(COMMAND_TOPIC)),
        ]
        self._timer = n.create_timer(self.lease.heartbeat_period_s, self._tick)
        self._beat()

    def stop(self) -> None:
        """Give the lease up (a last "standby" heartbeat lets a follower take over at once) and drop everything."""
        if self.lease is None:
            return
        with self._lock:
            was_holding = self.lease.holding
            self.lease.holding = False
            self._drop_publisher()
        if was_holding:
            self._beat()
        n = self.node
        n.destroy_timer(self._timer)
        for sub in self._entities:
            n.destroy_subscription(sub)
        n.destroy_publisher(self._beat_pub)
        self.lease = self._timer = None
        self._entities = []

    # -- answers (solve thread) -------------------------------------------------------
    def publish(self, step: int, text: str) -> bool:
        """Send an answer if the lease is held and fresh, else keep it; True when it went out."""
        with self._lock:
            if self.lease is not None and self._pub is not None and self.lease.may_command(time.monotonic()):
                self._send(step, text)
                return True
            self._kept = (step, text)
            self.withheld += 1
            return False

    def saw_state(self, step: int) -> None:
        """The node received the state of `step` (the latest, not the highest: a restarted simulator goes back)."""
        with self._lock:
            self._state_step = step

    def _send(self, step: int, text: str) -> None:
        self._pub.publish(to_ros(text))
        self._commanded = max(self._commanded, step)
        self._kept = None

    # -- executor thread ----------------------------------------------------------------
    def _tick(self) -> None:
        with self._lock:
            if self.lease is None:
                return
            event = self.lease.tick(time.monotonic())
            if event == "took":
                self._pub = self.node.create_publisher(String, COMMAND_TOPIC, qos_profile(COMMAND_TOPIC, "publisher"))
                self.log("info", f"took the lease (term {self.lease.term}): commanding from now on")
            elif event == "lost":
                self._drop_publisher()
                self.log("warning", "could not renew the lease in time: standing by until it is won again")
            if self._kept is not None and self._pub is not None and self.lease.may_command(time.monotonic()):
                step, text = self._kept
                unanswered = step > self._commanded or (step == self._commanded and self._state_step <= step)
                if unanswered:
                    self._send(step, text)
                    self.flushed += 1
                else:
                    self._kept = None  # another coordinator answered that step, and the simulator went on
        self._beat()

    def _beat(self) -> None:
        claim = self.lease.claim() if self.lease is not None else None
        if claim is None:
            return
        self._beat_pub.publish(to_ros(encode_lease(network=self.network, node=claim.node, role=claim.role,
                                                   term=claim.term, rank=claim.rank)))

    def _on_lease(self, msg) -> None:
        try:
            m = decode_lease(from_ros(msg), None)
        except (TypeError, ValueError) as err:
            self.rejected += 1
            self.log("warning", f"lease heartbeat rejected: {err}")
            return
        if m.network != self.network:
            return  # another network's coordinators on the same domain
        with self._lock:
            if self.lease is None:
                return
            if self.lease.heard(Claim(m.node, m.role, m.term, m.rank), time.monotonic()):
                self._drop_publisher()
                self.log("warning", f"{m.node} holds the lease (term {m.term}): standing by")

    def _on_command(self, msg) -> None:
        try:
            step = decode_command(from_ros(msg), None).valid_from_step
        except (TypeError, ValueError):
            self.rejected += 1
            return
        with self._lock:
            self._commanded = max(self._commanded, step)

    def _drop_publisher(self) -> None:
        if self._pub is not None:
            self.node.destroy_publisher(self._pub)
            self._pub = None

    # -- what /diagnostics reports --------------------------------------------------------
    def diagnostics(self) -> dict:
        with self._lock:
            lease = self.lease
            return {
                "role": (ACTIVE if lease.holding else STANDBY) if lease is not None else STANDBY,
                "lease_term": lease.term if lease is not None else 0,
                "takeovers": lease.takeovers if lease is not None else 0,
                "answers_withheld": self.withheld,
            }
