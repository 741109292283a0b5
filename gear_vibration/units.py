"""The one unit conversion the package makes: r/min, where a person types or reads a speed.

Everything inside the code is SI (rad/s for speeds). r/min appears only at the edges: the
command line, the ROS parameters, table columns and figure labels, each converting with
this constant.
"""

import math

RPM = math.pi / 30.0  # rad/s per r/min
