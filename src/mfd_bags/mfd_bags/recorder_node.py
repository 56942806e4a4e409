"""`recorder`: writes the suite's topics into a rosbag2 bag (MCAP), as `ros2 bag record` would.

Raw subscriptions hand over the CDR bytes as DDS delivered them; they are
written unchanged, stamped with their reception time.  A topic's connection
is added on its first message, with the QoS its publishers offer at that
moment (a publisher necessarily exists then), falling back to the suite's QoS.
The bag is finalised in `close()`, which `run_node` calls however the process
ends (end of run, Ctrl-C, SIGTERM); it then checks that every step from 0 to
the last recorded state has its state, forecast and metrics, and if not,
logs one line naming what is missing and exits with status 1.

Beside the bag's own MCAP file, in the bag directory, `foxglove.mcap` holds
the same run as schema'd JSON channels (`mfd_foxglove`: per-region density,
buffers, queues, chargers and held vehicles, totals, commands, a map), which
Foxglove plots as it opens the file; rosbag2 reads only the files its
metadata lists, so the bag stays an ordinary bag.  The view is written as
messages arrive, stamped like the bag's; a message it cannot translate is
still recorded.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.lifecycle import TransitionCallbackReturn
from rosbags.rosbag2 import WriterError
from std_msgs.msg import String

from mfd_bags.evaluate import decode_run, gaps_text, missing_steps
from mfd_bags.storage import VIEW_FILE, BagWriter, qos_from_rclpy, qos_from_spec, read_bag, string_from_cdr
from mfd_foxglove.sdk import ViewFile
from mfd_model.network import load_network
from mfd_msgs_py import RECORDED_TOPICS, TOPIC_QOS, qos_profile
from mfd_msgs_py.diagnostics import DEFAULT_PERIOD_S, DiagnosticsPublisher, recorder_status
from mfd_msgs_py.managed import AUTOSTART, ManagedNode
from mfd_msgs_py.ros_node import Param, log_at, run_node

PROG = "recorder"
DESCRIPTION = "Records the suite's topics (std_msgs/String JSON) into a rosbag2 bag with MCAP storage."
PARAMS = (
    Param("bag_path", "", "bag directory to create (must not exist); empty: ./mfd_bag_<date>_<time>"),
    Param("topics", list(RECORDED_TOPICS), "topics to record"),
    Param("foxglove", True, f"also write the run as Foxglove channels, {VIEW_FILE} in the bag directory"),
    Param("network_config", "", "network YAML file of the run (the simulator's), for the Foxglove channels "
          "and the diagnostics' hardware_id; empty: the packaged Manhattan grid"),
    Param("diagnostics_period_s", DEFAULT_PERIOD_S, "publish the node's status on /diagnostics every this many "
          "seconds; 0: never", minimum=0),
    AUTOSTART,
)


class RecorderNode(ManagedNode):
    """Writes every message of `topics` into a new bag; a managed node.

    configure opens the bag (refusing an existing path) and subscribes;
    activate starts writing (a message that arrives while the node is
    inactive is counted in ``ignored_inactive``, not written); cleanup and
    shutdown finalise the bag, as `close()` does.  Configured again, it opens
    a new bag, so `bag_path` must then name a new directory.
    """

    def __init__(self, context=None, **params):
        super().__init__("recorder", PARAMS, context, params)
        self.complete = True  # after close(): whether the bag holds every step it should
        self.exit_code = 0
        self.bag = self.view = self.diagnostics = None
        self.written: dict = {}
        self.view_refused = self.dropped = self.ignored_inactive = self.write_errors = 0
        self.last_write_error = ""
        self._subs = []
        self.start()

    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self._open()
        except ValueError as err:  # ParamError-like reasons and ConfigError, each naming the parameter
            return self.configure_failed(err)
        return TransitionCallbackReturn.SUCCESS

    def _open(self) -> None:
        p = self.p
        path = p.bag_path or time.strftime("mfd_bag_%Y%m%d_%H%M%S")
        unknown = [t for t in p.topics if t not in TOPIC_QOS]
        if unknown:
            raise ValueError(
                f"parameter 'topics': {unknown[0]!r} is not a suite topic ({', '.join(sorted(TOPIC_QOS))})"
            )
        if not p.topics:
            raise ValueError("parameter 'topics': empty, nothing to record")
        net = load_network(p.network_config or None)  # a bad file fails before the bag
        try:
            bag = BagWriter(path)  # refuses an existing path, before anything subscribes
        except WriterError as err:
            raise ValueError(f"parameter 'bag_path': {err}") from None
        except OSError as err:  # e.g. a parent directory that does not exist or is not writable
            raise ValueError(f"parameter 'bag_path': cannot create {path!r}: {err.strerror or err}") from None
        if p.foxglove:
            try:
                self.view = ViewFile(Path(path) / VIEW_FILE, net)
            except Exception as err:  # noqa: BLE001 -- the SDK's own errors; the bag just made must not be left open
                bag.close()
                raise ValueError(f"parameter 'foxglove': cannot write {Path(path) / VIEW_FILE}: {err}") from None
        self.bag, self.path = bag, Path(path)
        self.written = self.bag.counts  # the writer's own counts, which outlive its closing
        self.complete, self.exit_code = True, 0
        self._last_write: float | None = None  # monotonic time of the last message written
        self._subs = [
            self.create_subscription(
                String, topic, lambda raw, info, t=topic: self._on_message(t, raw, info),
                qos_profile(topic, "recorder"),
                raw=True,
            )
            for topic in p.topics
        ]
        self.diagnostics = DiagnosticsPublisher(self, f"mfd_bags: {self.get_name()}", net.name, self.status,
                                                p.diagnostics_period_s)
        self.get_logger().info(f"recording {', '.join(p.topics)} into {Path(path).resolve()}")

    def release(self) -> None:
        """Undo configure: finalise the bag, drop the subscriptions and the diagnostics."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self.diagnostics is not None:
            self.diagnostics.close()
            self.diagnostics = None
        self.close()

    def _on_message(self, topic: str, raw: bytes, info) -> None:
        if self.bag is None:
            self.dropped += 1
            return
        if not self.active:
            self.ignored_inactive += 1
            return
        stamp = info.get("received_timestamp") if isinstance(info, dict) else None
        stamp = stamp or self.get_clock().now().nanoseconds
        try:
            if not self.bag.has_topic(topic):
                offered = [qos_from_rclpy(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
                self.bag.add_topic(topic, offered or [qos_from_spec(TOPIC_QOS[topic])])
            self.bag.write(topic, stamp, raw)
        except Exception as err:  # noqa: BLE001 -- a full disk must show on /diagnostics, not end the recording
            self.write_errors += 1
            self.last_write_error = f"{topic}: {type(err).__name__}: {err}"
            if self.write_errors == 1:
                self.get_logger().error(f"write failed (counted from now on): {self.last_write_error}")
            return
        self._last_write = time.monotonic()
        if self.view is not None:
            self._to_view(topic, raw, stamp)

    def _to_view(self, topic: str, raw: bytes, stamp: int) -> None:
        try:
            reason = self.view.offer(topic, string_from_cdr(raw), stamp)
        except Exception as err:  # noqa: BLE001 -- the bag matters more than its view
            reason = f"{topic}: unexpected {type(err).__name__}: {err}"
        if reason is not None:
            self.view_refused += 1
            if self.view_refused == 1:  # one line, not one per message: a wrong network refuses every one
                self.get_logger().warning(f"{VIEW_FILE}: message not shown (and counted from now on): {reason}")

    def close(self) -> None:
        if self.view is not None:
            try:
                self.view.close()
                refused = f", {self.view_refused} messages not shown" if self.view_refused else ""
                self._say("info", f"{self.view.path} closed: {self.view.file.count} channel messages{refused}")
            except Exception as err:  # noqa: BLE001 -- the bag must still be finalised
                self._say("error", f"{self.view.path}: cannot be finalised: {err}")
            self.view = None
        if self.bag is not None:
            counts = dict(self.bag.counts)
            self.bag.close()
            self._say("info", f"bag {self.bag.path} closed: {counts}")
            self.complete = self._check(self.bag.path)
            self.exit_code = 0 if self.complete and not self.write_errors else 1
            self.bag = None

    def status(self):
        """The node's diagnostic status (`mfd_msgs_py.diagnostics.recorder_status`)."""
        return recorder_status({
            "written": self.written,
            "dropped": self.dropped,
            "refused_by_view": self.view_refused,
            "write_errors": self.write_errors,
            "last_write_error": self.last_write_error,
            "bag_bytes": sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file()),
            "idle_s": None if self._last_write is None else time.monotonic() - self._last_write,
            "ignored_inactive": self.ignored_inactive,
            "active": self.active,
        })

    def _check(self, path) -> bool:
        """Every step from 0 to the last recorded state has its state, forecast and metrics.

        (Commands are not required here: in timer mode a step may run on a held
        command; mfd-suite checks them where every step had a fresh one.)
        """
        try:
            missing = missing_steps(decode_run(read_bag(path), None), commands=False)
        except Exception as err:  # noqa: BLE001 -- a check that fails must say so, not end the process
            self._say("error", f"bag {path}: cannot be checked: {err}")
            return False
        if missing:
            self._say("error", f"bag {path} incomplete: {gaps_text(missing)}")
        return not missing

    def _say(self, level: str, text: str) -> None:
        if self.context.ok():
            log_at(self.get_logger(), level, text)
        else:  # after SIGINT the context is gone, and with it the logger's /rosout publisher
            print(f"[recorder] {text}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    return run_node(RecorderNode, PROG, DESCRIPTION, PARAMS, argv)


if __name__ == "__main__":
    sys.exit(main())
