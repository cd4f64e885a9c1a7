"""The plant simulator: the simulated "true" robot, a different model family from the
controller's PCC model (see mechanics.py), its sensors and its disturbances."""

from robot.plant.config import PlantConfig, load_plant_config, plant_config_from_dict
from robot.plant.disturbance import ForcepsDisturbance, TipDisturbance
from robot.plant.simulator import Plant, PlantState
from robot.plant.tracker import EMTracker

__all__ = [
    "EMTracker",
    "ForcepsDisturbance",
    "Plant",
    "PlantConfig",
    "PlantState",
    "TipDisturbance",
    "load_plant_config",
    "plant_config_from_dict",
]
