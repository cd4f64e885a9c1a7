"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

from robot.params import RobotParams, load
from robot.plant import PlantConfig, load_plant_config


@pytest.fixture(scope="session")
def params() -> RobotParams:
    return load()


@pytest.fixture(scope="session")
def plant_config() -> PlantConfig:
    return load_plant_config()


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
