"""ROS 2 adapters (the only room that imports rclpy): the twin node and a simulated rig."""
