"""One robot's servo gains and physical figures, each with its uncertainty: the one source of truth.

A :class:`RobotProfile` is a small TOML file (the shipped default is
``tuner/models/darwin_op/profile.toml``, the published estimates; the model card derives each
figure). It holds, per Dynamixel ID 1..20, the P / I / D gains the robot runs at, and the physical
figures the servo model is built from: the MX-28's motor and firmware figures (supply voltage,
torque constant, winding resistance, back-EMF constant, the firmware's duty-per-error gain and its
duty cap), the gear train's friction, armature and backlash, the torso's centre of mass, the floor
friction and the bus delay. Every figure is a :class:`Figure`: a value, a range ``[low, high]`` that
contains it, and the source it rests on. An identified profile (a fit to a real robot) narrows the
ranges, and may give a joint its own stiffness, damping, friction or armature.

What the servo model needs per joint is *derived* here, from the firmware (model card, "Servo
model"): the MX-28's P term sets the motor's duty cycle, ``duty = H · P · error`` (BAM's duty per
radian per P unit, H ≈ 0.158), capped at ``max_duty``; the motor then gives
``τ = kt/R · (V · duty − ke · ω)``. So

- stiffness ``K = kt · V · H · P / R`` (N·m/rad, proportional to the P gain),
- torque limit ``τ_max = kt · V · max_duty / R`` (the clip on the P term: stall torque at full duty),
- damping ``kt · ke / R`` (back-EMF, at any duty) plus the gear train's viscous friction.

A range of a derived figure is the product of its inputs' extreme ratios (the worst case).

The simulation (:mod:`tuner.sim.model`), the perturbation set (:mod:`tuner.sim.robustness`), deploy
(which writes :meth:`RobotProfile.gains` to the servos) and the UI read the same profile. This
module needs only numpy and the standard library (``tomllib``), so deploy on the robot's PC can read
it. ``tomllib`` only reads: :meth:`RobotProfile.to_toml` writes the small file by hand.
"""

from __future__ import annotations

import functools
import json
import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from tuner import darwin
from tuner.errors import TunerError

PROFILE_FORMAT = "darwin-op-robot-profile"
"""The ``format`` key every profile file carries."""
PROFILE_VERSION = 1
"""The schema version this code reads and writes."""
DEFAULT_PROFILE = Path(__file__).resolve().parent / "models" / "darwin_op" / "profile.toml"
"""The shipped profile: the published estimates, no robot measured."""
MAX_GAIN = 254
"""Largest P / I / D register value of an MX-28 (EM-PID: range 0–254)."""

SAGITTAL_IDS: tuple[int, ...] = (11, 12, 13, 14, 15, 16)
"""Leg pitch servos (hip pitch, knee, ankle pitch): they carry the weight forward/back."""
LATERAL_IDS: tuple[int, ...] = (9, 10, 17, 18)
"""Leg roll servos (hip roll, ankle roll): their sag is the sideways lean the robot shows."""


class ProfileError(TunerError):
    """A robot profile is missing, is not TOML, or holds a figure that is missing or not allowed."""


@dataclass(frozen=True)
class Figure:
    """A physical figure with its uncertainty: ``low <= value <= high``, and where it comes from."""

    value: float
    """The best estimate (nominal); in the unit of the field that holds it."""
    low: float
    """Lower end of the plausible range; same unit."""
    high: float
    """Upper end of the plausible range; same unit."""
    source: str
    """What the figure rests on (a fact tag, a derivation, a fit)."""

    def scaled(self, factor: float, source: str) -> Figure:
        """This figure (value and range) times ``factor`` >= 0, with a new ``source``."""
        return Figure(self.value * factor, self.low * factor, self.high * factor, source)


class Gains(NamedTuple):
    """The MX-28 PID registers of one servo, as deploy writes them (register order D, I, P)."""

    d: int
    """D gain register (address 26); Kd = D·4/1000."""
    i: int
    """I gain register (address 27); Ki = I·1000/2048."""
    p: int
    """P gain register (address 28); Kp = P/8."""


@dataclass(frozen=True)
class Motor:
    """MX-28 motor and firmware figures (the same for all 20 servos)."""

    voltage: Figure
    """Supply voltage at the servos; V."""
    torque_constant: Figure
    """Output-side torque constant kt (through the 193:1 gear); N·m/A."""
    resistance: Figure
    """Winding + driver resistance R; Ω."""
    back_emf_constant: Figure
    """Output-side back-EMF constant ke; V·s/rad."""
    duty_per_p: Figure
    """Firmware duty cycle per radian of position error per P unit (H); 1/rad."""
    max_duty: Figure
    """The firmware's duty-cycle cap; dimensionless."""


@dataclass(frozen=True)
class Gear:
    """Gear-train figures every servo shares unless its ``[servo.N]`` table overrides them."""

    viscous_friction: Figure
    """Viscous friction of the gear train (adds to the back-EMF damping); N·m·s/rad."""
    coulomb_friction: Figure
    """Dry (Coulomb) friction of the gear train; N·m."""
    armature: Figure
    """Reflected rotor inertia; kg·m²."""
    backlash: Figure
    """Total free play at the output; rad."""


@dataclass(frozen=True)
class Torso:
    """The torso's centre of mass (the model's main mass estimate), torso frame T, FLU."""

    com_x: Figure
    """Forward; m."""
    com_y: Figure
    """Left; m."""
    com_z: Figure
    """Up; m."""


@dataclass(frozen=True)
class Floor:
    """The walking surface."""

    friction: Figure
    """Sliding friction coefficient sole–floor; dimensionless."""


@dataclass(frozen=True)
class Bus:
    """Timing between a goal on the bus and the servo acting on it."""

    delay_ticks: Figure
    """Control ticks (8 ms) between the goal being computed and the servo acting on it; count."""


@dataclass(frozen=True)
class Servo:
    """One Dynamixel ID: its gains, and figures measured for this joint alone (None: derived/shared)."""

    p_gain: int
    """P register; 0..254."""
    i_gain: int
    """I register; 0..254."""
    d_gain: int
    """D register; 0..254."""
    stiffness: Figure | None = None
    """Measured stiffness (overrides the derivation from P); N·m/rad."""
    damping: Figure | None = None
    """Measured damping (overrides back-EMF + viscous); N·m·s/rad."""
    coulomb_friction: Figure | None = None
    """Measured dry friction; N·m."""
    armature: Figure | None = None
    """Measured reflected inertia; kg·m²."""


_SECTIONS: dict[str, type] = {"motor": Motor, "gear": Gear, "torso": Torso, "floor": Floor, "bus": Bus}
_SIGNED = {"com_x", "com_y", "com_z"}
"""Figures that may be negative (positions); every other figure must be >= 0."""
_POSITIVE = {f.name for f in fields(Motor)}
"""Figures that must be > 0, range included: stiffness and torque limit are their product or quotient
(a zero resistance would divide by zero, a zero voltage leave no stiffness to feed forward)."""
_GAINS = {"p_gain": 1, "i_gain": 0, "d_gain": 0}
"""The gain registers a servo table holds, each with the lowest value allowed: a P gain of 0 would leave
the servo holding no pose (no stiffness to simulate or feed forward, a leg that folds on the robot)."""
_SERVO_FIGURES = ("stiffness", "damping", "coulomb_friction", "armature")


@dataclass(frozen=True)
class RobotProfile:
    """A DARwIn-OP's gains and servo/mass figures with their ranges (module docstring)."""

    name: str
    """A person's label for the robot (shown by the UI)."""
    motor: Motor
    gear: Gear
    torso: Torso
    floor: Floor
    bus: Bus
    servos: tuple[Servo, ...]
    """Servo IDs 1..20 in order."""

    # --- reading -----------------------------------------------------------------------------

    @staticmethod
    @functools.cache
    def default() -> RobotProfile:
        """The shipped profile (published estimates), read once per process."""
        return RobotProfile.load(DEFAULT_PROFILE)

    @staticmethod
    def load(path: str | Path) -> RobotProfile:
        """Read and check a profile file; :class:`ProfileError` (one line) if it is not a valid one."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ProfileError(f"cannot read the robot profile {path}: {exc}") from exc
        return RobotProfile.from_toml(text, origin=str(path))

    @staticmethod
    def from_toml(text: str, origin: str = "<profile>") -> RobotProfile:
        """Parse and check profile TOML text; ``origin`` names it in error messages."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ProfileError(f"{origin} is not valid TOML: {exc}") from exc
        return _parse(doc, origin)

    # --- what the servo model and deploy need -----------------------------------------------

    def servo(self, servo_id: int) -> Servo:
        """The ``[servo.N]`` entry of Dynamixel ID ``servo_id`` (1..20)."""
        if servo_id not in darwin.JOINT_IDS:
            raise ProfileError(f"servo_id={servo_id!r} is not a DARwIn-OP servo: expected 1..20")
        return self.servos[servo_id - 1]

    def gains(self, servo_id: int) -> Gains:
        """The (D, I, P) registers deploy writes to ``servo_id`` (address 26, the framework's order)."""
        s = self.servo(servo_id)
        return Gains(d=s.d_gain, i=s.i_gain, p=s.p_gain)

    def stiffness(self, servo_id: int) -> Figure:
        """Stiffness of the P term, ``kt·V·H·P/R`` unless measured for this joint; N·m/rad."""
        s = self.servo(servo_id)
        if s.stiffness is not None:
            return s.stiffness
        m = self.motor
        numerator = (m.torque_constant, m.voltage, m.duty_per_p)
        per_p = _product(numerator, (m.resistance,), "kt·V·H/R (firmware duty ∝ P·error)")
        return per_p.scaled(s.p_gain, f"P = {s.p_gain} × {per_p.source}")

    def torque_limit(self) -> Figure:
        """Clip on the P term: the stall torque at the firmware's full duty, ``kt·V·max_duty/R``; N·m."""
        m = self.motor
        return _product((m.torque_constant, m.voltage, m.max_duty), (m.resistance,), "kt·V·max_duty/R")

    def damping(self, servo_id: int) -> Figure:
        """Back-EMF ``kt·ke/R`` plus viscous friction, unless measured for this joint; N·m·s/rad."""
        s = self.servo(servo_id)
        if s.damping is not None:
            return s.damping
        m = self.motor
        emf = _product((m.torque_constant, m.back_emf_constant), (m.resistance,), "kt·ke/R")
        visc = self.gear.viscous_friction
        return Figure(
            emf.value + visc.value, emf.low + visc.low, emf.high + visc.high, "kt·ke/R + viscous friction"
        )

    def coulomb_friction(self, servo_id: int) -> Figure:
        """Dry friction of ``servo_id``; N·m."""
        s = self.servo(servo_id)
        return s.coulomb_friction if s.coulomb_friction is not None else self.gear.coulomb_friction

    def armature(self, servo_id: int) -> Figure:
        """Reflected rotor inertia of ``servo_id``; kg·m²."""
        s = self.servo(servo_id)
        return s.armature if s.armature is not None else self.gear.armature

    def torso_com(self) -> np.ndarray:
        """(3,) nominal torso centre of mass in the torso frame; m."""
        t = self.torso
        return np.array([t.com_x.value, t.com_y.value, t.com_z.value])

    def servo_arrays(self) -> dict[str, np.ndarray]:
        """Nominal per-joint figures in ID order, (20,) each: ``kp`` N·m/rad, ``force_limit`` N·m,
        ``damping`` N·m·s/rad, ``frictionloss`` N·m, ``armature`` kg·m²."""
        ids = darwin.JOINT_IDS
        limit = self.torque_limit().value
        return {
            "kp": np.array([self.stiffness(i).value for i in ids]),
            "force_limit": np.full(len(ids), limit),
            "damping": np.array([self.damping(i).value for i in ids]),
            "frictionloss": np.array([self.coulomb_friction(i).value for i in ids]),
            "armature": np.array([self.armature(i).value for i in ids]),
        }

    def stiffness_range(self, servo_ids: tuple[int, ...]) -> tuple[float, float]:
        """(low, high) stiffness of a joint group as factors of its nominal (the narrowest common
        range of its joints, so a scale drawn from it stays within every joint's range)."""
        lows, highs = [], []
        for i in servo_ids:
            f = self.stiffness(i)
            if f.value > 0:
                lows.append(f.low / f.value)
                highs.append(f.high / f.value)
        return (max(lows), min(highs)) if lows else (1.0, 1.0)

    def with_gains(self, servo_id: int, p: int, i: int = 0, d: int = 0) -> RobotProfile:
        """A copy with ``servo_id``'s gains changed (checked like a file's)."""
        for key, value in zip(_GAINS, (p, i, d), strict=True):
            _check_gain(value, key, f"servo.{servo_id}.{key}", "<with_gains>")
        servos = list(self.servos)
        servos[servo_id - 1] = replace(self.servo(servo_id), p_gain=p, i_gain=i, d_gain=d)
        return replace(self, servos=tuple(servos))

    # --- writing -----------------------------------------------------------------------------

    def to_toml(self) -> str:
        """The profile as TOML text that :meth:`from_toml` reads back to an equal profile."""
        out = [
            "# DARwIn-OP robot profile: servo gains and physical figures, each with its range and source.",
            "# Read by tuner.profile.RobotProfile; the model card (tuner/models/darwin_op/README.md)",
            "# derives every figure. Each figure: key = value, key_range = [low, high], key_source = text.",
            f"format = {_toml_str(PROFILE_FORMAT)}",
            f"version = {PROFILE_VERSION}",
            f"name = {_toml_str(self.name)}",
        ]
        for section in _SECTIONS:
            out += ["", f"[{section}]"]
            group = getattr(self, section)
            for f in fields(group):
                out += _figure_lines(f.name, getattr(group, f.name))
        for servo_id, s in zip(darwin.JOINT_IDS, self.servos, strict=True):
            out += ["", f"[servo.{servo_id}]  # {darwin.JOINT_NAMES[servo_id - 1]}"]
            out += [f"{key} = {getattr(s, key)}" for key in _GAINS]
            for key in _SERVO_FIGURES:
                figure = getattr(s, key)
                if figure is not None:
                    out += _figure_lines(key, figure)
        return "\n".join(out) + "\n"

    def save(self, path: str | Path) -> None:
        """Write :meth:`to_toml` to ``path``."""
        Path(path).write_text(self.to_toml(), encoding="utf-8")


def _product(numerator: tuple[Figure, ...], denominator: tuple[Figure, ...], source: str) -> Figure:
    """Π numerator / Π denominator, with the worst-case range."""
    value = math.prod(f.value for f in numerator) / math.prod(f.value for f in denominator)
    low = math.prod(f.low for f in numerator) / math.prod(f.high for f in denominator)
    high = math.prod(f.high for f in numerator) / math.prod(f.low for f in denominator)
    return Figure(value, low, high, source)


# --- TOML writing (by hand: tomllib only reads) ------------------------------------------------


def _toml_str(text: str) -> str:
    """A TOML basic string (JSON's escapes are valid TOML escapes)."""
    return json.dumps(text, ensure_ascii=False)


def _toml_float(x: float) -> str:
    """A TOML float that reads back to exactly ``x`` (repr round-trips; TOML needs a '.' or 'e')."""
    text = repr(float(x))
    return text if ("." in text or "e" in text) else text + ".0"


def _figure_lines(key: str, f: Figure) -> list[str]:
    return [
        f"{key} = {_toml_float(f.value)}",
        f"{key}_range = [{_toml_float(f.low)}, {_toml_float(f.high)}]",
        f"{key}_source = {_toml_str(f.source)}",
    ]


# --- TOML reading and checks ---------------------------------------------------------------------


def _parse(doc: dict[str, Any], origin: str) -> RobotProfile:
    top = {"format", "version", "name", "servo", *_SECTIONS}
    _no_unknown(doc, top, "", origin)
    if doc.get("format") != PROFILE_FORMAT:
        raise _bad(origin, "format", doc.get("format"), f"expected {PROFILE_FORMAT!r}")
    if doc.get("version") != PROFILE_VERSION:
        raise _bad(origin, "version", doc.get("version"), f"expected {PROFILE_VERSION}")
    name = doc.get("name")
    if not isinstance(name, str) or not name.strip():
        raise _bad(origin, "name", name, "expected a non-empty string")
    groups = {}
    for section, cls in _SECTIONS.items():
        table = _table(doc, section, "", origin)
        names = tuple(f.name for f in fields(cls))
        _no_unknown(table, _figure_keys(names), f"{section}.", origin)
        groups[section] = cls(**{n: _figure(table, n, f"{section}.", origin, required=True) for n in names})
    servo_tables = _table(doc, "servo", "", origin)
    wanted = {str(i) for i in darwin.JOINT_IDS}
    missing = sorted(wanted - set(servo_tables), key=int)
    if missing:
        raise ProfileError(
            f"{origin}: no [servo.N] table for servo ID(s) {', '.join(missing)}: every ID 1..20 needs one"
        )
    _no_unknown(servo_tables, wanted, "servo.", origin)
    servos = []
    for servo_id in darwin.JOINT_IDS:
        prefix = f"servo.{servo_id}."
        table = _table(servo_tables, str(servo_id), "servo.", origin)
        _no_unknown(table, {*_GAINS, *_figure_keys(_SERVO_FIGURES)}, prefix, origin)
        for key in _GAINS:
            if key not in table:
                raise ProfileError(
                    f"{origin}: {prefix}{key} is missing: expected an integer {_GAINS[key]}..{MAX_GAIN}"
                )
        p, i, d = (_check_gain(table[key], key, prefix + key, origin) for key in _GAINS)
        stiffness, damping, coulomb, armature = (
            _figure(table, key, prefix, origin, required=False) for key in _SERVO_FIGURES
        )
        servos.append(Servo(p, i, d, stiffness, damping, coulomb, armature))
    profile = RobotProfile(name=name, servos=tuple(servos), **groups)
    if profile.bus.delay_ticks.value != round(profile.bus.delay_ticks.value):
        raise _bad(origin, "bus.delay_ticks", profile.bus.delay_ticks.value, "must be a whole tick count")
    return profile


def _bad(origin: str, where: str, value: Any, allowed: str) -> ProfileError:
    return ProfileError(f"{origin}: {where}={value!r} is not allowed: {allowed}")


def _figure_keys(names: tuple[str, ...]) -> set[str]:
    return {f"{n}{suffix}" for n in names for suffix in ("", "_range", "_source")}


def _no_unknown(table: dict[str, Any], allowed: set[str], prefix: str, origin: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ProfileError(
            f"{origin}: unknown key {prefix}{unknown[0]}: allowed here are {', '.join(sorted(allowed))}"
        )


def _table(doc: dict[str, Any], key: str, prefix: str, origin: str) -> dict[str, Any]:
    table = doc.get(key)
    if not isinstance(table, dict):
        raise ProfileError(f"{origin}: [{prefix}{key}] is missing or not a table")
    return table


def _check_gain(value: Any, key: str, where: str, origin: str) -> int:
    low = _GAINS[key]
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= MAX_GAIN:
        why = (
            " (P = 0 leaves the servo limp: nothing to stand or walk on)"
            if key == "p_gain" and value == 0
            else ""
        )
        raise _bad(origin, where, value, f"expected an integer {low}..{MAX_GAIN}{why}")
    return value


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _figure(table: dict[str, Any], key: str, prefix: str, origin: str, *, required: bool) -> Figure | None:
    where = prefix + key
    present = [k for k in (key, f"{key}_range", f"{key}_source") if k in table]
    if not present and not required:
        return None
    if len(present) < 3:
        lacking = sorted({key, f"{key}_range", f"{key}_source"} - set(present))
        raise ProfileError(
            f"{origin}: {prefix}{lacking[0]} is missing: each figure needs value, _range and _source"
        )
    value, rng, source = table[key], table[f"{key}_range"], table[f"{key}_source"]
    if not _number(value):
        raise _bad(origin, where, value, "expected a finite number")
    if not (isinstance(rng, list) and len(rng) == 2 and all(_number(v) for v in rng)):
        raise _bad(origin, f"{where}_range", rng, "expected [low, high], two numbers")
    low, high = float(rng[0]), float(rng[1])
    if low > high:
        raise _bad(origin, f"{where}_range", rng, "expected [low, high] with low <= high")
    if key in _POSITIVE and low <= 0:
        raise _bad(origin, where, value, f"must be > 0, and so must its range {rng}")
    if key not in _SIGNED and min(value, low) < 0:
        raise _bad(origin, where, value, f"must be >= 0, and so must its range {rng}")
    if not low <= value <= high:
        raise _bad(origin, where, value, f"must lie within its range [{low}, {high}]")
    if not isinstance(source, str) or not source.strip():
        raise _bad(origin, f"{where}_source", source, "expected a non-empty string")
    return Figure(float(value), low, high, source)
