"""A scenario's plant as the emulator presents it: exact physics behind a sensor.

:class:`EmulatedPlant` is shared by the offline simulator, the lockstep bench and the
wall-clock emulator, so every mode samples and advances the plant the same way.
"""

from __future__ import annotations

from afcbench.messages import PlantState
from afcbench.scenario import PlantModel, Scenario
from plant_emulator.friction import FrictionSchedule
from plant_emulator.plant import Plant, PlantParameters
from plant_emulator.sensor import Sensor, SensorSettings, VelocitySource

__all__ = ["EmulatedPlant"]


def _parameters(scenario: Scenario) -> PlantParameters:
    p = scenario.plant
    if p.model is PlantModel.MASS:
        return PlantParameters.mass(m=float(p.m), b=float(p.b), u_limit=p.u_limit)
    return PlantParameters.servo(km=float(p.km), tau=float(p.tau), u_limit=p.u_limit)


class EmulatedPlant:
    """Plant + friction schedule + sensor of one scenario."""

    __slots__ = ("plant", "sensor", "measured_position", "measured_velocity")

    def __init__(self, scenario: Scenario) -> None:
        self.plant = Plant(
            _parameters(scenario),
            friction=FrictionSchedule(scenario.friction.kc),
            position=scenario.plant.position0,
            velocity=scenario.plant.velocity0,
        )
        s = scenario.sensor
        self.sensor = Sensor(
            SensorSettings(
                velocity=VelocitySource(s.velocity), quantization=s.quantization,
                noise_std=s.noise_std, delay=s.delay, seed=s.seed,
            ),
            Ts=scenario.controller.Ts,
        )
        self.measured_position = self.plant.position
        self.measured_velocity = self.plant.velocity

    def sample(self) -> tuple[float, float]:
        """Read the sensor now: ``(position, velocity)`` as the controller sees them."""
        plant = self.plant
        position, velocity = self.sensor.measure(plant.position, plant.velocity)
        self.measured_position = position
        self.measured_velocity = velocity
        return position, velocity

    def state(self, seq: int) -> PlantState:
        """``plant/state`` of the last :meth:`sample`."""
        plant = self.plant
        kc = plant.friction.level_at(plant.t)
        return PlantState(
            t=plant.t, position=self.measured_position, velocity=self.measured_velocity,
            friction_level=kc, friction_force=plant.friction_force, stuck=plant.stuck, seq=seq,
        )

    def apply(self, u: float, *, until: float) -> None:
        """Drive the plant with ``u`` from now until plant time ``until``."""
        self.plant.advance(until, u)

    def set_friction_level(self, kc: float) -> None:
        """The brake lever: kc is ``kc`` from the plant's present instant on."""
        self.plant.friction.set_level(kc, at=self.plant.t)
