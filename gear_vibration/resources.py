"""Where the files the package ships (``config/``, ``launch/``, ``package.xml``) are found.

They are installed as data files into ``<prefix>/share/gear_vibration/`` (setup.py
``data_files``): by colcon into ``install/gear_vibration/share/gear_vibration``, by
``pip install .`` into ``<venv>/share/gear_vibration``, by apt into ``/opt/ros/jazzy/share``.
They are not package data: they live beside the Python package, not inside it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "gear_vibration"


def share_file(relative: str) -> Path:
    """The installed copy of a shipped file, e.g. ``share_file("config/node.yaml")``.

    Looked up in this order, first hit wins:

    1. the source checkout, only when this code runs from one (an editable install or
       ``python -m`` in the checkout): its files belong with its code, and an installed
       copy elsewhere (an old ``pip install .`` in the same venv, a sourced workspace) may
       be another version;
    2. ``<prefix>/share/gear_vibration`` of the prefix this module is installed in
       (``<prefix>/lib/pythonX.Y/site-packages/gear_vibration``): the copy that was
       installed together with this code, by colcon or pip;
    3. the ament index: each prefix on ``AMENT_PREFIX_PATH`` that registers the package
       (``share/ament_index/resource_index/packages/gear_vibration``), as
       ``ament_index_python.get_package_share_directory`` finds it;
    4. ``sys.prefix/share/gear_vibration`` (pip's data-file location for this interpreter).

    Raises FileNotFoundError naming the file and every place searched.
    """
    package_dir = Path(__file__).resolve().parent
    candidates = []
    checkout = package_dir.parent
    if (checkout / "package.xml").is_file() and (checkout / "setup.py").is_file():
        candidates.append(checkout)
    site, lib = package_dir.parent, package_dir.parents[2]
    if site.name in ("site-packages", "dist-packages") and lib.name in ("lib", "lib64"):
        candidates.append(lib.parent / "share" / PACKAGE)
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        if (Path(prefix) / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file():
            candidates.append(Path(prefix) / "share" / PACKAGE)
    candidates.append(Path(sys.prefix) / "share" / PACKAGE)
    for base in candidates:
        if (base / relative).is_file():
            return base / relative
    raise FileNotFoundError(f"{PACKAGE}: shipped file {relative} is in none of "
                            f"{', '.join(str(c) for c in dict.fromkeys(candidates))}; reinstall the package")
