"""The digital twin without ROS: input gate, timeline, block stepping and summaries.

Imports neither rclpy, mcap nor rerun: the node and the replay are adapters that feed it.
"""
