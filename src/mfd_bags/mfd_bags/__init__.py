"""Recording and replay: rosbag2 storage (`storage`), the recorder node (`recorder_node`),
a bag's run decoded and re-evaluated (`evaluate`), the player (`player`) and the `replay` command."""
