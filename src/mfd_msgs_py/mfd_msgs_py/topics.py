"""Topic names and QoS of the suite, defined once for every node.

QoS is plain data here (`QosSpec`); `qos_profile` turns it into an rclpy
`QoSProfile` and is the only place, with `to_ros` / `from_ros`, that imports
ROS, so encoding and decoding work without a ROS installation.  Publishers use
`qos_profile(topic, "publisher")`, subscribers `qos_profile(topic)` and
recorders `qos_profile(topic, "recorder")`: the same reliability and
durability (a transient-local subscriber does not match a volatile
publisher), different history depths.

Depths: with reliable keep-last QoS a sample is lost when a newer one pushes
it out of a history before it was delivered and taken. A node acting on the
latest message keeps little (`depth`), but publishers keep `PUBLISHER_DEPTH`
samples, so that a slow subscriber (a recorder under load) is still sent
every one, and a recorder keeps `RECORDER_DEPTH`, so that nothing it was sent
is pushed out before it writes it.  The suite publishes a few messages per
step, so both are minutes of a run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .schemas import COMMAND, COORDINATOR_CONFIG, FORECAST, LEASE, METRICS, STATE

STATE_TOPIC = "/mfd/state"
FORECAST_TOPIC = "/mfd/forecast"
COMMAND_TOPIC = "/mfd/command"
METRICS_TOPIC = "/mfd/metrics"
COORDINATOR_CONFIG_TOPIC = "/mfd/coordinator_config"
LEASE_TOPIC = "/mfd/coordinator_lease"

TOPIC_SCHEMAS = {
    STATE_TOPIC: STATE,
    FORECAST_TOPIC: FORECAST,
    COMMAND_TOPIC: COMMAND,
    METRICS_TOPIC: METRICS,
    COORDINATOR_CONFIG_TOPIC: COORDINATOR_CONFIG,
    LEASE_TOPIC: LEASE,
}
"""The message kind each topic carries."""


@dataclass(frozen=True)
class QosSpec:
    """Keep-last QoS as plain data (keep-all is never used: memory must stay bounded)."""

    depth: int
    reliability: Literal["reliable", "best_effort"] = "reliable"
    durability: Literal["volatile", "transient_local"] = "volatile"


STATE_QOS = QosSpec(depth=10)
"""Reliable: the coordinator plans from the measured state, and a lost state
means a plan from stale data or a step without a fresh command.  Volatile: a
coordinator that starts late must wait for the next state, not plan from an
old one.  Depth 10 absorbs a few steps while the coordinator is solving."""

FORECAST_QOS = QosSpec(depth=1, durability="transient_local")
"""Transient local, depth 1: a forecast may be published once, before the
coordinator is up; a late joiner still receives the latest one, and only the
latest matters."""

COMMAND_QOS = QosSpec(depth=1, durability="transient_local")
"""Transient local, depth 1: a command is a held state (applied until
valid_until_step), so only the latest one counts, and a simulator that
(re)starts receives it at once.  A late delivery is harmless because the
simulator checks the validity window against its own step."""

PUBLISHER_DEPTH = 100
RECORDER_DEPTH = 1000

METRICS_QOS = QosSpec(depth=100)
"""Reliable and deep: loggers and bag recorders should see every step even when
the simulator runs much faster than real time; volatile, since history is the
bag's job, not the publisher's."""

COORDINATOR_CONFIG_QOS = QosSpec(depth=1, durability="transient_local")
"""Transient local, depth 1: published once when the coordinator starts; a
recorder that joins later still receives it."""

LEASE_QOS = QosSpec(depth=10)
"""Reliable, volatile: heartbeats matter only while they are fresh; a coordinator
that joins listens for the next ones.  Not recorded by default (it is not part
of a run's data), but a recorder given the topic writes it."""

TOPIC_QOS = {
    STATE_TOPIC: STATE_QOS,
    FORECAST_TOPIC: FORECAST_QOS,
    COMMAND_TOPIC: COMMAND_QOS,
    METRICS_TOPIC: METRICS_QOS,
    COORDINATOR_CONFIG_TOPIC: COORDINATOR_CONFIG_QOS,
    LEASE_TOPIC: LEASE_QOS,
}

RECORDED_TOPICS = tuple(sorted(t for t in TOPIC_QOS if t != LEASE_TOPIC))
"""What a recorder writes by default: the run's data (the lease's heartbeats only on request)."""


def start_gate(record: bool, monitors: int = 0, coordinators: int = 1) -> dict:
    """The simulator's start-up parameters for the suite: the coordinator (and a
    standby: `coordinators` 2), the recorder when recording, and `monitors` (a
    live view: subscribed to every topic, as a recorder is) matched on every
    topic before step 0."""
    r = (1 if record else 0) + monitors
    return {
        "min_state_subscribers": coordinators + r,  # coordinators (+ recorder, monitors)
        "min_forecast_subscribers": coordinators + r,
        "min_metrics_subscribers": r,
        "min_command_listeners": r,  # besides the simulator itself
    }


def command_gate(record: bool, monitors: int = 0) -> dict:
    """The coordinator's start-up parameter for the suite: its command publisher matched
    with the simulator, and the recorder when recording, before its first command.

    The simulator's gate sees the recorder's /mfd/command subscription in the
    graph, not whether the coordinator's publisher has matched it: on a busy
    machine that discovery can take longer than a short run, and the bag then
    holds no command at all.  Monitors (a live view) count as the recorder does.
    """
    return {"min_command_subscribers": (2 if record else 1) + monitors}


def qos_profile(topic_or_spec: str | QosSpec, role: str = "subscriber"):
    """rclpy QoSProfile of a topic name (one of TOPIC_QOS) or of a QosSpec.

    `role`: "subscriber" (the topic's depth), "publisher" (at least
    PUBLISHER_DEPTH) or "recorder" (at least RECORDER_DEPTH).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if isinstance(topic_or_spec, QosSpec):
        qos = topic_or_spec
    elif topic_or_spec in TOPIC_QOS:
        qos = TOPIC_QOS[topic_or_spec]
    else:
        raise KeyError(f"no QoS defined for topic {topic_or_spec!r} (known: {sorted(TOPIC_QOS)})")
    floors = {"subscriber": 1, "publisher": PUBLISHER_DEPTH, "recorder": RECORDER_DEPTH}
    if role not in floors:
        raise ValueError(f"role: {role!r} (one of {', '.join(floors)})")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(qos.depth, floors[role]),
        reliability={"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}[
            qos.reliability
        ],
        durability={"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}[
            qos.durability
        ],
    )


def to_ros(text: str):
    """JSON text -> std_msgs/String, ready to publish."""
    from std_msgs.msg import String

    if not isinstance(text, str):
        raise TypeError(f"to_ros: expected str, got {type(text).__name__}")
    return String(data=text)


def from_ros(msg) -> str:
    """std_msgs/String (anything with a str ``data``) -> JSON text for a decode_* function."""
    data = getattr(msg, "data", None)
    if not isinstance(data, str):
        raise TypeError(f"from_ros: expected a std_msgs/String, got {type(msg).__name__}")
    return data
