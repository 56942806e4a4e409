"""The coordinator as a ROS 2 node: `coordinator_node` (the rclpy wrapper) and `command_worker`
(its ROS-free core: states and forecasts in, one command per step out, solves on a thread of their own)."""
