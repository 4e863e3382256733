"""``lbcs ros2``: the swarm as ROS 2 topics, the way a ROS 2 node on rmw_zenoh sees them.

- :mod:`.graph`: rmw_zenoh's wire conventions (key expressions, liveliness tokens, QoS text,
  GIDs, the attachment), pure functions of names and numbers.
- :mod:`.convert`: our messages as ROS messages (nav_msgs/Odometry, geometry_msgs/TwistStamped,
  diagnostic_msgs/DiagnosticArray, rosgraph_msgs/Clock) and their CDR bytes (rosbags).
- :mod:`.bridge`: what to publish when (latest state per vehicle, rates, the sample budget).
- :mod:`.node`: the service (lbcs-side session, ROS-side session, timer, health).

See docs/ros2.md.
"""
