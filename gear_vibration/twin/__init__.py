"""The digital twin without ROS: input gate, timeline, block stepping and summaries; residuals
of a measured signal against the predictions (residual.py) and the simulated rig's truth
(truth.py).

Imports neither rclpy, mcap nor rerun: the node and the replay are adapters that feed it.
"""
