"""The 3-D view: the servo's disc and brake (Fig. 5), or the two-link arm (Fig. 10).

Servo: a disc (a CD, 60 mm radius) turns about the vertical axis at the measured angle;
a dark stripe marks its angle, a translucent green marker on the rim the reference;
under the disc the brake pad rises towards it and turns from grey to red as the
friction level grows, and its lever tilts. Dynamixel: the proximal link (0.19 m) is
fixed, the distal link (0.06 m) turns at the measured angle, a translucent ghost shows
the reference, and the distal joint (its brake) reddens with friction.

Z is up (viser's cylinders stand along z). Shadows are off: a browser without a GPU
draws every shadow pass on the CPU, and the view is redrawn at the refresh rate.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import viser

from afcbench.scenario import PlantModel

__all__ = ["BenchScene", "ServoScene", "ArmScene", "make_scene", "friction_colour"]

_GREY = (150, 150, 150)
_RED = (220, 40, 30)
_REFERENCE = (40, 200, 80)
_NO_SHADOW = {"cast_shadow": False, "receive_shadow": False}


def _about_z(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0))


def _about_x(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2.0), math.sin(angle / 2.0), 0.0, 0.0)


def friction_colour(fraction: float) -> tuple[int, int, int]:
    """Grey at no friction to red at the top of the range."""
    f = min(max(fraction, 0.0), 1.0)
    r, g, b = (int(round(a + (b - a) * f)) for a, b in zip(_GREY, _RED, strict=True))
    return (r, g, b)


class _Parts:
    """The scene's primitives, all without shadows."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self.scene = scene

    def box(self, name: str, **kwargs: Any) -> Any:
        return self.scene.add_box(name, **_NO_SHADOW, **kwargs)

    def cylinder(self, name: str, **kwargs: Any) -> Any:
        return self.scene.add_cylinder(name, **_NO_SHADOW, **kwargs)

    def sphere(self, name: str, **kwargs: Any) -> Any:
        return self.scene.add_icosphere(name, **_NO_SHADOW, **kwargs)


class BenchScene(ABC):
    """A 3-D view updated from the newest measurement."""

    def __init__(self, *, friction_max: float, unit: str) -> None:
        self.friction_max = friction_max
        self.unit = unit
        self._last: tuple[float, float, float] | None = None

    def update(self, *, position: float, reference: float | None, friction_level: float) -> None:
        """Move the view to the measured ``position`` (rad), ``reference`` and friction level."""
        reference = position if reference is None else reference
        key = (round(position, 4), round(reference, 4), round(friction_level, 4))
        if key == self._last:
            return
        self._last = key
        self._draw(position, reference, friction_level, min(max(friction_level / self.friction_max, 0.0), 1.0))

    @abstractmethod
    def _draw(self, position: float, reference: float, friction_level: float, fraction: float) -> None: ...


class ServoScene(BenchScene):
    """The disc, its angle stripe, the reference marker and the brake."""

    DISC_RADIUS = 0.06
    PAD_RADIUS = 0.045
    PAD_TRAVEL = 0.008
    """the pad's gap below the disc with no friction, m (it touches at full range)"""
    LEVER_LENGTH = 0.06

    def __init__(self, server: viser.ViserServer, *, friction_max: float, unit: str) -> None:
        super().__init__(friction_max=friction_max, unit=unit)
        parts = _Parts(server.scene)
        server.scene.add_grid("/grid", width=0.3, height=0.3, cell_size=0.02, section_size=0.1,
                              position=(0.0, 0.0, -0.055))
        parts.cylinder("/motor", radius=0.02, height=0.04, color=(60, 60, 70), position=(0.0, 0.0, -0.035))
        self.disc = server.scene.add_frame("/disc", show_axes=False)
        parts.cylinder("/disc/cd", radius=self.DISC_RADIUS, height=0.0015, color=(205, 212, 228), radial_segments=64)
        parts.cylinder("/disc/hub", radius=0.0075, height=0.004, color=(90, 90, 100))
        parts.box("/disc/stripe", color=(25, 25, 30), dimensions=(self.DISC_RADIUS - 0.012, 0.005, 0.0016),
                  position=((self.DISC_RADIUS + 0.012) / 2.0, 0.0, 0.0012))
        self.reference = server.scene.add_frame("/reference", show_axes=False)
        parts.sphere("/reference/marker", radius=0.0055, color=_REFERENCE, opacity=0.55,
                     position=(self.DISC_RADIUS + 0.008, 0.0, 0.0))
        parts.box("/reference/tick", color=_REFERENCE, opacity=0.55, dimensions=(0.016, 0.003, 0.003),
                  position=(self.DISC_RADIUS - 0.006, 0.0, 0.003))
        # The brake: a pad under the rim on the -y side, on a lever reaching out along -y.
        self.brake = server.scene.add_frame("/brake", show_axes=False, position=(0.0, -self.PAD_RADIUS, 0.0))
        self.pad = parts.box("/brake/pad", color=_GREY, dimensions=(0.016, 0.02, 0.008))
        self.lever = parts.box("/brake/lever", color=(75, 75, 85), dimensions=(0.006, self.LEVER_LENGTH, 0.004))
        self.label = server.scene.add_label("/brake/label", "brake", position=(0.0, -0.07, -0.01),
                                            font_screen_scale=0.9)
        server.initial_camera.position = (0.1, -0.15, 0.11)
        server.initial_camera.look_at = (0.0, -0.015, -0.01)
        self._draw(0.0, 0.0, 0.0, 0.0)

    def _draw(self, position: float, reference: float, friction_level: float, fraction: float) -> None:
        self.disc.wxyz = _about_z(position)
        self.reference.wxyz = _about_z(reference)
        pad_top = -0.00075 - self.PAD_TRAVEL * (1.0 - fraction)  # touches the disc's underside at full range
        self.pad.position = (0.0, 0.0, pad_top - 0.004)
        self.pad.color = friction_colour(fraction)
        tilt = 0.12 * fraction  # the lever pushed up at its far end
        self.lever.wxyz = _about_x(tilt)
        self.lever.position = (0.0, -self.LEVER_LENGTH / 2.0, pad_top - 0.010 - 0.5 * self.LEVER_LENGTH * math.sin(tilt))
        self.label.text = f"brake {friction_level:.2f} {self.unit}"


class ArmScene(BenchScene):
    """The 2-DOF arm: a fixed proximal link and the moving distal link of Fig. 10/11."""

    PROXIMAL = 0.19
    DISTAL = 0.06

    def __init__(self, server: viser.ViserServer, *, friction_max: float, unit: str) -> None:
        super().__init__(friction_max=friction_max, unit=unit)
        parts = _Parts(server.scene)
        server.scene.add_grid("/grid", width=0.5, height=0.4, cell_size=0.05, section_size=0.1,
                              position=(0.1, 0.0, -0.05))
        parts.cylinder("/base", radius=0.025, height=0.05, color=(50, 50, 60), position=(0.0, 0.0, -0.025))
        parts.box("/proximal", color=(30, 90, 160), dimensions=(self.PROXIMAL, 0.02, 0.012),
                  position=(self.PROXIMAL / 2.0, 0.0, 0.0))
        self.joint = parts.cylinder("/joint", radius=0.014, height=0.03, color=_GREY, position=(self.PROXIMAL, 0.0, 0.0))
        self.distal = server.scene.add_frame("/distal", show_axes=False, position=(self.PROXIMAL, 0.0, 0.012))
        parts.box("/distal/link", color=(240, 150, 30), dimensions=(self.DISTAL, 0.014, 0.01),
                  position=(self.DISTAL / 2.0, 0.0, 0.0))
        parts.sphere("/distal/tip", radius=0.008, color=(240, 150, 30), position=(self.DISTAL, 0.0, 0.0))
        self.ghost = server.scene.add_frame("/ghost", show_axes=False, position=(self.PROXIMAL, 0.0, 0.024))
        parts.box("/ghost/link", color=_REFERENCE, dimensions=(self.DISTAL, 0.014, 0.01), opacity=0.35,
                  position=(self.DISTAL / 2.0, 0.0, 0.0))
        self.label = server.scene.add_label("/joint/label", "distal joint", position=(0.0, 0.035, 0.0))
        server.initial_camera.position = (0.05, -0.3, 0.3)
        server.initial_camera.look_at = (0.15, 0.0, 0.0)
        self._draw(0.0, 0.0, 0.0, 0.0)

    def _draw(self, position: float, reference: float, friction_level: float, fraction: float) -> None:
        self.distal.wxyz = _about_z(position)
        self.ghost.wxyz = _about_z(reference)
        self.joint.color = friction_colour(fraction)
        self.label.text = f"distal joint, friction {friction_level:.3f}"


def make_scene(server: viser.ViserServer, *, model: PlantModel, friction_max: float, unit: str) -> BenchScene:
    """The view for the scenario's plant model (the mass gets the servo's disc)."""
    server.scene.configure_default_lights(cast_shadow=False)
    if PlantModel(model) is PlantModel.DYNAMIXEL:
        return ArmScene(server, friction_max=friction_max, unit=unit)
    return ServoScene(server, friction_max=friction_max, unit=unit)
