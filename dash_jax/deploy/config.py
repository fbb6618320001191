"""The deploy configuration: a TOML file, read and validated before anything starts.

    [link]                       # pymavlink connection strings (protocol.py)
    px4 = "udpin:127.0.0.1:14540"
    mocap = "udpin:127.0.0.1:14570"
    baud = 921600                # of a serial link ("/dev/ttyTHS1")
    heartbeat_timeout_s = 1.5    # PX4 sends 1 Hz: 1.5 missed periods is a loss
    wait_for_vehicle_s = 30.0    # first heartbeat and a fresh state, else exit

    [rates]
    attitude_hz = 200.0          # the MPC runs at 1 / MPCConfig.dt (one source)

    [limits]
    tick_budget_ms = 30.0        # a tick past this is a deadline miss (logged, counted)
    max_tick_ms = 60.0           # a tick running past this: the tick_overrun failsafe
    max_state_age_ms = 100.0     # older state (or none): the stale_state failsafe
    max_tilt_deg = 60.0          # tilt of the measured state: the tilt_limit failsafe
    warmup_ticks = 30            # timed before arming; p99 over the budget: no arming

    [controller]
    actuation_latency_ms = 7.5   # measured latency to the actuators (MPCConfig)
    rotor_time_constant_ms = 30.0  # the inner loop's rotor-lag lead (0: off)
    float32 = false
    compilation_cache = "~/.cache/dash_jax/xla"

    [task]
    scenario = "hop"             # scenarios.SCENARIOS
    duration_s = 20.0            # then a planned landing and disarm

    [failsafe]
    fallback_s = 0.3             # the controller's fallback command, then ...
    landing_speed_mps = 0.5      # ... a landing at this sink rate ...
    landed_s = 0.3               # ... ramping the thrust to idle after touchdown ...
    landing_timeout_s = 6.0      # ... disarming then, or after this long blind

    [leg]
    sensor = ""                  # "" : kinematic estimate; a NAMED_VALUE_FLOAT name

    [log]
    folder = "deploy_logs"

    [debug]                      # fault injection for tests and benchmarks
    slow_tick_ms = 0.0           # extra time added to every MPC tick ...
    slow_tick_after_s = 0.0      # ... from this long after arming
    raise_after_s = 0.0          # the controller raises from this long after arming (0: never)

Every section and key is optional (the defaults above); an unknown section or key, a
wrong type or a value out of range raises `ConfigError` naming it, with the file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib

from dash_jax import mpc, scenarios, sim
from dash_jax.deploy import protocol

_MPC = mpc.MPCConfig()


class ConfigError(ValueError):
    """A deploy configuration that cannot be used; the message names the key."""


def _positive(v):
    return v > 0


def _nonnegative(v):
    return v >= 0


@dataclasses.dataclass(frozen=True)
class DeployConfig:
    """The validated configuration (the module docstring lists every key and unit)."""

    px4: str = "udpin:" + protocol.PX4_URL
    mocap: str = "udpin:" + protocol.MOCAP_URL
    baud: int = 921600
    heartbeat_timeout_s: float = 1.5
    wait_for_vehicle_s: float = 30.0
    attitude_hz: float = 200.0
    tick_budget_ms: float = _MPC.dt * 1e3
    max_tick_ms: float = 2 * _MPC.dt * 1e3
    max_state_age_ms: float = _MPC.max_state_age * 1e3
    max_tilt_deg: float = 60.0
    warmup_ticks: int = 30
    actuation_latency_ms: float = 7.5
    rotor_time_constant_ms: float = sim.MOTOR_TIME_CONSTANT * 1e3
    float32: bool = False
    compilation_cache: str = "~/.cache/dash_jax/xla"
    scenario: str = "hop"
    duration_s: float = 20.0
    fallback_s: float = 0.3
    landing_speed_mps: float = 0.5
    landing_timeout_s: float = 6.0
    landed_s: float = 0.3
    leg_sensor: str = ""
    log_folder: str = "deploy_logs"
    slow_tick_ms: float = 0.0
    slow_tick_after_s: float = 0.0
    raise_after_s: float = 0.0

    @property
    def mpc_config(self) -> mpc.MPCConfig:
        """The controller's settings: MPCConfig's defaults with the measured latency and
        the stale-state limit of this file."""
        return dataclasses.replace(_MPC, actuation_latency=self.actuation_latency_ms * 1e-3,
                                   max_state_age=self.max_state_age_ms * 1e-3)

    @property
    def mpc_period(self) -> float:
        return self.mpc_config.dt


# (section, key) -> (field, type, rule, rule text); the one table of the file format
_KEYS = {
    ("link", "px4"): ("px4", str, None, "a pymavlink connection string"),
    ("link", "mocap"): ("mocap", str, None, "a pymavlink connection string"),
    ("link", "baud"): ("baud", int, _positive, "> 0"),
    ("link", "heartbeat_timeout_s"): ("heartbeat_timeout_s", float, _positive, "> 0"),
    ("link", "wait_for_vehicle_s"): ("wait_for_vehicle_s", float, _positive, "> 0"),
    ("rates", "attitude_hz"): ("attitude_hz", float, lambda v: 50 <= v <= 1000,
                               "in [50, 1000] Hz"),
    ("limits", "tick_budget_ms"): ("tick_budget_ms", float, _positive, "> 0"),
    ("limits", "max_tick_ms"): ("max_tick_ms", float, _positive, "> 0"),
    ("limits", "max_state_age_ms"): ("max_state_age_ms", float, _positive, "> 0"),
    ("limits", "max_tilt_deg"): ("max_tilt_deg", float, lambda v: 0 < v < 180,
                                 "in (0, 180) deg"),
    ("limits", "warmup_ticks"): ("warmup_ticks", int, lambda v: v >= 5, ">= 5"),
    ("controller", "actuation_latency_ms"): (
        "actuation_latency_ms", float, lambda v: 0 <= v <= _MPC.dt * 1e3,
        f"in [0, {_MPC.dt * 1e3:g}] ms (at most one MPC tick)"),
    ("controller", "rotor_time_constant_ms"): ("rotor_time_constant_ms", float,
                                               lambda v: 0 <= v <= 200, "in [0, 200] ms"),
    ("controller", "float32"): ("float32", bool, None, "true or false"),
    ("controller", "compilation_cache"): ("compilation_cache", str, None, "a folder"),
    ("task", "scenario"): ("scenario", str, lambda v: v in scenarios.SCENARIOS,
                           f"one of {sorted(scenarios.SCENARIOS)}"),
    ("task", "duration_s"): ("duration_s", float, _positive, "> 0"),
    ("failsafe", "fallback_s"): ("fallback_s", float, _nonnegative, ">= 0"),
    ("failsafe", "landing_speed_mps"): ("landing_speed_mps", float,
                                        lambda v: 0.05 <= v <= 1.5, "in [0.05, 1.5] m/s"),
    ("failsafe", "landing_timeout_s"): ("landing_timeout_s", float, _positive, "> 0"),
    ("failsafe", "landed_s"): ("landed_s", float, _positive, "> 0"),
    ("leg", "sensor"): ("leg_sensor", str, lambda v: len(v) <= 10,
                        "a NAMED_VALUE_FLOAT name of at most 10 characters, or \"\""),
    ("log", "folder"): ("log_folder", str, lambda v: v != "", "a folder"),
    ("debug", "slow_tick_ms"): ("slow_tick_ms", float, _nonnegative, ">= 0"),
    ("debug", "slow_tick_after_s"): ("slow_tick_after_s", float, _nonnegative, ">= 0"),
    ("debug", "raise_after_s"): ("raise_after_s", float, _nonnegative, ">= 0 (0: never)"),
}
_SECTIONS = sorted({s for s, _ in _KEYS})


def _coerce(value, kind):
    """value as kind (int -> float allowed), or None where the TOML type is wrong."""
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, kind) and kind in (str, bool):
        return value
    return None


def from_dict(data: dict, source: str = "<dict>", base: str = ".") -> DeployConfig:
    """A DeployConfig from the parsed TOML tables; relative folders are taken relative to
    `base` (the file's folder). Raises ConfigError naming the key."""
    values = {}
    for section, table in data.items():
        if section not in _SECTIONS:
            raise ConfigError(f"{source}: unknown section [{section}] (known: "
                              f"{', '.join(_SECTIONS)})")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section}] must be a table")
        for key, value in table.items():
            if (section, key) not in _KEYS:
                known = sorted(k for s, k in _KEYS if s == section)
                raise ConfigError(f"{source}: unknown key {section}.{key} (known in "
                                  f"[{section}]: {', '.join(known)})")
            field, kind, rule, text = _KEYS[(section, key)]
            v = _coerce(value, kind)
            if v is None or (kind is float and not math.isfinite(v)):
                raise ConfigError(f"{source}: {section}.{key} must be a finite "
                                  f"{kind.__name__}, got {value!r}")
            if rule is not None and not rule(v):
                raise ConfigError(f"{source}: {section}.{key} must be {text}, got {value!r}")
            values[field] = v
    for field in ("log_folder", "compilation_cache"):
        if field in values:
            values[field] = os.path.join(base, os.path.expanduser(values[field]))
    config = DeployConfig(**values)
    if config.max_tick_ms < config.tick_budget_ms:
        raise ConfigError(f"{source}: limits.max_tick_ms ({config.max_tick_ms:g}) must be "
                          f">= limits.tick_budget_ms ({config.tick_budget_ms:g})")
    if config.max_state_age_ms < 1e3 / config.attitude_hz:
        raise ConfigError(f"{source}: limits.max_state_age_ms must be at least one attitude "
                          f"period ({1e3 / config.attitude_hz:g} ms)")
    return config


def load(path: str) -> DeployConfig:
    """Read and validate the TOML file at `path` (ConfigError on any problem)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"deploy configuration {path!r} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return from_dict(data, path, os.path.dirname(os.path.abspath(path)))


__all__ = ["DeployConfig", "ConfigError", "load", "from_dict"]
