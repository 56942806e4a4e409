"""`coordinator`: the rolling-horizon coordinator as a managed (lifecycle) ROS 2 node.

Subscribes to /mfd/state and /mfd/forecast, publishes /mfd/command.  The
callbacks only decode and validate (milliseconds); `CommandWorker` solves on
its own thread, so the executor is never blocked by a solve and no state is
dropped while one runs.  An invalid message is logged and ignored: the node
never stops on input, and the last good plan is what it falls back on.

The standard lifecycle transitions (``ros2 lifecycle set /coordinator ...``):
configure loads the network and compiles the LP, activate starts answering
states, deactivate stops answering (an inactive coordinator publishes no
command; the states it is sent are counted, not solved), cleanup drops the
LP, shutdown ends it.  With `autostart` (the default) the node configures and
activates itself, as a plain node would; a lifecycle manager starts it with
`autostart` false.

With `role` primary or standby, two (or more) coordinators share a lease on
/mfd/coordinator_lease (`mfd_coordinator.lease`, `LeaseKeeper`): each solves
every state, keeping its LP warm, and only the holder has a /mfd/command
publisher; a standby takes over when the holder's heartbeats stop for
`lease_timeout_s` or it is deactivated.
"""

from __future__ import annotations

import sys
import time

from rclpy.lifecycle import TransitionCallbackReturn
from std_msgs.msg import String

from mfd_coordinator.config import from_params, node_params
from mfd_coordinator.ros.command_worker import CommandWorker
from mfd_coordinator.ros.lease_keeper import RANKS, LeaseKeeper
from mfd_model.messages import dims_of
from mfd_model.network import load_network
from mfd_msgs_py import (
    COMMAND_TOPIC,
    COORDINATOR_CONFIG_TOPIC,
    FORECAST_TOPIC,
    STATE_TOPIC,
    encode_coordinator_config,
    from_ros,
    qos_profile,
    to_ros,
)
from mfd_msgs_py.diagnostics import DEFAULT_PERIOD_S, DiagnosticsPublisher, coordinator_status
from mfd_msgs_py.managed import AUTOSTART, ManagedNode
from mfd_msgs_py.ros_node import Param, ParamError, log_at, run_node

PROG = "coordinator"
DESCRIPTION = (
    "Rolling-horizon LP coordinator as a ROS 2 node: reads /mfd/state and /mfd/forecast, "
    "publishes admission, routing and charging commands on /mfd/command."
)
PARAMS = (
    Param("network_config", "", "network YAML file (the simulator's); empty: the packaged Manhattan grid"),
    # the coordinator's settings (`mfd_coordinator.config.SETTINGS`), their defaults those of CoordinatorConfig
    *node_params(Param),
    Param("hold_steps", 5, "a command stays valid for this many steps (the simulator holds it if no newer one comes)",
          minimum=1),
    Param("forecast_wait_s", 2.0, "how long a state may wait for a forecast covering its step", minimum=0),
    Param("min_command_subscribers", 0, "before the first command, wait until this many subscribers (the "
          "simulator, a recorder) have matched /mfd/command", minimum=0),
    Param("startup_timeout_s", 30.0, "longest wait for those subscribers; then send anyway, with a warning",
          minimum=0),
    Param("diagnostics_period_s", DEFAULT_PERIOD_S, "publish the node's status on /diagnostics every this many "
          "seconds; 0: never", minimum=0),
    Param("role", "solo", "solo: the only coordinator, commanding whenever active; primary / standby: one of two "
          "sharing the lease on /mfd/coordinator_lease (the holder commands, the other solves every state too but "
          "publishes nothing, and takes over when the holder's heartbeats stop)", choices=("solo", *RANKS)),
    Param("lease_timeout_s", 2.0, "role primary / standby: a holder unheard for this long is taken over from "
          "(heartbeats every quarter of it); the same on every coordinator", minimum=0, above=True),
    AUTOSTART,
)

MATCH_POLL_S = 0.02


class CoordinatorNode(ManagedNode):
    """The coordinator as a ROS node: answers every state on /mfd/state with a command on /mfd/command.

    `params` override the ROS parameters (`PARAMS`).  The solve runs on a
    worker thread (`CommandWorker`), so the executor keeps serving the
    subscriptions meanwhile; the first command goes out only once
    `min_command_subscribers` listen (or `startup_timeout_s` has passed).
    Bad parameters or a bad network file fail the configure transition with
    the reason logged; with `autostart` they raise, as a plain node's would.
    """

    def __init__(self, context=None, node_name: str = "coordinator", **params):
        super().__init__(node_name, PARAMS, context, params)
        self.service = None
        self.rejected = 0
        self.ignored_inactive = 0  # states and forecasts sent while the node was not active
        self.dropped_at_shutdown = 0  # answers solved while the node was shut down
        self.diagnostics = None
        self.keeper: LeaseKeeper | None = None
        self.start()

    def on_configure(self, state) -> TransitionCallbackReturn:
        p = self.p
        try:
            net = load_network(p.network_config or None)
            try:
                self.config = config = from_params(p)
            except ValueError as err:  # settings each valid alone that do not go together
                raise ParamError(f"parameters: {err}") from None
        except ValueError as err:  # ParamError, ConfigError
            return self.configure_failed(err)
        # latched: a recorder that joins later still gets the settings its bag is re-run with
        self._config_pub = self.create_publisher(String, COORDINATOR_CONFIG_TOPIC,
                                                 qos_profile(COORDINATOR_CONFIG_TOPIC, "publisher"))
        self._config_pub.publish(to_ros(encode_coordinator_config(dims=dims_of(net), config=config.as_dict())))
        if p.role == "solo":
            self._pub = self.create_lifecycle_publisher(String, COMMAND_TOPIC, qos_profile(COMMAND_TOPIC, "publisher"))
        else:  # the command publisher exists only while the lease is held
            self.keeper = LeaseKeeper(self, net.name, p.role, p.lease_timeout_s, self._log)
        self._matched = p.min_command_subscribers == 0
        self.service = CommandWorker(net, lambda: config.coordinator(net), self._publish, self._log, p.hold_steps,
                                     p.forecast_wait_s)
        self._subs = [self.create_subscription(String, STATE_TOPIC, self._on_state, qos_profile(STATE_TOPIC)),
                      self.create_subscription(String, FORECAST_TOPIC, self._on_forecast,
                                               qos_profile(FORECAST_TOPIC))]
        self.diagnostics = DiagnosticsPublisher(self, f"mfd_coordinator: {self.get_name()}", net.name,
                                                self.status, p.diagnostics_period_s)
        self.service.start()
        self.get_logger().info(
            f"network {net.name!r}, role {p.role}, strategy {config.strategy}, horizon {config.horizon}, "
            f"control period {config.control_period}, solver {config.solver.route}; problem built in "
            f"{self.service.coord.build_time_s:.2f} s"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        if self.keeper is not None:
            self.keeper.start()
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        if self.keeper is not None:
            self.keeper.stop()  # gives the lease up at once
        return super().on_deactivate(state)

    def release(self) -> None:
        """Undo configure: stop the solver, drop the subscriptions, publishers and LP."""
        if self.service is None:
            return
        self.service.stop()
        for sub in self._subs:
            self.destroy_subscription(sub)
        if self.keeper is not None:
            self.keeper.stop()
            self.keeper = None
        else:
            self.destroy_lifecycle_publisher(self._pub)
        self.destroy_publisher(self._config_pub)
        if self.diagnostics is not None:
            self.diagnostics.close()
        self.service = self.diagnostics = None

    def _publish(self, text: str) -> None:
        """Publish a command (on the solve thread); the first waits until the subscribers have matched.

        With a lease the keeper decides whether it goes out now, later (at a takeover) or never.
        """
        if self.keeper is not None:
            self.keeper.publish(self.service.last_answered_step, text)
            return
        if not self._matched:
            deadline = time.monotonic() + self.p.startup_timeout_s
            while self._pub.get_subscription_count() < self.p.min_command_subscribers and time.monotonic() < deadline:
                time.sleep(MATCH_POLL_S)
            count = self._pub.get_subscription_count()
            if count < self.p.min_command_subscribers:
                self.get_logger().warning(f"{COMMAND_TOPIC}: {count} of {self.p.min_command_subscribers} subscribers "
                                          f"matched after {self.p.startup_timeout_s:g} s; sending anyway")
            self._matched = True
        try:
            self._pub.publish(to_ros(text))
        except Exception:
            if self.context.ok():
                raise
            # shut down while this step was being solved: nobody is left to take the answer
            self.dropped_at_shutdown += 1

    def _log(self, level: str, text: str) -> None:
        log_at(self.get_logger(), level, text)

    def _take(self, kind: str, submit, msg) -> None:
        if not self.active:  # configured but not active: nothing is solved, nothing published
            self.ignored_inactive += 1
            return
        try:
            return submit(from_ros(msg))
        except (TypeError, ValueError) as err:  # MessageError is a ValueError
            self.rejected += 1
            self.get_logger().warning(f"{kind} rejected: {err}")
        except Exception as err:  # noqa: BLE001 -- a checker's bug must not end the node
            self.rejected += 1
            self.get_logger().error(f"{kind} rejected: unexpected {type(err).__name__} while checking it")
        return None

    def _on_state(self, msg) -> None:
        state = self._take("state", self.service.submit_state, msg)
        if state is not None and self.keeper is not None:
            self.keeper.saw_state(state.step)

    def _on_forecast(self, msg) -> None:
        self._take("forecast", self.service.submit_forecast, msg)

    def status(self):
        """The node's diagnostic status (`mfd_msgs_py.diagnostics.coordinator_status`)."""
        lease = self.keeper.diagnostics() if self.keeper is not None else {"role": "solo"}
        return coordinator_status({**self.service.diagnostics(), **lease, "messages_rejected": self.rejected,
                                   "active": self.active})

    def close(self) -> None:
        if self.service is not None:
            self.service.stop()


def main(argv=None) -> int:
    return run_node(CoordinatorNode, PROG, DESCRIPTION, PARAMS, argv)


if __name__ == "__main__":
    sys.exit(main())
