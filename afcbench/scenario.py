"""Scenario files (SPEC §2): TOML in, frozen dataclasses out, every key checked.

A scenario may name several runs to compare, as ``[[runs]]`` tables that override
keys of the base scenario (``label`` plus any dotted keys, e.g.
``controller.P = 5.0``). :meth:`Scenario.runs` expands them; a scenario without
``[[runs]]`` is one run.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Any

from afcbench.errors import ScenarioError

__all__ = [
    "Scenario",
    "PlantSettings",
    "FrictionSettings",
    "ReferenceSettings",
    "ControllerSettings",
    "SensorConfig",
    "PlantModel",
    "nominal_poles",
    "load_scenario",
    "parse_scenario",
    "builtin_scenarios",
    "parse_override",
    "apply_overrides",
]


class PlantModel(str, Enum):
    SERVO = "servo"
    DYNAMIXEL = "dynamixel"
    MASS = "mass"


_PLANT_DEFAULTS = {
    PlantModel.SERVO: {"km": 17.8, "tau": 0.124, "u_limit": None},
    PlantModel.DYNAMIXEL: {"km": 7.87, "tau": 0.011, "u_limit": 1.0},
    PlantModel.MASS: {"m": 0.007, "b": 0.056, "u_limit": None},
}


@dataclass(frozen=True, kw_only=True)
class PlantSettings:
    model: PlantModel
    km: float | None = None
    tau: float | None = None
    m: float | None = None
    b: float | None = None
    u_limit: float | None = None
    position0: float = 0.0
    velocity0: float = 0.0

    @property
    def mass(self) -> float:
        """The nominal inertia m of eq. (1)/(5): tau/km for servo and dynamixel."""
        if self.model is PlantModel.MASS:
            return float(self.m)  # type: ignore[arg-type]
        return float(self.tau) / float(self.km)  # type: ignore[arg-type]

    @property
    def viscous(self) -> float:
        """The nominal viscous coefficient b: 1/km for servo and dynamixel."""
        if self.model is PlantModel.MASS:
            return float(self.b)  # type: ignore[arg-type]
        return 1.0 / float(self.km)  # type: ignore[arg-type]


@dataclass(frozen=True, kw_only=True)
class FrictionSettings:
    kc: tuple[tuple[float, float], ...]
    model: str = "coulomb"


@dataclass(frozen=True, kw_only=True)
class ReferenceSettings:
    points: tuple[tuple[float, float], ...]
    repeat: bool = False


def nominal_poles(*, alpha: float | None, lambda_: float, omega: float | None, zeta: float | None) -> tuple[float, float]:
    """``(a1, a0)`` of ``s^2 + a1 s + a0``: real poles ``-alpha, -lambda`` (eq. 5), or complex
    ones from ``omega`` and ``zeta`` (then lambda is only the update law's)."""
    if omega is not None:
        zeta = 1.0 if zeta is None else zeta
        return 2.0 * zeta * omega, omega**2
    if alpha is None:
        raise ScenarioError("controller: give alpha (poles -alpha, -lambda) or omega and zeta")
    return alpha + lambda_, alpha * lambda_


@dataclass(frozen=True, kw_only=True)
class ControllerSettings:
    scheme: str
    Ts: float
    P: float
    epsilon: float
    lambda_: float
    alpha: float | None = None
    omega: float | None = None
    zeta: float | None = None
    kp: float | None = None
    kd: float | None = None
    ki: float | None = None
    filter_reference: bool = True
    kc_hat0: float = 0.0

    @property
    def poles(self) -> tuple[float, float]:
        """``(a1, a0)`` of the nominal closed loop s^2 + a1 s + a0 (eq. 5, 48)."""
        return nominal_poles(alpha=self.alpha, lambda_=self.lambda_, omega=self.omega, zeta=self.zeta)


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    velocity: str = "true"
    quantization: float = 0.0
    noise_std: float = 0.0
    delay: int = 0
    seed: int = 0


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str
    duration: float
    plant: PlantSettings
    friction: FrictionSettings
    reference: ReferenceSettings
    controller: ControllerSettings
    sensor: SensorConfig
    description: str = ""
    label: str = ""
    run_tables: tuple[dict[str, Any], ...] = ()
    overrides: tuple[tuple[str, Any], ...] = ()
    """``--set`` overrides; they win over ``[[runs]]`` keys too"""
    source: str = ""
    """where it came from: a path or ``builtin:NAME``"""
    data: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    """the validated TOML table (without ``runs``), for metadata and re-expansion"""

    def runs(self) -> list[Scenario]:
        """One scenario per ``[[runs]]`` entry (the scenario itself when there are none)."""
        if not self.run_tables:
            return [self]
        result = []
        for i, table in enumerate(self.run_tables):
            table = dict(table)
            label = str(table.pop("label", f"run {i + 1}"))
            merged = apply_overrides(_deep_merge(self.data, table), self.overrides)
            merged.pop("runs", None)
            run = parse_scenario(merged, source=f"{self.source} [runs #{i + 1}]")
            result.append(_replace_label(run, label))
        return result

    def to_toml_dict(self) -> dict[str, Any]:
        """The scenario as a TOML-ready table (including its runs)."""
        data = copy.deepcopy(self.data)
        if self.run_tables:
            data["runs"] = [dict(t) for t in self.run_tables]
        return data


def _replace_label(scenario: Scenario, label: str) -> Scenario:
    return replace(scenario, label=label)


# ---------------------------------------------------------------------------------------
# Validation helpers: every message names the dotted key and the bad value.


def _fail(key: str, message: str) -> ScenarioError:
    return ScenarioError(f"{key}: {message}")


def _number(key: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(key, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise _fail(key, f"must be finite, got {value}")
    if positive and value <= 0.0:
        raise _fail(key, f"must be > 0, got {value:g}")
    if nonneg and value < 0.0:
        raise _fail(key, f"must be >= 0, got {value:g}")
    return value


def _bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise _fail(key, f"expected true or false, got {value!r}")
    return value


def _string(key: str, value: Any, choices: Iterable[str] | None = None) -> str:
    if not isinstance(value, str):
        raise _fail(key, f"expected a string, got {value!r}")
    if choices is not None:
        choices = list(choices)
        if value not in choices:
            raise _fail(key, f"unknown value {value!r}; expected one of {', '.join(choices)}")
    return value


def _integer(key: str, value: Any, *, nonneg: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(key, f"expected an integer, got {value!r}")
    if nonneg and value < 0:
        raise _fail(key, f"must be >= 0, got {value}")
    return value


def _pairs(key: str, value: Any, *, nonneg_values: bool = False) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list) or not value:
        raise _fail(key, f"expected a non-empty list of [time, value] pairs, got {value!r}")
    pairs = []
    for i, item in enumerate(value):
        if not isinstance(item, list) or len(item) != 2:
            raise _fail(f"{key}[{i}]", f"expected [time, value], got {item!r}")
        t = _number(f"{key}[{i}][0]", item[0], nonneg=True)
        v = _number(f"{key}[{i}][1]", item[1], nonneg=nonneg_values)
        if pairs and t < pairs[-1][0]:
            raise _fail(f"{key}[{i}]", f"times must be non-decreasing ({t:g} after {pairs[-1][0]:g})")
        pairs.append((t, v))
    return tuple(pairs)


def _table(key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _fail(key, f"expected a table, got {value!r}")
    return value


def _check_keys(section: str, table: dict[str, Any], allowed: Iterable[str], required: Iterable[str] = ()) -> None:
    allowed = set(allowed)
    for name in table:
        if name not in allowed:
            where = f"{section}.{name}" if section else name
            raise _fail(where, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for name in required:
        if name not in table:
            where = f"{section}.{name}" if section else name
            raise _fail(where, "missing required key")


# ---------------------------------------------------------------------------------------


def _parse_plant(table: dict[str, Any]) -> PlantSettings:
    _check_keys("plant", table, ("model", "km", "tau", "m", "b", "u_limit", "position0", "velocity0"), ("model",))
    model = PlantModel(_string("plant.model", table["model"], [m.value for m in PlantModel]))
    values: dict[str, Any] = dict(_PLANT_DEFAULTS[model])
    wrong = {"km", "tau"} if model is PlantModel.MASS else {"m", "b"}
    for name in wrong & table.keys():
        raise _fail(f"plant.{name}", f"does not apply to model {model.value!r}")
    for name in ("km", "tau", "m"):
        if name in table:
            values[name] = _number(f"plant.{name}", table[name], positive=True)
    if "b" in table:
        values["b"] = _number("plant.b", table["b"], nonneg=True)
    if "u_limit" in table:
        values["u_limit"] = _number("plant.u_limit", table["u_limit"], positive=True)
    for name in ("position0", "velocity0"):
        if name in table:
            values[name] = _number(f"plant.{name}", table[name])
    return PlantSettings(model=model, **values)


def _parse_friction(table: dict[str, Any]) -> FrictionSettings:
    _check_keys("friction", table, ("kc", "model"), ("kc",))
    kc = table["kc"]
    if isinstance(kc, list):
        steps = _pairs("friction.kc", kc, nonneg_values=True)
    else:
        steps = ((0.0, _number("friction.kc", kc, nonneg=True)),)
    model = _string("friction.model", table.get("model", "coulomb"), ["coulomb"])
    return FrictionSettings(kc=steps, model=model)


def _parse_reference(table: dict[str, Any]) -> ReferenceSettings:
    _check_keys("reference", table, ("points", "repeat"), ("points",))
    points = _pairs("reference.points", table["points"])
    repeat = _bool("reference.repeat", table.get("repeat", False))
    if repeat and points[-1][0] <= points[0][0]:
        raise _fail("reference.repeat", "a repeating reference needs points spanning a positive time")
    return ReferenceSettings(points=points, repeat=repeat)


SCHEMES = ("adaptive", "sgn", "integral", "none")


def _parse_controller(table: dict[str, Any]) -> ControllerSettings:
    allowed = (
        "scheme", "Ts", "alpha", "lambda", "omega", "zeta", "kp", "kd", "ki", "P", "epsilon",
        "filter_reference", "kc_hat0",
    )
    _check_keys("controller", table, allowed, ("scheme", "Ts", "lambda", "P", "epsilon"))
    values: dict[str, Any] = {
        "scheme": _string("controller.scheme", table["scheme"], SCHEMES),
        "Ts": _number("controller.Ts", table["Ts"], positive=True),
        "lambda_": _number("controller.lambda", table["lambda"], positive=True),
        "P": _number("controller.P", table["P"], nonneg=True),
        "epsilon": _number("controller.epsilon", table["epsilon"], nonneg=True),
    }
    for name in ("alpha", "omega"):
        if name in table:
            values[name] = _number(f"controller.{name}", table[name], positive=True)
    if "zeta" in table:
        values["zeta"] = _number("controller.zeta", table["zeta"], positive=True)
    for name in ("kp", "kd", "ki", "kc_hat0"):
        if name in table:
            values[name] = _number(f"controller.{name}", table[name], nonneg=True)
    if "filter_reference" in table:
        values["filter_reference"] = _bool("controller.filter_reference", table["filter_reference"])
    if "alpha" in values and "omega" in values:
        raise _fail("controller.omega", "give either alpha (real poles) or omega/zeta (complex poles), not both")
    if "alpha" not in values and "omega" not in values:
        raise _fail("controller.alpha", "missing: give alpha (poles -alpha, -lambda) or omega and zeta")
    if "zeta" in values and "omega" not in values:
        raise _fail("controller.zeta", "only applies with controller.omega")
    return ControllerSettings(**values)


def _parse_sensor(table: dict[str, Any]) -> SensorConfig:
    _check_keys("sensor", table, ("velocity", "quantization", "noise_std", "delay", "seed"))
    return SensorConfig(
        velocity=_string("sensor.velocity", table.get("velocity", "true"), ["true", "difference"]),
        quantization=_number("sensor.quantization", table.get("quantization", 0.0), nonneg=True),
        noise_std=_number("sensor.noise_std", table.get("noise_std", 0.0), nonneg=True),
        delay=_integer("sensor.delay", table.get("delay", 0), nonneg=True),
        seed=_integer("sensor.seed", table.get("seed", 0), nonneg=True),
    )


def parse_scenario(data: dict[str, Any], *, source: str = "<table>") -> Scenario:
    """Validate a scenario table (as TOML gives it) into a :class:`Scenario`."""
    try:
        return _parse(data, source)
    except ScenarioError as err:
        raise ScenarioError(f"scenario {source}: {err}") from None


def _parse(data: dict[str, Any], source: str) -> Scenario:
    _check_keys(
        "", data,
        ("name", "description", "duration", "plant", "friction", "reference", "controller", "sensor", "runs"),
        ("duration", "plant", "friction", "reference", "controller"),
    )
    sections = {name: _table(name, data[name]) for name in ("plant", "friction", "reference", "controller")}
    sensor = _parse_sensor(_table("sensor", data.get("sensor", {})))
    runs = data.get("runs", [])
    if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
        raise _fail("runs", "expected an array of tables ([[runs]])")
    scenario = Scenario(
        name=_string("name", data.get("name", Path(source).stem)),
        description=_string("description", data.get("description", "")),
        duration=_number("duration", data["duration"], positive=True),
        plant=_parse_plant(sections["plant"]),
        friction=_parse_friction(sections["friction"]),
        reference=_parse_reference(sections["reference"]),
        controller=_parse_controller(sections["controller"]),
        sensor=sensor,
        run_tables=tuple(runs),
        source=source,
        data={k: copy.deepcopy(v) for k, v in data.items() if k != "runs"},
    )
    if scenario.controller.Ts > scenario.duration:
        raise _fail("controller.Ts", f"{scenario.controller.Ts:g} s is longer than the duration")
    # Check every run now, so that a bad [[runs]] entry fails at load, before anything runs.
    for i, table in enumerate(runs):
        if "label" in table:
            _string(f"runs[{i}].label", table["label"])
        overrides = {k: v for k, v in table.items() if k != "label"}
        if "runs" in overrides:
            raise _fail(f"runs[{i}].runs", "runs cannot be nested")
        try:
            _parse(_deep_merge(scenario.data, overrides), source)
        except ScenarioError as err:
            raise _fail(f"runs[{i}]", str(err)) from None
    return scenario


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    merged = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


# ---------------------------------------------------------------------------------------
# Loading, built-ins and --set overrides.


def builtin_scenarios() -> dict[str, str]:
    """Built-in scenario names and their one-line descriptions."""
    result = {}
    for entry in sorted(resources.files("afcbench.scenarios").iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            result[entry.name[:-5]] = str(data.get("description", "")).strip().splitlines()[0:1][0] if data.get("description") else ""
    return result


def _read_table(name_or_path: str | Path) -> tuple[dict[str, Any], str]:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists() or "/" in str(name_or_path):
        if not path.is_file():
            raise ScenarioError(f"scenario file {path} does not exist")
        text = path.read_text(encoding="utf-8")
        source = str(path)
    else:
        entry = resources.files("afcbench.scenarios").joinpath(f"{name_or_path}.toml")
        if not entry.is_file():
            names = ", ".join(builtin_scenarios())
            raise ScenarioError(f"no built-in scenario named {name_or_path!r} (built-in: {names})")
        text = entry.read_text(encoding="utf-8")
        source = f"builtin:{name_or_path}"
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario {source}: not valid TOML: {err}") from err


def parse_override(text: str) -> tuple[str, Any]:
    """``"controller.P=5"`` -> ``("controller.P", 5)``; the value is read as TOML, else a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {text!r}: expected key=value, e.g. controller.scheme=sgn")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def apply_overrides(data: dict[str, Any], overrides: Iterable[tuple[str, Any]]) -> dict[str, Any]:
    """A copy of ``data`` with each dotted key set to its value."""
    data = copy.deepcopy(data)
    for key, value in overrides:
        parts = key.split(".")
        node = data
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ScenarioError(f"--set {key}: {'.'.join(parts[: i + 1])} is not a table")
            node = child
        node[parts[-1]] = value
    return data


def load_scenario(
    name_or_path: str | Path,
    *,
    overrides: Iterable[str | tuple[str, Any]] = (),
    transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> Scenario:
    """Load a scenario by built-in name or path, apply ``--set`` overrides, validate it."""
    data, source = _read_table(name_or_path)
    pairs = [parse_override(o) if isinstance(o, str) else o for o in overrides]
    data = apply_overrides(data, pairs)
    if transform is not None:
        data = transform(data)
    return replace(parse_scenario(data, source=source), overrides=tuple(pairs))
