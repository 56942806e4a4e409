"""`simulator`: the plant as a ROS 2 node (a thin wrapper around `SimSession`).

Each step k it publishes the forecast and the state at the start of k, then
steps the plant, either

* ``lockstep``: as soon as a command computed for step k (valid_from_step = k)
  has arrived, or when ``lockstep_timeout_s`` has passed (then with the held
  command or the default, and a warning).  The plant therefore sees exactly
  the commands a ROS-free closed loop would give it, whatever the solve times;
* ``timer``: every T_s / real_time_factor seconds of wall time, with whatever
  command is valid then (the coordinator runs beside it, as in the field).

After the step it publishes the step's metrics.  At the end of the run it
publishes the final state, writes the results file and, with
``exit_on_done``, ends the process.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from rclpy.duration import Duration
from rclpy.lifecycle import TransitionCallbackReturn
from std_msgs.msg import String

from mfd_model.network import load_network
from mfd_msgs_py import COMMAND_TOPIC, FORECAST_TOPIC, METRICS_TOPIC, STATE_TOPIC, from_ros, qos_profile, to_ros
from mfd_msgs_py.diagnostics import DEFAULT_PERIOD_S, DiagnosticsPublisher, simulator_status
from mfd_msgs_py.managed import AUTOSTART, ManagedNode
from mfd_msgs_py.ros_node import Param, run_node
from mfd_sim.session import SimSession
from mfd_sim.sumo.metering import METERING

PROG = "simulator"
DESCRIPTION = (
    "Regional MFD plant with EV charging as a ROS 2 node: publishes /mfd/state, /mfd/forecast and "
    "/mfd/metrics each step and applies the commands it receives on /mfd/command."
)
PARAMS = (
    Param("network_config", "", "network YAML file; empty: the packaged 16-region Manhattan grid"),
    Param("scenario", "", "demand scenario of the network file; empty: its default_scenario"),
    Param("seed", 0, "seed of the scenario's sources of uncertainty (its network file's uncertainty:: "
          "forecast error, measurement noise, demand and MFD draws) and of the SUMO scenario; without them the "
          "MFD plant is deterministic", minimum=0),
    Param("replication", 0, "which replication of the scenario's uncertainty to draw: the same draws as "
          "mfd-experiment's replication of that number with the same seed", minimum=0),
    Param("plant", "mfd", "mfd: the regional MFD plant; sumo: a SUMO microsimulation of the network "
          "(mfd_sim.sumo, docs/sumo.md)", ("mfd", "sumo")),
    Param("sumo_dir", "", "plant sumo: directory for the generated SUMO files; empty: a new temporary one"),
    Param("sumo_block", 3, "plant sumo: intersections per region side", minimum=2),
    Param("sumo_spacing_m", 300.0, "plant sumo: street length between intersections, m", minimum=60),
    Param("sumo_lanes", 2, "plant sumo: lanes per direction", minimum=1),
    Param("sumo_metering", "gates", "plant sumo: perimeter metering by gates (a vehicle stopped at the end of a "
          "boundary street when the step's budget is used) or by signals (the boundary streets' greens shortened to "
          "the budget)", METERING),
    Param("mode", "lockstep", "lockstep: step when the command for the step arrived (or timeout); "
          "timer: step every T_s / real_time_factor of wall time", ("lockstep", "timer")),
    Param("real_time_factor", 60.0, "timer mode: simulated seconds per wall-clock second", minimum=0, above=True),
    Param("lockstep_timeout_s", 60.0, "lockstep mode: wall seconds to wait for a step's command before "
          "stepping with the held or default command", minimum=0, above=True),
    Param("max_steps", 0, "stop after this many steps; 0: until every vehicle has exited (max_run_min)", minimum=0),
    Param("forecast_steps", 60, "length of the published demand forecast; keep it >= the coordinator's horizon",
          minimum=1),
    Param("min_state_subscribers", 1, "before step 0, wait until this many subscribers (coordinator, "
          "recorder) match /mfd/state; 0: start at once", minimum=0),
    Param("min_metrics_subscribers", 0, "before step 0, wait until this many subscribers match /mfd/metrics",
          minimum=0),
    Param("min_forecast_subscribers", 0, "before step 0, wait until this many subscribers (coordinator, "
          "recorder) match /mfd/forecast", minimum=0),
    Param("min_command_listeners", 0, "before step 0, wait until this many subscribers besides the simulator "
          "(a recorder) listen on /mfd/command", minimum=0),
    Param("startup_timeout_s", 30.0, "longest wait for those subscribers; then start anyway, with a warning",
          minimum=0),
    Param("exit_on_done", True, "end the process when the run is over"),
    Param("results_path", "", "write the run's metrics and step counts as JSON here; empty: do not"),
    Param("log_every", 10, "log progress every this many steps; 0: never", minimum=0),
    Param("diagnostics_period_s", DEFAULT_PERIOD_S, "publish the node's status on /diagnostics every this many "
          "seconds; 0: never", minimum=0),
    AUTOSTART,
)

POLL_S = 0.02  # lock-step poll period: the timeout and start-up checks only
FINAL_ACK_S = 10.0  # at the end: longest wait for the subscribers to acknowledge the last messages


class SimulatorNode(ManagedNode):
    """The plant as a ROS node: publishes each step's forecast and state, applies the commands it receives.

    `params` override the ROS parameters (`PARAMS`; `--help` lists them), as
    a parameter file would.  In lock-step mode a step is taken when its
    command has arrived or `lockstep_timeout_s` has passed; in timer mode
    every `T_s / real_time_factor` seconds.  The run itself is a
    `SimSession` (no ROS); at its end the node publishes the final state
    and, with `results_path`, writes the run's metrics.
    """

    def __init__(self, context=None, **params):
        super().__init__("simulator", PARAMS, context, params)
        self.session = self.plant = self.diagnostics = None
        self.finished = False
        self.exit_code = 0
        self.timeouts = 0
        self.rejected = 0
        self._phase = "starting"  # -> "waiting" (for a step's command) -> "done"
        self._poll = None
        self.start()

    # -- lifecycle ----------------------------------------------------------------------
    def on_configure(self, state) -> TransitionCallbackReturn:
        p = self.p
        try:
            net = load_network(p.network_config or None)
            scenario = net.scenario(p.scenario or None)
            self.plant = self._sumo_plant(net, scenario) if p.plant == "sumo" else None
        except ValueError as err:  # ConfigError: the file, the scenario or the SUMO scenario
            return self.configure_failed(err)
        self.session = SimSession(
            net, scenario, p.max_steps, p.forecast_steps, p.seed, plant=self.plant,
            replication=p.replication,
        )
        self.finished = False
        self.timeouts = self.rejected = 0
        self._phase = "starting"
        self._started_at = time.monotonic()
        self._deadline = 0.0
        self._inputs_at = 0.0  # when the state waited on went out
        self._pub = {t: self.create_lifecycle_publisher(String, t, qos_profile(t, "publisher"))
                     for t in (STATE_TOPIC, FORECAST_TOPIC, METRICS_TOPIC)}
        self._sub = self.create_subscription(String, COMMAND_TOPIC, self._on_command, qos_profile(COMMAND_TOPIC))
        self._poll = self.create_timer(POLL_S, self._on_poll)
        self.diagnostics = DiagnosticsPublisher(self, f"mfd_sim: {self.get_name()}", net.name, self.status,
                                                p.diagnostics_period_s)
        self.get_logger().info(
            f"network {net.name!r}, scenario {self.session.scenario.name!r}, mode {p.mode}, "
            f"up to {self.session.limit} steps of {net.sampling_time_s:g} s"
        )
        unc = self.session.uncertainty
        if unc.active:
            given = {k: v for k, v in unc.as_dict().items() if k in scenario.uncertainty}
            self.get_logger().info(f"the scenario's uncertainty, replication {p.replication} of seed {p.seed}: {given}")
        if self.session.ignored_sources:
            self.get_logger().warning(
                f"plant {p.plant}: the scenario's {', '.join(self.session.ignored_sources)} not applied (they change "
                "the MFD plant; this plant is the world itself)")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        if self._phase == "starting":  # the wait for the subscribers counts from now
            self._started_at = time.monotonic()
        elif self._phase == "waiting":  # resumed: the state waited on again, for whoever missed it
            self._publish_inputs()
        return result

    def release(self) -> None:
        """Undo configure: close the plant, drop the timer, publishers, subscription and session."""
        if self.session is None:
            return
        if self.plant is not None:
            self.plant.close()
        if self._poll is not None:
            self.destroy_timer(self._poll)
        self.destroy_subscription(self._sub)
        for pub in self._pub.values():
            self.destroy_lifecycle_publisher(pub)
        if self.diagnostics is not None:
            self.diagnostics.close()
        self.session = self.plant = self.diagnostics = self._poll = None

    def _sumo_plant(self, net, scenario):
        from mfd_sim.sumo.bridge import SumoPlant
        from mfd_sim.sumo.scenario import GridLayout, build_scenario

        p = self.p
        directory = p.sumo_dir or tempfile.mkdtemp(prefix="mfd-sumo-")
        layout = GridLayout(block=p.sumo_block, spacing_m=p.sumo_spacing_m, lanes=p.sumo_lanes)
        scn = build_scenario(net, scenario, directory, layout, seed=p.seed)
        self.get_logger().info(f"SUMO scenario in {directory}: {len(scn.trips)} vehicles")
        return SumoPlant(scn, seed=p.seed, metering=p.sumo_metering)

    def destroy_node(self):
        if self.plant is not None:
            self.plant.close()
        return super().destroy_node()

    # -- start-up -------------------------------------------------------------------
    def _ready(self) -> bool:
        # a recorder must be matched on every topic before step 0, or the bag misses its first messages
        return (
            self._pub[STATE_TOPIC].get_subscription_count() >= self.p.min_state_subscribers
            and self._pub[METRICS_TOPIC].get_subscription_count() >= self.p.min_metrics_subscribers
            and self._pub[FORECAST_TOPIC].get_subscription_count() >= self.p.min_forecast_subscribers
            and self.count_subscribers(COMMAND_TOPIC) - 1 >= self.p.min_command_listeners
        )

    def _start(self) -> None:
        if self.p.mode == "timer":  # the poll timer gives way to the step timer
            self.destroy_timer(self._poll)
            period = self.session.net.sampling_time_s / self.p.real_time_factor
            self._poll = self.create_timer(period, self._advance)
        if self.session.done:  # a run of zero steps
            self._finish()
        else:
            self._publish_inputs()

    # -- for a supervisor (fault injection, tests) ------------------------------------
    @property
    def waiting_for_command(self) -> bool:
        """The node has published a step's state and waits for its command (lock-step)."""
        return self._phase == "waiting"

    def expire_lockstep(self) -> None:
        """Let the lock-step timeout of the step waited for fire at the next poll (counted and logged as one).

        For a supervisor that knows the step's command will not come, so that
        a run with lost commands takes seconds instead of a timeout per step.
        """
        self._deadline = 0.0

    # -- callbacks ------------------------------------------------------------------
    def _on_poll(self) -> None:
        if not self.active:  # an inactive simulator holds its state: no start, no step, no timeout
            return
        now = time.monotonic()
        if self._phase == "starting":
            waited = now - self._started_at
            if self._ready() or waited > self.p.startup_timeout_s:
                if not self._ready():
                    self.get_logger().warning(f"starting without all subscribers after {waited:.1f} s")
                self._phase = "waiting"
                self._start()
        elif self._phase == "waiting" and now > self._deadline:
            self.timeouts += 1
            self.get_logger().warning(
                f"step {self.session.step}: no command after {self.p.lockstep_timeout_s:g} s, "
                "stepping with the held or default command"
            )
            self._advance()

    def _on_command(self, msg) -> None:
        try:
            cmd = self.session.offer_command(from_ros(msg))
        except (TypeError, ValueError) as err:  # MessageError is a ValueError
            self.rejected += 1
            self.get_logger().warning(f"command rejected: {err}")
            return
        except Exception as err:  # noqa: BLE001 -- a checker's bug must not end the node: the plant goes on
            self.rejected += 1
            self.get_logger().error(f"command rejected: unexpected {type(err).__name__} while checking it")
            return
        self.get_logger().debug(f"command for steps {cmd.valid_from_step}..{cmd.valid_until_step}: {cmd.status}")
        if self.active and self.p.mode == "lockstep" and self._phase == "waiting" and self.session.has_fresh_command():
            self._advance()

    # -- stepping -------------------------------------------------------------------
    def _publish_inputs(self) -> None:
        # forecast first: the coordinator wants it when the state arrives
        self._pub[FORECAST_TOPIC].publish(to_ros(self.session.forecast_text()))
        self._pub[STATE_TOPIC].publish(to_ros(self.session.state_text()))
        self._inputs_at = time.monotonic()
        self._deadline = self._inputs_at + self.p.lockstep_timeout_s

    def _advance(self) -> None:
        if self._phase != "waiting" or not self.active:
            return
        s = self.session
        try:
            out = s.advance()
        except Exception as err:  # the default command failed: a plant bug; stop, do not hang
            self.get_logger().error(f"step {s.step}: plant failed: {err}")
            self.exit_code = 1
            self._finish()
            return
        if out.note:
            self.get_logger().warning(f"step {out.record.step}: {out.note}")
        self._pub[METRICS_TOPIC].publish(to_ros(s.metrics_text(out.record)))
        k = out.record.step
        if self.p.log_every > 0 and k % self.p.log_every == 0:
            r = out.record
            self.get_logger().info(
                f"step {k}: {r.in_network:.1f} in network, {r.in_buffers:.1f} buffered, "
                f"{r.in_queues:.1f} queued, {r.on_chargers:.1f} charging, command {out.source}"
            )
        if s.done:
            self._finish()
        else:
            self._publish_inputs()

    def _finish(self) -> None:
        self._phase = "done"
        self.destroy_timer(self._poll)
        self._poll = None
        s = self.session
        self._publish_inputs()  # the end state (and a forecast from it), for recorders
        # the process may end right after this: first every matched subscriber must have it
        for topic, pub in self._pub.items():
            if not pub.wait_for_all_acked(Duration(seconds=FINAL_ACK_S)):
                self.get_logger().warning(f"{topic}: not every subscriber acknowledged the last message "
                                          f"within {FINAL_ACK_S:g} s")
        if self.plant is not None:  # SUMO: the run is over, free libsumo for the next one
            self.plant.close()
        results = self.results()
        if self.p.results_path:
            path = Path(self.p.results_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(results, indent=2) + "\n")
        m = results["metrics"]
        self.get_logger().info(
            f"run over after {s.step} steps: avg total {m['avg_total_min']:.3f} min "
            f"(travel {m['avg_travel_min']:.3f}, waiting {m['avg_waiting_min']:.3f}), "
            f"commands {dict(s.sources)}, {self.timeouts} timeouts, {self.rejected} rejected"
        )
        self.finished = self.p.exit_on_done

    def status(self):
        """The node's diagnostic status (`mfd_msgs_py.diagnostics.simulator_status`)."""
        s = self.session
        waiting = self.p.mode == "lockstep" and self.waiting_for_command
        return simulator_status({
            "step": s.step,
            "last_source": s.last_source,
            "sources": s.sources,
            "waiting_for_command": waiting,
            "waited_s": time.monotonic() - self._inputs_at if waiting else 0.0,
            "lockstep_timeouts": self.timeouts,
            "commands_rejected": self.rejected,
            "conservation_rel_error": s.records[-1].conservation_rel_error if s.records else None,
            "done": self._phase == "done",
            "active": self.active,
        })

    def results(self) -> dict:
        s = self.session
        return {
            "network": s.net.name,
            "scenario": s.scenario.name,
            "mode": self.p.mode,
            "steps": s.step,
            "metrics": s.summary().as_dict(),
            "command_sources": dict(s.sources),
            "lockstep_timeouts": self.timeouts,
            "rejected_commands": self.rejected,
        }


def main(argv=None) -> int:
    return run_node(SimulatorNode, PROG, DESCRIPTION, PARAMS, argv)


if __name__ == "__main__":
    sys.exit(main())
