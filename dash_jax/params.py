"""Physical parameters of DASH, the Ducted Aerial Spring Hopper.

`DashParams` is a frozen pytree: every field is a traced leaf, so parameters can be
vmapped over (robustness sweeps) and differentiated (system identification).

Mass properties are not typed in. `component_layout()` places each item of the paper's
component table (Table I, 3272 g in all) as a simple solid along the robot's axis, and
`mass_properties()` sums them with the parallel-axis theorem. The body frame has its
origin at the COM of the rigid part (everything but the moving lower leg) with the leg
fully extended, z along the thrust axis (up), x and y through the vanes.

Leg coordinate: `s` = compression of the prismatic leg along body +z [m]; s = 0 is the
full-extension stop, s = leg_travel the compression stop. The spring force on `s` is
`-k (s - spring_rest)`; spring_rest < 0 means the spring is preloaded against the
extension stop, as on a pogo stick, so in flight the leg rests on its stop instead of
ringing (see the docstring of `DashParams.spring_rest`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np

G0 = 9.81  # [m/s^2]
INCH = 0.0254  # [m]


class Component(NamedTuple):
    """One solid of the layout. Positions are along the robot axis, foot at z = 0.

    shape: 'point', 'rod' (along z, length dims[0]), 'shell' (thin cylinder, radius
    dims[0], height dims[1]), 'cylinder' (solid, radius dims[0], height dims[1]),
    'box' (dims = full sizes x, y, z), 'disc' (thin, radius dims[0]).
    `moving` marks the parts carried by the slide joint (lower leg and foot).
    """

    name: str
    mass: float  # [kg]
    shape: str
    dims: tuple
    position: tuple  # [m], (x, y, z) of the solid's centre, foot at the origin
    moving: bool = False


def component_layout() -> tuple[Component, ...]:
    """The component table of the paper placed along a 4 ft (1.219 m) robot.

    Masses are Table I's. Positions are a documented guess at the CAD: the paper gives
    only total height (4 ft) and duct radius (10 in). The foot is at z = 0 with the leg
    fully extended; the duct occupies z = 0.80..1.10 m; electronics and battery sit on
    the axis above the fans, the IMU on top (paper: "top-mounted IMU").
    """
    r_duct = 10 * INCH
    return (
        # Leg, 542 g: the carbon tube below the pulleys and the foot move with the slide
        # (150 g: a 0.45 m tube of ~110 g plus a 40 g rubber foot); the pulley carriage,
        # spring anchors and guide sleeve (392 g) are fixed to the body.
        Component("lower leg + foot", 0.150, "cylinder", (0.01, 0.45), (0.0, 0.0, 0.225), True),
        Component("leg guide + pulleys", 0.392, "rod", (0.40,), (0.0, 0.0, 0.60)),
        Component("vanes", 0.110, "shell", (0.12, 0.08), (0.0, 0.0, 0.78)),
        Component("servos", 0.092, "shell", (0.15, 0.03), (0.0, 0.0, 0.80)),
        Component("duct body", 0.609, "shell", (r_duct, 0.30), (0.0, 0.0, 0.95)),
        Component("ESCs", 0.148, "shell", (0.15, 0.05), (0.0, 0.0, 0.86)),
        Component("motor (lower)", 0.200, "cylinder", (0.045, 0.05), (0.0, 0.0, 0.91)),
        Component("motor (upper)", 0.200, "cylinder", (0.045, 0.05), (0.0, 0.0, 1.01)),
        Component("propeller (lower)", 0.017, "disc", (5 * INCH,), (0.0, 0.0, 0.94)),
        Component("propeller (upper)", 0.017, "disc", (5 * INCH,), (0.0, 0.0, 0.98)),
        Component("wire harness", 0.670, "cylinder", (0.10, 0.40), (0.0, 0.0, 0.95)),
        Component("battery", 0.467, "box", (0.16, 0.05, 0.045), (0.0, 0.0, 1.125)),
        Component("computer", 0.111, "box", (0.09, 0.09, 0.02), (0.0, 0.0, 1.16)),
        Component("flight controller", 0.039, "box", (0.05, 0.05, 0.015), (0.0, 0.0, 1.18)),
        Component("IMU", 0.050, "box", (0.05, 0.04, 0.02), (0.0, 0.0, 1.205)),
    )


def _solid_inertia(c: Component) -> np.ndarray:
    """Inertia of one solid about its own centre, axes aligned with the body."""
    m = c.mass
    if c.shape == "point":
        return np.zeros((3, 3))
    if c.shape == "rod":
        (length,) = c.dims
        i = m * length**2 / 12.0
        return np.diag([i, i, 0.0])
    if c.shape == "shell":
        r, height = c.dims
        i = m * (r**2 / 2.0 + height**2 / 12.0)
        return np.diag([i, i, m * r**2])
    if c.shape == "cylinder":
        r, height = c.dims
        i = m * (3 * r**2 + height**2) / 12.0
        return np.diag([i, i, m * r**2 / 2.0])
    if c.shape == "disc":
        (r,) = c.dims
        return np.diag([m * r**2 / 4.0, m * r**2 / 4.0, m * r**2 / 2.0])
    if c.shape == "box":
        a, b, h = c.dims
        return m / 12.0 * np.diag([b**2 + h**2, a**2 + h**2, a**2 + b**2])
    raise ValueError(f"component {c.name!r}: unknown shape {c.shape!r}")


def mass_properties(components) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass [kg], COM (3,) [m] and inertia about the COM (3, 3) [kg m^2] of a set."""
    mass = sum(c.mass for c in components)
    com = sum(c.mass * np.asarray(c.position) for c in components) / mass
    inertia = np.zeros((3, 3))
    for c in components:
        r = np.asarray(c.position) - com
        inertia += _solid_inertia(c) + c.mass * (r @ r * np.eye(3) - np.outer(r, r))
    return mass, com, inertia


def _field(default, doc):
    return dataclasses.field(default=default, metadata={"doc": doc})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DashParams:
    """Physical parameters. Every field is an array leaf (traced under jit).

    Build the default robot with `DashParams.default()`; change a value with
    `dataclasses.replace(p, spring_stiffness=900.0)`, then call `validate()`.
    """

    # --- rigid body (all but the moving lower leg), body frame at its COM ---------------
    body_mass: float = _field(0.0, "[kg] rigid part: everything but lower leg + foot")
    body_inertia: np.ndarray = _field(None, "(3, 3) [kg m^2] about the body origin (its COM)")
    # --- moving lower leg + foot, carried by the slide joint along body +z --------------
    leg_mass: float = _field(0.0, "[kg] lower leg + foot (moves with s)")
    leg_inertia: np.ndarray = _field(None, "(3, 3) [kg m^2] about the leg's own COM")
    leg_com: np.ndarray = _field(None, "(3,) [m] leg COM in body frame at s = 0")
    foot_offset: np.ndarray = _field(None, "(3,) [m] foot point in body frame at s = 0")
    # --- spring leg --------------------------------------------------------------------
    spring_stiffness: float = _field(
        1500.0,
        "[N/m] elastic-tubing spring. Not in the paper: the stance half-period "
        "pi*sqrt(m/k) ~ 0.14 s spans ~5 MPC knots, and with the travel below the leg "
        "stores a passive 0.3 m drop (13 J) without bottoming out (21 J capacity).",
    )
    spring_damping: float = _field(
        3.0,
        "[N s/m] tubing hysteresis and pulley friction: damping ratio ~0.02 on the body "
        "mass, typical of latex tubing.",
    )
    spring_rest: float = _field(
        -0.01,
        "[m] spring rest position in the leg coordinate. -1 cm: a 15 N preload against the "
        "extension stop, half the weight, so the leg sits on its stop in flight (a light "
        "foot on a free spring would ring at ~16 Hz, beyond what a 0.03 s model resolves).",
    )
    leg_travel: float = _field(0.15, "[m] compression stop; the extension stop is s = 0")
    # --- environment ---------------------------------------------------------------------
    friction: float = _field(0.8, "[-] Coulomb coefficient, rubber foot on a lab floor")
    gravity: float = _field(G0, "[m/s^2]")
    # --- actuation (paper eqs. 1-4) ------------------------------------------------------
    c1: float = _field(
        8.3e-6,
        "[N/(rad/s)^2] upper propeller. Gemfan 1050 on a 977 KV motor at 6S reaches "
        "~1900 rad/s loaded and ~30 N static thrust: 30/1900^2.",
    )
    c2: float = _field(
        7.1e-6, "[N/(rad/s)^2] lower propeller, ~85 % of the upper one in its wake"
    )
    c3: float = _field(
        1.2e-7, "[N m/(rad/s)^2] coaxial drag-torque coefficient, ~c_Q/c_T*R of a 10 in prop"
    )
    c4: float = _field(
        56.0,
        "[m/kg] vane coefficient of F_i = 0.5 rho A c4 T_p alpha_i. Momentum theory gives "
        "V_o^2 = T_p/(rho A_exit), so c4 = C_L_alpha/(rho A_exit) = 3.5/(1.225*0.0507).",
    )
    air_density: float = _field(1.225, "[kg/m^3] sea level, 15 C")
    vane_area: float = _field(0.0072, "[m^2] one vane, 12 cm x 6 cm")
    vane_arm_l: float = _field(
        None,
        "[m] paper's l: lever of a vane force for roll/pitch, i.e. the vane's depth below "
        "the COM (from the layout)",
    )
    vane_arm_h: float = _field(
        0.12, "[m] paper's h: lever of a vane force for yaw, its distance from the thrust axis"
    )
    motor_speed_min: float = _field(
        400.0, "[rad/s] idle speed under which the ESCs lose sync (sets the minimum thrust)"
    )
    motor_speed_max: float = _field(1900.0, "[rad/s] loaded top speed at 6S")
    vane_angle_max: float = _field(
        0.35, "[rad] servo limit, 20 deg: the small-angle vane model holds up to about here"
    )
    esc_pwm_offset: float = _field(1000.0, "[us] PWM pulse at zero speed")
    esc_pwm_gain: float = _field(
        0.5, "[us/(rad/s)] affine ESC map: 1000 us + 0.5 us per rad/s, full speed at 1950 us"
    )
    pwm_min: float = _field(1000.0, "[us]")
    pwm_max: float = _field(2000.0, "[us]")
    # --- geometry for plots and obstacle distances -----------------------------------------
    duct_radius: float = _field(10 * INCH, "[m] paper: 10 in")
    height: float = _field(4 * 12 * INCH, "[m] paper: 4 ft, foot to top")

    @staticmethod
    def default() -> DashParams:
        """The robot of the paper, mass properties from `component_layout()`."""
        comps = component_layout()
        rigid = [c for c in comps if not c.moving]
        moving = [c for c in comps if c.moving]
        mb, cb, ib = mass_properties(rigid)
        ml, cl, il = mass_properties(moving)
        # vane aerodynamic centre: the vane shell's centre
        vane_z = next(c.position[2] for c in comps if c.name == "vanes")
        return DashParams(
            body_mass=mb,
            body_inertia=ib,
            leg_mass=ml,
            leg_inertia=il,
            leg_com=cl - cb,
            foot_offset=np.array([0.0, 0.0, 0.0]) - cb,
            vane_arm_l=float(cb[2] - vane_z),
        )

    # --- derived quantities (jit-friendly properties) ----------------------------------
    @property
    def total_mass(self):
        return self.body_mass + self.leg_mass

    @property
    def thrust_coefficient(self):
        """c1 + c2: propeller thrust per (rad/s)^2 at equal speeds (paper, Sec. VI)."""
        return self.c1 + self.c2

    @property
    def thrust_min(self):
        """[N] the minimum thrust that keeps the motors spinning (idle speed)."""
        return self.thrust_coefficient * self.motor_speed_min**2

    @property
    def thrust_max(self):
        return self.thrust_coefficient * self.motor_speed_max**2

    @property
    def vane_gain(self):
        """0.5 rho A c4: vane force per newton of propeller thrust per radian."""
        return 0.5 * self.air_density * self.vane_area * self.c4

    # --- files ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Every field as a JSON-ready value (floats and nested lists)."""
        return {f.name: np.asarray(getattr(self, f.name), float).tolist()
                for f in dataclasses.fields(self)}

    @staticmethod
    def from_dict(values: dict) -> DashParams:
        """`DashParams.default()` with the fields named in `values` replaced, validated.
        An unknown name or a value of the wrong shape raises ValueError: a parameter file
        from another version must not load silently."""
        base = DashParams.default()
        known = {f.name for f in dataclasses.fields(base)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown DashParams fields {unknown}; known: {sorted(known)}")
        changes = {}
        for name, value in values.items():
            array = np.asarray(value, float)
            shape = np.shape(getattr(base, name))
            if array.shape != shape:
                raise ValueError(f"DashParams.{name} must have shape {shape}, got "
                                 f"{array.shape}")
            changes[name] = array if shape else float(array)
        return dataclasses.replace(base, **changes).validate()

    def save(self, path: str, **extra) -> None:
        """Write a JSON file {"params": every field, **extra} (extra: JSON-ready notes,
        e.g. the identification's uncertainties) that `DashParams.load` reads."""
        import json

        with open(path, "w") as f:
            json.dump({"params": self.to_dict(), **extra}, f, indent=1)

    @staticmethod
    def load(path: str) -> DashParams:
        """The parameters of a JSON file: {"params": {field: value}} (as `save` and
        `dash-jax identify` write it) or a flat {field: value}; fields it does not name
        keep their defaults (`from_dict`)."""
        import json

        with open(path) as f:
            data = json.load(f)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a parameter file holds a JSON object")
        values = data["params"] if isinstance(data.get("params"), dict) else data
        try:
            return DashParams.from_dict(values)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

    def astype(self, dtype) -> DashParams:
        """Every leaf cast to `dtype` (e.g. float32 for GPU batches)."""
        return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=dtype), self)

    # --- checks ------------------------------------------------------------------------
    def validate(self) -> DashParams:
        """Raise `ValueError` naming the field and value of anything unphysical.

        Runs on concrete values (outside jit). Returns self so calls can chain.
        """
        for f in dataclasses.fields(self):
            try:
                value = np.asarray(getattr(self, f.name), dtype=float)
            except (TypeError, ValueError):
                raise ValueError(
                    f"DashParams.{f.name} must be a number or array, got "
                    f"{getattr(self, f.name)!r} (use DashParams.default())"
                ) from None
            if not np.all(np.isfinite(value)):
                raise ValueError(f"DashParams.{f.name} must be finite, got {value!r}")
        positive = (
            "body_mass leg_mass spring_stiffness leg_travel gravity c1 c2 c4 air_density "
            "vane_area vane_arm_l vane_arm_h motor_speed_min motor_speed_max "
            "vane_angle_max esc_pwm_gain duct_radius height"
        ).split()
        for name in positive:
            value = float(getattr(self, name))
            if not value > 0:
                raise ValueError(f"DashParams.{name} must be positive, got {value!r}")
        for name in ("spring_damping", "friction", "c3"):
            value = float(getattr(self, name))
            if value < 0:
                raise ValueError(f"DashParams.{name} must be non-negative, got {value!r}")
        for name in ("body_inertia", "leg_inertia"):
            inertia = np.asarray(getattr(self, name), dtype=float)
            if inertia.shape != (3, 3):
                raise ValueError(f"DashParams.{name} must be 3x3, got shape {inertia.shape}")
            if not np.allclose(inertia, inertia.T, atol=1e-12):
                raise ValueError(f"DashParams.{name} must be symmetric, got {inertia!r}")
            eig = np.linalg.eigvalsh(inertia)
            if eig.min() <= 0.0:
                raise ValueError(
                    f"DashParams.{name} must be positive definite, eigenvalues {eig!r}"
                )
            if 2 * eig.max() > eig.sum() + 1e-12:
                raise ValueError(
                    f"DashParams.{name} violates the triangle inequality, eigenvalues {eig!r}"
                )
        for name in ("leg_com", "foot_offset"):
            if np.shape(getattr(self, name)) != (3,):
                raise ValueError(f"DashParams.{name} must have shape (3,)")
        for lo, hi in (
            ("motor_speed_min", "motor_speed_max"),
            ("pwm_min", "pwm_max"),
        ):
            if not float(getattr(self, lo)) < float(getattr(self, hi)):
                raise ValueError(
                    f"DashParams.{lo} = {float(getattr(self, lo))!r} must be below "
                    f"{hi} = {float(getattr(self, hi))!r}"
                )
        if self.spring_rest > self.leg_travel:
            raise ValueError(
                f"DashParams.spring_rest = {float(self.spring_rest)!r} lies beyond the "
                f"compression stop leg_travel = {float(self.leg_travel)!r}: the spring "
                "would pull the leg shut"
            )
        if not float(self.thrust_max) > float(self.total_mass * self.gravity):
            raise ValueError(
                f"DashParams: thrust_max = {float(self.thrust_max):.2f} N cannot lift the "
                f"weight {float(self.total_mass * self.gravity):.2f} N (check c1, c2, "
                "motor_speed_max)"
            )
        for name, speed in (("motor_speed_min", self.motor_speed_min),
                            ("motor_speed_max", self.motor_speed_max)):
            pwm = self.esc_pwm_offset + self.esc_pwm_gain * speed
            if not self.pwm_min <= pwm <= self.pwm_max:
                raise ValueError(
                    f"DashParams.{name} = {float(speed)!r} maps to PWM {float(pwm)!r} us, "
                    f"outside [pwm_min, pwm_max] = [{float(self.pwm_min)}, "
                    f"{float(self.pwm_max)}]"
                )
        return self


def describe(params: DashParams) -> str:
    """A table of every field with its value and the reasoning behind it."""
    lines = []
    for f in dataclasses.fields(params):
        value = np.asarray(getattr(params, f.name))
        text = np.array2string(value, precision=5, suppress_small=True).replace("\n", "")
        lines.append(f"{f.name:18s} {text:40s} {f.metadata.get('doc', '')}")
    lines.append(f"{'total_mass':18s} {float(params.total_mass):.4f}")
    lines.append(f"{'thrust_min/max':18s} {float(params.thrust_min):.3f} / "
                 f"{float(params.thrust_max):.3f} N")
    return "\n".join(lines)


__all__ = ["DashParams", "Component", "component_layout", "mass_properties", "describe",
           "G0"]
