"""The plant emulator: the paper's plants with exact stick-slip friction, and its loop."""

from plant_emulator.emulated import EmulatedPlant
from plant_emulator.friction import FrictionSchedule, friction_force, sigma0
from plant_emulator.plant import Plant, PlantParameters
from plant_emulator.sensor import Sensor, SensorSettings, VelocitySource

__all__ = [
    "EmulatedPlant", "FrictionSchedule", "Plant", "PlantParameters", "Sensor",
    "SensorSettings", "VelocitySource", "friction_force", "sigma0",
]
