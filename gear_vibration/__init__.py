"""gear_vibration: spur gear pair vibration, from a 10-DOF model to an online digital twin.

Data flows one way: config (YAML, validated) -> :class:`~gear_vibration.model.gear_pair.GearPair`
(geometry, stiffness table, packed arrays) -> compiled kernel (:mod:`gear_vibration.core`)
-> results -> analysis, figures, MCAP, Rerun, ROS messages.
"""

__version__ = "0.1.0"
