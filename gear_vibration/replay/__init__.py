"""Offline replay of recorded telemetry: the node's predictions from a rosbag2 recording, whole
(replay.py), in time segments (segments.py) or many recordings at once on Dask (fleet.py)."""
