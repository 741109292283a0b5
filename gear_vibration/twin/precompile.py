"""Fill numba's cache with the twin's compiled kernel: ``python -m gear_vibration.twin.precompile``.

``tools/setup.sh`` runs this once after installing, so that the first start of a node loads
the kernel in seconds instead of compiling it (about 20 s on a quiet machine, minutes on a
busy one). The node announces that it takes inputs only once its kernel is loaded either
way (``/gear_vibration/ready``); this only shortens the wait. Building the twin is what
compiles: it runs one block of the kernel and the static equilibrium it starts from.
"""

from __future__ import annotations

import sys
import time

from ..config import load_config
from ..model.gear_pair import GearPair
from .settings import TwinSettings, node_parameters
from .twin import build_twin


def main() -> int:
    started = time.monotonic()
    settings = TwinSettings.from_parameters(node_parameters())
    build_twin(GearPair.from_config(load_config(), settings.relief), settings)
    print(f"compiled kernel cached ({time.monotonic() - started:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
