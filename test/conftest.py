"""Shared fixtures: the study's gear pair and variants of it."""

from pathlib import Path

import pytest

from gear_vibration.config import load_config
from gear_vibration.model.gear_pair import GearPair, with_changes

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def config():
    return load_config()


@pytest.fixture(scope="session")
def pair(config):
    return GearPair.from_config(config, "none")


@pytest.fixture(scope="session")
def linear_config(config):
    """The study pair without eccentricity or damping: a conservative system."""
    return with_changes(config, {
        "gear_pair.eccentricity": (0.0, 0.0),
        "mesh.zeta_m": 0.0,
        "supports.damping_ratio": 0.0,
    })
