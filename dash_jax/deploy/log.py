"""The deploy log: one JSON object per line, flushed as written, so that a run cut off
at any point leaves a log that reads back (all but a half-written last line).

Records (`kind`):
- "header": the configuration, the scenario, the MPC period, the attitude period, the
  controller's parameters (`DashParams` fields);
- "tick" (one per MPC tick): t [s since arming], state_time [s], x (15,), thrust [N],
  vanes (4,) [rad], orientation (4,), status, solver_status, iterations, cost,
  predicted_contact (N+1,), solve_ms (the compiled step), tick_ms (the whole tick),
  late (tick_ms over the budget);
- "att" (one per attitude tick): t, phase, x (15,) the assembled state, age_ms of its
  oldest part, thrust [N] (of the speed sent), vanes (4,) [rad] sent, controls (8,)
  (SET_ACTUATOR_CONTROL_TARGET), period_ms, and where measured latency_att_ms (newest
  attitude packet in -> this packet out) and latency_mpc_ms (the state packet a new MPC
  command was computed from, in -> the first packet out carrying it);
- "event": t, event (e.g. "armed", "failsafe", "landing", "disarmed"), reason and
  details;
- "footer": the run's summary.

`read(path)` returns a `DeployLog` of numpy arrays; `to_result` makes it a `sim.SimResult`
(the measured state at the attitude rate standing in for the plant's), so that
`dash-jax replay LOG` gives a run the same summary and plots as a simulation.
"""

from __future__ import annotations

import json
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, plants, sim, state
from dash_jax import task as task_lib

CONTACT_LEG = 2e-3  # [m] leg compression above which the foot counts as on the ground


def _plain(value):
    if isinstance(value, (np.ndarray, jnp.ndarray)):
        return np.asarray(value).tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


class LogWriter:
    """Thread-safe appender of records to a JSON-lines file (NaN written as NaN)."""

    def __init__(self, path: str):
        self.path = path
        self._file = open(path, "w", buffering=1)  # line-buffered: every record flushed
        self._lock = threading.Lock()

    def write(self, kind: str, **fields):
        line = json.dumps({"kind": kind, **{k: _plain(v) for k, v in fields.items()}})
        with self._lock:
            if not self._file.closed:
                self._file.write(line + "\n")

    def close(self):
        with self._lock:
            self._file.close()


class DeployLog(NamedTuple):
    """A read log. header, footer (dicts; footer None if the run was cut off), events
    (list of dicts), ticks and att: {field: array} over the MPC and attitude records."""

    header: dict
    footer: dict | None
    events: list
    ticks: dict
    att: dict


def _stack(records):
    """{field: array} over records of one kind (which all have the same fields): float
    arrays where the values are numbers or lists of numbers, else object arrays."""
    out = {}
    for key in (records[0] if records else ()):
        if key == "kind":
            continue
        values = [r.get(key, np.nan) for r in records]
        try:
            out[key] = np.asarray(values, float)
        except (TypeError, ValueError):
            out[key] = np.asarray(values, dtype=object)
    return out


def read(path: str) -> DeployLog:
    """Read a deploy log; a half-written last line (a run killed while writing) is
    dropped. Raises ValueError if the file has no header."""
    header, footer, events, ticks, att = None, None, [], [], []
    with open(path) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}:{i + 1}: not a log record") from None
        kind = record.get("kind")
        if kind == "header":
            header = record
        elif kind == "footer":
            footer = record
        elif kind == "event":
            events.append(record)
        elif kind == "tick":
            ticks.append(record)
        elif kind == "att":
            att.append(record)
    if header is None:
        raise ValueError(f"{path}: no header record: not a deploy log")
    return DeployLog(header, footer, events, _stack(ticks), _stack(att))


def to_result(log: DeployLog, task: task_lib.Task, mpc_dt: float) -> sim.SimResult:
    """The armed part of a run (attitude records with t >= 0) as a `sim.SimResult`:
    X the assembled (measured) state at the attitude rate, thrust the thrust of the
    speed sent, vanes as sent, mode foot contact (leg compression > `CONTACT_LEG`),
    step_status OK, speed_command the rotor speed sent (the thrust's inversion with the
    controller's c1 + c2), body_clearance and keep_out of the measured state with the
    controller's parameters; tick arrays from the MPC records (solve_time: the compiled
    step's wall time)."""
    att, ticks = log.att, log.ticks
    if not att:
        raise ValueError("the log has no attitude records: the run never started")
    keep = att["t"] >= 0
    X = np.asarray(att["x"][keep], float)
    if X.shape[0] == 0:
        raise ValueError("the log ends before the vehicle was armed")
    t = att["t"][keep]
    params = task.params
    safe = np.where(np.all(np.isfinite(X), axis=1, keepdims=True), X,
                    np.asarray(state.make_state()))
    Xj = jnp.asarray(safe)
    clearance = np.asarray(jax.vmap(lambda x: plants.body_clearance(
        params, task.terrain, x))(Xj))
    energy, keep_out, ref_p, ref_v = jax.device_get(sim.traces(params, task, Xj,
                                                               jnp.asarray(t)))
    armed_ticks = ticks["t"] >= 0 if ticks else np.zeros(0, bool)

    def tick(name, dtype=float):
        return (np.asarray(ticks[name][armed_ticks], dtype) if ticks
                else np.zeros(0, dtype))

    dt = float(np.median(np.diff(t))) if t.size > 1 else log.header["attitude_dt"]
    return sim.SimResult(
        t=t, X=X, thrust=att["thrust"][keep], vanes=np.asarray(att["vanes"][keep], float),
        mode=(state.leg(X) > CONTACT_LEG).astype(np.int32),
        step_status=np.zeros(X.shape[0], np.int32), body_clearance=clearance,
        energy=np.asarray(energy), reference=np.asarray(ref_p),
        reference_velocity=np.asarray(ref_v),
        status=tick("status", np.int32), solver_status=tick("solver_status", np.int32),
        iterations=tick("iterations"), cost=tick("cost"),
        solve_time=tick("solve_ms") * 1e-3,
        predicted_contact=(np.asarray(ticks["predicted_contact"][armed_ticks], bool)
                           if ticks else np.zeros((0, 1), bool)),
        keep_out=np.asarray(keep_out), obstacles=sim.obstacle_zones(task.obstacles),
        thrust_min=float(params.thrust_min),
        plant_dt=dt, mpc_dt=mpc_dt,
        speed_command=np.asarray(actuation.motor_speed_for_thrust(
            params, jnp.asarray(att["thrust"][keep], float))))


def params_record(params) -> dict:
    """The DashParams fields as JSON-ready values (the header's)."""
    return params.to_dict()


def header_params(header: dict):
    """The controller's `DashParams` recorded in a log's header."""
    from dash_jax.params import DashParams

    return DashParams.from_dict(header["params"])


__all__ = ["LogWriter", "DeployLog", "read", "to_result", "params_record", "header_params",
           "CONTACT_LEG"]
