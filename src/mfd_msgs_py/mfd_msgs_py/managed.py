"""What every managed (lifecycle) node of the suite shares: `autostart`, refused transitions, configure errors.

The simulator, the coordinator and the recorder are `rclpy.lifecycle` nodes
with the standard transitions (``ros2 lifecycle set /NODE configure``, ...).
A lifecycle manager (`mfd_bringup.lifecycle_manager`) brings them up in order
with ``autostart`` false; with ``autostart`` true (the default, for ``ros2
run`` and in-process use) a node configures and activates itself, as a plain
node would, and a bad parameter raises from the constructor.
"""

from __future__ import annotations

import abc

from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

from mfd_msgs_py.ros_node import Param, ParamError, declare_params, overrides

AUTOSTART = Param("autostart", True, "configure and activate at start; false: wait for the lifecycle transitions "
                  "(a lifecycle manager)")


class ManagedNode(LifecycleNode, metaclass=abc.ABCMeta):  # a subclass without `release` cannot be made
    """A lifecycle node whose parameters are a `Param` table (it must hold `AUTOSTART`).

    Subclasses implement ``on_configure`` (reporting a bad parameter or file
    with `configure_failed`) and `release`, which undoes it (cleanup and
    shutdown); activate and deactivate set `active`, which the subclass's
    callbacks check.  Call `start()` at the end of the subclass's ``__init__``.
    """

    def __init__(self, name: str, params: tuple, context=None, values: dict | None = None):
        super().__init__(name, context=context, parameter_overrides=overrides(params, values or {}))
        self.p = declare_params(self, params)
        self.active = False
        self._configure_error: Exception | None = None
        self._starting = False
        self._service_change_state.callback = self._refusing(self._service_change_state.callback)

    def start(self) -> None:
        """With `autostart`: configure (raising its error, as a plain node's constructor would) and activate."""
        if not self.p.autostart:
            return
        self._starting = True
        try:
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise self._configure_error or ParamError("configure failed")
            self.trigger_activate()
        finally:
            self._starting = False

    def configure_failed(self, err: Exception) -> TransitionCallbackReturn:
        """The FAILURE of on_configure, its reason kept (raised at autostart) or logged (for a manager)."""
        self._configure_error = err
        if not self._starting:  # at autostart it is raised, and the process says it in one line
            self.get_logger().error(f"configure: {' '.join(str(err).split())}")
        return TransitionCallbackReturn.FAILURE

    @property
    def lifecycle_state(self) -> str:
        """The current state's label: unconfigured, inactive, active, finalized, ..."""
        return self._state_machine.current_state[1]

    def on_activate(self, state) -> TransitionCallbackReturn:
        self.active = True
        return super().on_activate(state)  # enables the lifecycle publishers

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.active = False
        self.release()
        return TransitionCallbackReturn.SUCCESS

    @abc.abstractmethod
    def release(self) -> None:
        """Undo configure: what it opened is closed, what it created destroyed (a no-op when unconfigured)."""

    def _refusing(self, change_state):
        """The change_state service, answering "not done" for a transition that does not apply.

        rclpy's own raises out of the executor there (rcl: "Transition is not
        registered"), which would end the node on one bad request.
        """
        from rclpy._rclpy_pybind11 import RCLError

        def guarded(request, response):
            try:
                return change_state(request, response)
            except RCLError:
                label = request.transition.label or f"id {request.transition.id}"
                self.get_logger().warning(f"transition {label} refused: it does not apply in state "
                                          f"{self.lifecycle_state!r}")
                response.success = False
                return response

        return guarded
