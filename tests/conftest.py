"""Shared fixtures."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import numpy as np
import pytest

from app.console.realtime import freeze_startup_heap
from robot.params import RobotParams, load
from robot.plant import PlantConfig, load_plant_config

# the browser tests' fixtures (console_url, browser, page): tests/browser_rig.py
pytest_plugins = ["browser_rig"]


@pytest.fixture(scope="session")
def params() -> RobotParams:
    return load()


@pytest.fixture(scope="session")
def plant_config() -> PlantConfig:
    return load_plant_config()


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


# young objects are still collected automatically (generations 0 and 1, well under 1 ms);
# a full collection waits for the next test's start (below)
YOUNG_THRESHOLDS = (700, 10)
NO_AUTOMATIC_FULL_COLLECTION = 2**31 - 1


def pytest_configure(config: pytest.Config) -> None:
    """Once, before the tests are collected: no automatic full collection in this process."""
    gc.set_threshold(*YOUNG_THRESHOLDS, NO_AUTOMATIC_FULL_COLLECTION)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The files marked ``long_file`` first, the longest first, each file's tests kept
    together and in order. ``./dev test`` hands whole files to its workers in collection
    order (xdist's loadfile, without its reordering by test count), so a long file collected
    late is a tail one worker runs alone: beside two CPU-bound processes the software-rendered
    scene took 8 minutes of a 17.6 minute run, started 10 minutes in."""

    def busy_s(item: pytest.Item) -> float:
        mark = item.get_closest_marker("long_file")
        return 0.0 if mark is None else float(mark.kwargs["busy_s"])

    items.sort(key=lambda item: -busy_s(item))  # stable: a file's tests stay in order


@pytest.fixture(autouse=True)
def _heap_frozen_before_each_test() -> Iterator[None]:
    """The test process's collector kept off a test's real-time loops, as the controller's is
    kept off its own (app/console/realtime.py ``freeze_startup_heap``). The test process
    holds every library and every earlier test's survivors, and a full collection walked
    them all while holding the GIL: 300 ms at most, 14 times in one 66 s run of two test
    files (measured with a gc callback), long enough to silence an in-process robot bridge
    (``test_silent_bridge_estops_within_100_ms`` E-STOPped in its first five ticks on a fresh
    clone). Frozen before each test, a full collection still walked what the test itself
    built (a console: 112 ms at most). So before each test: collect everything (the last
    test's garbage), freeze what is alive, and run no full collection during the test
    (``pytest_configure`` set the thresholds)."""
    freeze_startup_heap()
    yield
