"""The nodes' health on /diagnostics: pure status rules, and the ROS message and timer around them.

Each node hands a plain dict of its own counters to one of the `*_status`
functions, which return a `Status` (level, message, values) by the documented
thresholds below (docs/ros.md, Diagnostics).  Those functions need no ROS, so
the rules are tested on hand-made counters; `DiagnosticsPublisher` is the only
part that imports ROS (lazily, as `topics` does), and it builds the
`diagnostic_msgs/DiagnosticArray` the standard tools (`rqt_robot_monitor`,
`diagnostic_aggregator`, Foxglove's Diagnostics panel) read.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_DEPTH = 10  # diagnostic_updater's: the ROS default profile (reliable, volatile, keep last 10)
DEFAULT_PERIOD_S = 1.0

# the levels of diagnostic_msgs/DiagnosticStatus, as plain ints so that the rules need no ROS
OK, WARN, ERROR = 0, 1, 2
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}

SLOW_SOLVE_FRACTION = 0.5
"""Coordinator WARN: the last solve took more than this share of the sampling time T_s: the
plant's step is no longer far off (in the field, timer mode, a late command is held or missed)."""

MAX_FALLBACKS_IN_A_ROW = 5
"""Coordinator ERROR above this many fallbacks in a row (held plan, fallback plan, default, none
sent): the coordinator's default `hold_steps`, so by then the plant is on commands older than a
command is meant to live."""

SOLVE_TIME_WINDOW = 100
"""The coordinator's p99 is over the solve times of its last this many solves."""

CONSERVATION_TOL = 1e-9
"""Simulator ERROR when the last step's relative conservation error exceeds this: vehicles were
created or lost, a plant bug (the plant itself checks much looser invariants)."""

RECORDER_IDLE_S = 60.0
"""Recorder WARN when nothing was written for this long after its first message: as long as the
simulator's default lock-step timeout, so a slow solve alone never raises it."""

FALLBACK_STATUSES = ("held-plan", "fallback-plan", "default")
"""Command statuses (their part before ':') that are a fallback, not a fresh solve."""


@dataclass
class Status:
    level: int
    message: str
    values: dict[str, str] = field(default_factory=dict)

    @property
    def level_name(self) -> str:
        return LEVEL_NAMES[self.level]


def format_value(value) -> str:
    """A counter as a KeyValue string: floats in shortest round-trip form, so the text reads back exactly."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):  # numpy's own repr is np.float64(...)
        return repr(float(value))
    return str(value)


def percentile(values: Iterable[float], q: float) -> float | None:
    """The nearest-rank q-th percentile (an observed value, not an interpolation); None without values."""
    ordered = sorted(float(v) for v in values)
    if not ordered:
        return None
    return ordered[max(0, math.ceil(q / 100.0 * len(ordered)) - 1)]


def _status(errors: list[str], warnings: list[str], fine: str, values: Mapping) -> Status:
    level = ERROR if errors else WARN if warnings else OK
    return Status(level, "; ".join(errors + warnings) or fine, {k: format_value(v) for k, v in values.items()})


def coordinator_status(c: Mapping) -> Status:
    """The coordinator's status from its counters.

    Keys: ``sampling_time_s`` (T_s), ``solve_times`` (the window, oldest first),
    ``last_solve_time_s`` (None before the first solve), ``last_status`` (the
    last command's status, "no command sent" when none was), ``no_command``,
    ``fallbacks_in_a_row``, ``plan_age_steps`` (steps since the plan in force
    was solved, -1 without one), ``steps_answered``, ``states_skipped``,
    ``messages_rejected``, ``active`` (the lifecycle state; absent: active),
    and ``role``: "solo" (absent: solo), or under a lease "active" (holding
    it) or "standby", then with ``lease_term`` and ``takeovers``.  A standby's
    answers are solved, not sent, so it reports them as steps followed.
    """
    times = list(c["solve_times"])
    last, ts, fallbacks = c["last_solve_time_s"], c["sampling_time_s"], c["fallbacks_in_a_row"]
    errors, warnings = [], []
    if c["no_command"]:
        errors.append("no plan to fall back on: no command sent")
    if fallbacks > MAX_FALLBACKS_IN_A_ROW:
        errors.append(f"{fallbacks} fallbacks in a row (> {MAX_FALLBACKS_IN_A_ROW})")
    elif fallbacks > 0:
        warnings.append(f"{fallbacks} fallbacks in a row, last status: {c['last_status']}")
    if last is not None and last > SLOW_SOLVE_FRACTION * ts:
        warnings.append(f"last solve took {last:.3g} s > {SLOW_SOLVE_FRACTION:g} T_s ({ts:g} s)")
    role = c.get("role", "solo")
    done = "steps followed" if role == "standby" else "steps answered"
    fine = f"{c['steps_answered']} {done}" if c["steps_answered"] else "waiting for the first state"
    if role != "solo":
        fine = f"{role} (lease term {c['lease_term']}), {fine}"
    active = bool(c.get("active", True))
    if not active:
        fine = f"inactive, answering no state ({fine})"
    lease = {"lease_term": c["lease_term"], "takeovers": c["takeovers"]} if role != "solo" else {}
    values = {
        "active": active,
        "role": role,
        **lease,
        "last_solve_time_s": last,
        "solve_time_p99_s": percentile(times, 99),
        "solves_in_window": len(times),
        "last_status": c["last_status"],
        "fallbacks_in_a_row": fallbacks,
        "plan_age_steps": c["plan_age_steps"],
        "steps_answered": c["steps_answered"],
        "states_skipped": c["states_skipped"],
        "messages_rejected": c["messages_rejected"],
        "sampling_time_s": ts,
    }
    return _status(errors, warnings, fine, values)


def simulator_status(c: Mapping) -> Status:
    """The simulator's status from its counters.

    Keys: ``step``, ``last_source`` (the command source of the last step:
    fresh / held / default, None before the first), ``sources`` (count per
    source), ``waiting_for_command`` (lock-step), ``waited_s`` (for this
    step's command so far), ``lockstep_timeouts``,
    ``commands_rejected``, ``conservation_rel_error`` (of the last StepRecord,
    None before the first), ``done``, and ``active`` (the lifecycle state;
    absent: active).
    """
    source, err = c["last_source"], c["conservation_rel_error"]
    errors, warnings = [], []
    if source == "default":
        errors.append("last step ran on the default command")
    elif source == "held":
        warnings.append("last step ran on a held command")
    if err is not None and not err <= CONSERVATION_TOL:  # NaN is an error too
        errors.append(f"conservation error {err:.3g} > {CONSERVATION_TOL:g}")
    sources = c["sources"]
    active = bool(c.get("active", True))
    values = {
        "active": active,
        "step": c["step"],
        "last_command_source": source,
        **{f"commands_{s}": sources.get(s, 0) for s in ("fresh", "held", "default")},
        "waiting_for_command": c["waiting_for_command"],
        "waited_s": c["waited_s"],
        "lockstep_timeouts": c["lockstep_timeouts"],
        "commands_rejected": c["commands_rejected"],
        "conservation_rel_error": err,
        "done": c["done"],
    }
    fine = "run over" if c["done"] else f"step {c['step']}" if source is not None else "waiting for step 0"
    if not active and not c["done"]:
        fine = f"inactive, holding its state ({fine})"
    return _status(errors, warnings, fine, values)


def recorder_status(c: Mapping) -> Status:
    """The recorder's status from its counters.

    Keys: ``written`` (messages per topic), ``dropped`` (arrived after the bag
    was closed), ``refused_by_view`` (recorded, not shown in foxglove.mcap),
    ``write_errors``, ``last_write_error``, ``bag_bytes``, ``idle_s``
    (seconds since the last write, None before the first), ``ignored_inactive``
    (arrived while the node was inactive, not written) and ``active`` (the
    lifecycle state; absent: active).
    """
    written, idle = c["written"], c["idle_s"]
    errors, warnings = [], []
    if c["write_errors"]:
        errors.append(f"{c['write_errors']} writes failed, last: {c['last_write_error']}")
    active = bool(c.get("active", True))
    if active and idle is not None and idle > RECORDER_IDLE_S:
        warnings.append(f"nothing written for {idle:.0f} s (> {RECORDER_IDLE_S:g} s)")
    total = sum(written.values())
    values = {
        "active": active,
        **{f"written {t}": n for t, n in sorted(written.items())},
        "written_total": total,
        "dropped": c["dropped"],
        "ignored_inactive": c.get("ignored_inactive", 0),
        "refused_by_view": c["refused_by_view"],
        "write_errors": c["write_errors"],
        "bag_bytes": c["bag_bytes"],
        "idle_s": idle,
    }
    fine = f"{total} messages written" if idle is not None else "waiting for messages"
    if not active:
        fine = f"inactive, writing nothing ({fine})"
    return _status(errors, warnings, fine, values)


class DiagnosticsPublisher:
    """A node's /diagnostics: every `period_s` (0: never) one DiagnosticArray with the status `make()` returns.

    `make` reads the node's own counters at each tick.  A failure in it is
    logged once and published as an ERROR, so a bug in the diagnostics never
    ends the node it watches.
    """

    def __init__(self, node, name: str, hardware_id: str, make: Callable[[], Status], period_s: float):
        self.node, self.name, self.hardware_id, self.make = node, name, hardware_id, make
        self.published = 0
        self._failed = False
        self.publisher = self.timer = None
        if period_s > 0:
            from diagnostic_msgs.msg import DiagnosticArray
            from rclpy.qos import QoSProfile

            self.publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                   QoSProfile(depth=DIAGNOSTICS_DEPTH))
            self.timer = node.create_timer(period_s, self.publish)

    def status(self) -> Status:
        try:
            return self.make()
        except Exception as err:  # noqa: BLE001 -- see the class docstring
            if not self._failed:
                self._failed = True
                self.node.get_logger().error(f"diagnostics failed: {type(err).__name__}: {err}")
            return Status(ERROR, f"diagnostics failed: {type(err).__name__}")

    def close(self) -> None:
        """Stop publishing (a lifecycle node's cleanup)."""
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.node.destroy_publisher(self.publisher)
        self.publisher = self.timer = None

    def publish(self) -> None:
        if self.publisher is None:
            return
        self.publisher.publish(to_message(self.status(), self.name, self.hardware_id,
                                          self.node.get_clock().now().to_msg()))
        self.published += 1


def to_message(status: Status, name: str, hardware_id: str, stamp=None):
    """A DiagnosticArray holding `status`."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    msg = DiagnosticArray()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.status = [DiagnosticStatus(
        level=bytes([status.level]), name=name, message=status.message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=v) for k, v in status.values.items()],
    )]
    return msg


def from_message(msg) -> list[dict]:
    """Each status of a DiagnosticArray as a dict (name, level, message, hardware_id, values), for monitors."""
    out = []
    for st in msg.status:
        level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
        out.append({"name": st.name, "level": level, "message": st.message, "hardware_id": st.hardware_id,
                    "values": {kv.key: kv.value for kv in st.values}})
    return out
