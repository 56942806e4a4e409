"""`lifecycle_manager`: brings the suite's managed nodes up in order, through their lifecycle services.

For each node of `node_names`, in order (the recorder first, so that it
records from step 0; the simulator last, so that it starts stepping only when
everything it waits for is active), the manager waits for the node's
``change_state`` service, asks its state and takes it from where it is to
*active*: configure, then activate.  A node that is active already is left
as it is.  The next node is brought up only when the previous one is
active.  When all are, the manager ends with status 0; when a node cannot
be brought up (its service does not appear, a transition fails or takes too
long) it logs which node and why, and ends with status 1, leaving the nodes
as they are (the caller, launch or `mfd-suite`, stops the run).

A request left unanswered for `RESEND_S` is given up and the node's state
asked again: on a busy machine DDS can lose a service's response (the
server answers before its reply writer has matched the client), and the
state says whether the transition happened.  `transition_timeout_s` bounds
the whole wait for one transition, resends included.

The nodes are started with ``autostart:=false``.  It is the counterpart of
nav2's lifecycle manager, without its bonds: the suite's health is on
/diagnostics.
"""

from __future__ import annotations

import sys
import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.node import Node

from mfd_msgs_py.ros_node import Param, declare_params, overrides, run_node

PROG = "lifecycle_manager"
DESCRIPTION = "Configures and activates the suite's managed nodes in order, then ends (status 1 if one fails)."
SUITE_ORDER = ["recorder", "coordinator", "simulator"]
PARAMS = (
    Param("node_names", SUITE_ORDER, "the managed nodes to bring up, in this order"),
    Param("service_timeout_s", 60.0, "longest wait for a node's lifecycle services to appear", minimum=0,
          above=True),
    Param("transition_timeout_s", 120.0, "longest wait for one transition (configure compiles the LP, opens the "
          "bag or builds the SUMO scenario)", minimum=0, above=True),
)
POLL_S = 0.05
RESEND_S = 5.0  # an unanswered request is given up and the state asked again after this long
# from each state, the transition towards active
TOWARDS_ACTIVE = {"unconfigured": Transition.TRANSITION_CONFIGURE, "inactive": Transition.TRANSITION_ACTIVATE}
TRANSITIONING = ("configuring", "activating", "deactivating", "cleaningup", "shuttingdown", "errorprocessing")
LABELS = {Transition.TRANSITION_CONFIGURE: "configure", Transition.TRANSITION_ACTIVATE: "activate"}


class LifecycleManager(Node):
    """Takes `node_names` to active one after the other; `finished` when done, `exit_code` 1 on a failure.

    Driven by a timer, so it never blocks the executor: in-process (tests)
    it shares one with the nodes it manages.
    """

    def __init__(self, context=None, **params):
        super().__init__("lifecycle_manager", context=context, parameter_overrides=overrides(PARAMS, params))
        self.p = declare_params(self, PARAMS)
        if not self.p.node_names:
            raise ValueError("parameter 'node_names': empty, no node to manage")
        self.finished = False
        self.exit_code = 0
        self.brought_up: list[str] = []  # in the order they became active
        self.failure = ""
        self._pending = list(self.p.node_names)
        self._services_of: dict = {}
        self._future = None
        self._since = time.monotonic()  # when the current wait (service, transition) began
        self._sent = self._since  # when the request in flight was sent
        self._timer = self.create_timer(POLL_S, self._on_poll)
        self.get_logger().info(f"bringing up {', '.join(self.p.node_names)}")

    def _clients_of(self, name: str):
        if name not in self._services_of:
            prefix = name if name.startswith("/") else f"/{name}"
            self._services_of[name] = (self.create_client(GetState, f"{prefix}/get_state"),
                                   self.create_client(ChangeState, f"{prefix}/change_state"))
        return self._services_of[name]

    def _on_poll(self) -> None:
        if self.finished:
            return
        if not self._pending:
            self.get_logger().info(f"all active: {', '.join(self.brought_up)}")
            self._end(0)
            return
        name = self._pending[0]
        get, change = self._clients_of(name)
        now = time.monotonic()
        if self._future is None:
            if not (get.service_is_ready() and change.service_is_ready()):
                if now - self._since > self.p.service_timeout_s:
                    self._fail(f"{name}: no lifecycle services after {self.p.service_timeout_s:g} s "
                               "(not started, or not a managed node)")
                return
            self._future, self._asked, self._since = get.call_async(GetState.Request()), None, now
            self._sent = now
        elif self._future.done():
            self._answered(name, change, now)
        elif now - self._since > self.p.transition_timeout_s:
            what = "its state" if self._asked is None else LABELS[self._asked]
            self._fail(f"{name}: {what} not answered within {self.p.transition_timeout_s:g} s")
        elif now - self._sent > RESEND_S:  # the answer may be lost: ask where the node is now
            (get if self._asked is None else change).remove_pending_request(self._future)
            self._future, self._sent = get.call_async(GetState.Request()), now
            if self._asked is not None:
                self.get_logger().warning(f"{name}: {LABELS[self._asked]} not answered after {RESEND_S:g} s, "
                                          "asking its state")
            self._asked = None

    def _answered(self, name: str, change, now: float) -> None:
        result, asked, self._future = self._future.result(), self._asked, None
        if asked is not None and not result.success:
            self._fail(f"{name}: {LABELS[asked]} failed (the node's log says why)")
            return
        if asked is None:  # the answer to get_state
            label = result.current_state.label
            if label == "active":
                self.brought_up.append(name)
                self.get_logger().info(f"{name}: active")
                self._pending.pop(0)
                self._since = now
                return
            if label in TRANSITIONING:  # a transition under way (asked before a resend): ask again
                return
            if label not in TOWARDS_ACTIVE:
                self._fail(f"{name}: in state {label!r}, from which it cannot be brought up")
                return
            transition = TOWARDS_ACTIVE[label]
            request = ChangeState.Request(transition=Transition(id=transition))
            self._future, self._asked, self._since = change.call_async(request), transition, now
            self._sent = now
            return
        # a transition succeeded: ask the state again (the next step, or active)
        self._future = None
        self._since = now

    def _fail(self, reason: str) -> None:
        self.failure = reason
        self.get_logger().error(f"bring-up stopped: {reason}")
        self._end(1)

    def _end(self, code: int) -> None:
        self.exit_code = code
        self.finished = True
        self.destroy_timer(self._timer)


def main(argv=None) -> int:
    return run_node(LifecycleManager, PROG, DESCRIPTION, PARAMS, argv)


if __name__ == "__main__":
    sys.exit(main())
