"""Files: rosbag2-structured MCAP (bag.py) and Rerun recordings (rerun_log.py)."""
