"""ROS 2 adapters (the only room that imports rclpy and ROS messages): the twin node, the
simulated rig, the twin's messages and their serializer, the measured signal's message type."""
