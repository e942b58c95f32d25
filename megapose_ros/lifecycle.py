"""The pose node as a managed (lifecycle) node: rclpy.lifecycle.LifecycleNode of Jazzy's rclpy 7.1.6.

Transitions (``<node>/change_state``, ``<node>/get_state``, ... from a lifecycle manager or a grasp state
machine):
- configure: load the meshes and the model (in the worker thread; the transition returns once they are
  loaded: success, or failure with the reason in the log and /diagnostics, back to unconfigured);
- activate: subscribe to the inputs, process and publish;
- deactivate: unsubscribe (no message arrives, nothing is processed: no CPU while the arm moves); the
  model and the tracks are kept, so activate resumes at once; the objects in the MoveIt planning scene are
  kept too (they are still there while the arm moves), or removed until activate with
  ``remove_collision_objects_on_deactivate``;
- cleanup / shutdown: stop the worker, forget the model and the tracks, remove the collision objects (and
  wait, briefly, for MoveIt to acknowledge the REMOVE).

With ``autostart`` (the default) the node configures and activates itself at start, from a thread of its
own so that /diagnostics reports the loading meanwhile: ``ros2 run megapose_ros pose_node`` works as an
unmanaged node does.

The node class provides the hooks used here: ``_start_worker()``, ``_stop_worker()`` (-> bool),
``_subscribe()``, ``_unsubscribe()``, ``_leave_scene_on_deactivate()`` (-> bool), the ``_loaded`` event set
by the worker once its setup ended and ``_state`` (ready | failed | ...).
"""
from __future__ import annotations

import threading

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

CONFIGURE_POLL_S = 0.1


class ManagedPoseNode(LifecycleNode):
    """Lifecycle callbacks of the pose node (see the module docstring)."""

    def __init__(self, node_name: str, **kwargs):
        super().__init__(node_name, **kwargs)
        self._refuse_unavailable_transitions()

    def _refuse_unavailable_transitions(self) -> None:
        """rclpy 7.1.6 answers a change_state request whose transition is not available from the current
        state (activate while unconfigured) by raising RCLError in the service callback, which ends spin()
        and the node; rclcpp answers success = false. Do as rclcpp."""
        service = self._service_change_state
        handle = service.callback

        def guarded(request, response):
            try:
                return handle(request, response)
            except _rclpy.RCLError:
                t = request.transition
                self.get_logger().warning(f"lifecycle transition {t.label or t.id} refused: not available from "
                                          f"state {self.lifecycle_state()}")
                response.success = False
                return response
        service.callback = guarded

    def destroy_node(self) -> None:
        """rclpy 7.1.6's LifecycleNode.destroy_node leaves its state machine, which holds the node's handle:
        the node is then never finalized, nor the middleware's participant, whose shared-memory segments stay
        in /dev/shm after the process has gone. Destroy the state machine as well."""
        super().destroy_node()
        self._state_machine.destroy_when_not_in_use()

    def lifecycle_state(self) -> str:
        """unconfigured | inactive | active | finalized (or a transition state while one runs)."""
        return self._state_machine.current_state[1]

    def start_autostart(self) -> threading.Thread:
        """configure, then activate, from a daemon thread; returns it."""
        def autostart():
            try:
                if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                    self.trigger_activate()
            except _rclpy.RCLError:   # the context shut down (SIGINT) while loading: nothing to report
                if self.context.ok():
                    raise
        thread = threading.Thread(target=autostart, name="megapose_autostart", daemon=True)
        thread.start()
        return thread

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        stop = self._start_worker()
        while not self._loaded.wait(CONFIGURE_POLL_S):
            if stop.is_set():   # shutting down while loading
                return TransitionCallbackReturn.FAILURE
        if self._state != "ready":
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info("configured: meshes and model loaded")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._subscribe()
        self.get_logger().info("active: processing the inputs")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unsubscribe()
        removed = self._leave_scene_on_deactivate()
        self.get_logger().info("inactive: inputs unsubscribed, model and tracks kept"
                               + ("; collision objects removed until activate" if removed else ""))
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unsubscribe()
        self._stop_worker()
        self.get_logger().info("cleaned up: model and tracks released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unsubscribe()
        self._stop_worker()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unsubscribe()
        self._stop_worker()
        return TransitionCallbackReturn.SUCCESS   # back to unconfigured
