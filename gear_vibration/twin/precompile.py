"""Fill numba's cache with the twin's compiled kernel: ``python -m gear_vibration.twin.precompile``.

``tools/setup.sh`` runs this once after installing, so that the first start of a node loads
the kernel in seconds instead of compiling it (about 40 s on a quiet machine, minutes on a
busy one). The node announces that it takes inputs only once its kernel is loaded either
way (``/gear_vibration/ready``); this only shortens the wait. Building the twin is what
compiles: it runs one block of the kernel and the static equilibrium it starts from. The
lane-batched kernel of sweeps and studies (core.lanes, about 50 s of CPU to compile) is
compiled here too, by a block of a few steps.
"""

from __future__ import annotations

import sys
import time

from ..config import load_config
from ..model.gear_pair import GearPair
from ..simulation.lanes import LaneStepper
from .settings import TwinSettings, node_parameters
from .twin import build_twin


def _compile_lanes(pair: GearPair) -> None:
    """A few steps of the lane-batched kernel: numba compiles and caches it."""
    lanes = LaneStepper([pair])
    lanes.load(0, pair, pair.static_state(0.0), 0.0, pair.dt)
    lanes.start_block(0, 4, 100.0, 0.0, 1, 4)
    lanes.run()


def main() -> int:
    started = time.monotonic()
    settings = TwinSettings.from_parameters(node_parameters())
    pair = GearPair.from_config(load_config(), settings.relief)
    build_twin(pair, settings)
    _compile_lanes(pair)
    print(f"compiled kernel cached ({time.monotonic() - started:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
