"""Every walking-controller parameter of the thesis in one frozen dataclass (SI units, angles in rad).

The defaults are a gait that walks on our MuJoCo model in every run of the perturbation set, with
the per-tick controller's feed-forward and balance feedback on (tuner/control.py);
:meth:`GaitParams.thesis_best_trial` is the thesis' best trial (Table 4.2, test 15; DESIGN.md §3)
and :data:`THESIS_BEST_TRIAL` lists where the two differ. Both apply the errata: z_c is the pendulum
height h_p at θkf = 40° (errata 2); in the thesis trial the first half step lasts 0.8 s like T0
(errata 13) and the swing parameters c_g and α, which the thesis never gives, are sane starts
(errata 5).

Each field carries ``metadata = {"doc", "unit", "range"}`` so the CLI and the UI can build their
inputs from :func:`dataclasses.fields`; string fields carry ``"choices"`` instead of a numeric range
(their ``"range"`` is ``None``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import tomllib
from dataclasses import dataclass, field
from typing import Any

from tuner import darwin
from tuner.errors import FileFormatError, ParameterError

_DEG = math.pi / 180.0


def pendulum_height(knee_flexion: float) -> float:
    """Ankle-to-hip distance of a leg bent by ``knee_flexion`` (thesis Eq. 3.6, law of cosines); m."""
    a = darwin.LEG_LINK
    return math.sqrt(2.0 * a * a * (1.0 - math.cos(math.pi - knee_flexion)))


_THESIS_ZC = round(pendulum_height(40.0 * _DEG), 4)
"""h_p(θkf = 40°) = 0.1748 m, the value that reproduces the printed preview gains (errata 2)."""


def _num(default: float | int, doc: str, unit: str, lo: float, hi: float) -> Any:
    return field(default=default, metadata={"doc": doc, "unit": unit, "range": (lo, hi)})


def _choice(default: str, doc: str, choices: tuple[str, ...]) -> Any:
    return field(default=default, metadata={"doc": doc, "unit": "", "range": None, "choices": choices})


@dataclass(frozen=True)
class GaitParams:
    """The parameters of one gait; change one with :func:`dataclasses.replace` (validated again)."""

    stride_length: float = _num(
        0.18,
        "Stride length S_x: how far the swing foot moves forward per step (thesis S_i,x; walking speed "
        "is S_x/(2T)); m",
        "m",
        -0.12,
        0.20,
    )
    stride_width: float = _num(
        0.0,
        "Stride width S_y: sideways move of the swing foot per step (thesis S_i,y, Eq. 3.2); 0 keeps the "
        "feet s_w = 0.074 m apart, positive walks left at S_y/(2T); m",
        "m",
        -0.04,
        0.04,
    )
    step_period: float = _num(0.43, "Step period T of every full step (thesis T); s", "s", 0.25, 2.0)
    init_period: float = _num(
        0.576,
        "Initialisation period T0: double support that shifts the ZMP onto the left foot (S0); s",
        "s",
        0.2,
        5.0,
    )
    first_step_fraction: float = _num(
        0.5, "First step S1 as a fraction of the stride (thesis S1 = f_l/2 = half a stride); 1", "1", 0.0, 1.0
    )
    first_step_period: float = _num(
        0.69, "Period of the first (half) step S1 (errata 13: 0.8 s in the trials); s", "s", 0.25, 2.0
    )
    num_steps: int = _num(
        20,
        "Number of swing steps of a finite walk, counting the first half step and the closing half step; 1",
        "1",
        2,
        1000,
    )
    zmp_offset: float = _num(
        0.021,
        "ZMP reference offset δ towards the outer side of the stance foot (Eq. 3.5); m",
        "m",
        -0.02,
        0.03,
    )
    body_pitch: float = _num(
        15.7 * _DEG,
        "Desired body pitch θbp_d, positive leans forward (Eq. 3.42); rad",
        "rad",
        -20 * _DEG,
        30 * _DEG,
    )
    com_offset: float = _num(
        -0.003,
        "CoM offset ν added to the CoM trajectory in y, positive = left (Eq. 3.45); m",
        "m",
        -0.03,
        0.03,
    )
    knee_flexion: float = _num(
        53.3 * _DEG, "Desired stance knee flexion θkf (Eq. 3.44); rad", "rad", 5 * _DEG, 80 * _DEG
    )
    knee_gain: float = _num(
        0.10, "Knee flexion gain K_kf, per 8 ms tick (Eq. 3.44; 0.1 ≈ 76 ms time constant); 1", "1", 0.0, 1.0
    )
    body_pitch_gain: float = _num(
        0.05, "Body pitch gain K_bp, per tick (Eq. 3.43; 0.05 ≈ 156 ms time constant); 1", "1", 0.0, 1.0
    )
    ground_clearance: float = _num(
        0.015,
        "Ground clearance c_g: swing ankle height in midswing (§2.3; not given in the thesis); m",
        "m",
        0.0,
        0.08,
    )
    swing_fraction: float = _num(
        0.185,
        "Swing fraction α: share of single support spent in initial and in terminal swing (§2.3); 1",
        "1",
        0.05,
        0.5,
    )
    sample_time: float = _num(
        0.008, "Sample time Ts of the controller (one servo frame); s", "s", 0.001, 0.02
    )
    preview_time: float = _num(
        1.6, "Preview horizon of the ZMP preview controller (§2.2.1); s", "s", 0.2, 4.0
    )
    qe: float = _num(0.1, "Preview controller weight Qe on the ZMP error (Eq. 2.14); 1", "1", 1e-4, 1e4)
    r: float = _num(1e-6, "Preview controller weight R on the jerk increment (Eq. 2.14); 1", "1", 1e-10, 1e-1)
    zc: float = _num(
        _THESIS_ZC,
        "Cart height z_c of the cart-table model; default h_p(40°) = 0.1748 (errata 2), not re-derived when "
        "knee_flexion changes; m",
        "m",
        0.05,
        0.5,
    )
    timing: str = _choice(
        "fixed",
        "DS/SS split: 'zmp' = where the planned ZMP enters/leaves the stance sole (Eq. 3.47), 'fixed' = "
        "double_support_ratio",
        ("zmp", "fixed"),
    )
    double_support_ratio: float = _num(
        0.085,
        "Share of each step in double support when timing='fixed' (half before, half after); 1",
        "1",
        0.0,
        0.9,
    )
    swing_profile: str = _choice(
        "servo",
        "Swing path: 'thesis' = the three-part ellipse path (§2.3), 'smooth' = minimum-jerk, zero speed at "
        "lift-off and touch-down, 'servo' = the thesis path re-timed so every joint stays within 0.9 × the "
        "MX-28 no-load speed (what cannot is listed as a violation)",
        ("thesis", "smooth", "servo"),
    )

    hip_yaw: str = _choice(
        "level",
        "Hip yaw: 'zero' = held at 0 as in the thesis (the torso yaws ~3° per step as a by-product), 'level' "
        "= used to keep torso and swing sole square to the stance foot",
        ("zero", "level"),
    )

    # --- the per-tick controller (tuner/control.py): feed-forward and IMU balance feedback -------
    feedforward: str = _choice(
        "on",
        "Compliance + lag feed-forward: 'on' adds to each servo goal the deflection its planned load "
        "will cause (inverse-dynamics torque / the profile's stiffness), sent the profile's bus delay early",
        ("off", "on"),
    )
    feedforward_gain: float = _num(
        0.95,
        "Share of the planned load deflection added to the goals when feedforward = 'on'; 1",
        "1",
        0.0,
        1.5,
    )
    balance: str = _choice(
        "on",
        "IMU balance feedback: 'on' corrects the support legs' ankle (and hip) pitch and roll every tick "
        "from the gyro and the accelerometer's tilt, against what the plan makes the IMU read",
        ("off", "on"),
    )
    balance_tilt_gain: float = _num(
        0.6,
        "Ankle correction per radian of torso tilt error (gyro integrated, held to the accelerometer's tilt "
        "at low frequency) against the plan's; 1",
        "1",
        0.0,
        3.0,
    )
    balance_rate_gain: float = _num(
        0.08, "Ankle correction per rad/s of torso angular rate (gyro); s", "s", 0.0, 0.5
    )
    balance_hip_gain: float = _num(
        0.0, "Stance hip correction per rad/s of torso angular rate (gyro); s", "s", 0.0, 0.5
    )
    balance_limit: float = _num(
        6.0 * _DEG, "Largest balance correction of any joint (clipped); rad", "rad", 0.0, 20.0 * _DEG
    )
    balance_cutoff: float = _num(
        8.0, "Cut-off of the first-order low-pass on the gyro and the tilt; Hz", "Hz", 0.5, 50.0
    )

    def __post_init__(self) -> None:
        # Store plain Python numbers (numpy scalars, TOML ints, UI floats like 20.0 for an int field),
        # so the parameters stay hashable, comparable and JSON-safe; anything else fails validate().
        # An int too large for a float (a TOML or CLI 10**400) is left as it is for validate() to refuse.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata["range"] is None or isinstance(value, bool) or not isinstance(value, numbers.Real):
                continue
            try:
                as_float = float(value)
            except OverflowError:
                continue
            if f.type in (int, "int"):
                if isinstance(value, numbers.Integral):
                    object.__setattr__(self, f.name, int(value))
                elif as_float.is_integer():
                    object.__setattr__(self, f.name, int(as_float))
            else:
                object.__setattr__(self, f.name, as_float)
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first field whose value is outside its range."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            choices = f.metadata.get("choices")
            if choices is not None:
                if not isinstance(value, str) or value not in choices:
                    raise ParameterError(f.name, value, f"must be one of {', '.join(choices)}")
                continue
            lo, hi = f.metadata["range"]
            if f.type in (int, "int"):
                allowed = f"must be an integer within [{lo:g}, {hi:g}]"
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ParameterError(f.name, value, allowed)
            else:
                allowed = f"must be a number within [{lo:g}, {hi:g}] {f.metadata['unit']}".rstrip()
                if isinstance(value, bool) or not isinstance(value, float):
                    raise ParameterError(f.name, value, allowed)
            if not lo <= value <= hi:  # False for NaN and ±inf; exact for ints of any size
                raise ParameterError(f.name, value, allowed)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GaitParams:
        """Parameters from a mapping (TOML, JSON, the CLI, the UI); missing keys keep their defaults.

        Numbers of any kind are accepted where they fit (an int for a float field, 12.0 for
        ``num_steps``); an unknown key raises :class:`ParameterError` listing the known ones.
        """
        known = [f.name for f in dataclasses.fields(cls)]
        for key, value in values.items():
            if key not in known:
                raise ParameterError(key, value, f"unknown parameter; known: {', '.join(known)}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-safe mapping of every field (the inverse of :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_toml(cls, data: bytes, source: str = "<toml>") -> GaitParams:
        """Parameters from the bytes of a TOML file of field names (``--params``; the inverse of
        :meth:`to_toml`); missing fields keep their defaults. See :func:`read_toml`."""
        return cls.from_dict(read_toml(data, source))

    def to_toml(self) -> str:
        """Every field as a TOML file that :meth:`from_toml` reads back to equal parameters; each
        line is preceded by the field's help (``plan --save-params``, the UI's export)."""
        lines = ["# DARwIn-OP gait parameters (SI units, angles in rad): gait-tuner plan --params FILE"]
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            # repr() of a float is the shortest string that reads back to the same float, and a valid
            # TOML float (1e-06, 0.1); the choices are plain ASCII, which json.dumps quotes as TOML does.
            shown = json.dumps(value) if isinstance(value, str) else repr(value)
            lines += ["", f"# {f.metadata['doc']}", f"{f.name} = {shown}"]
        return "\n".join(lines) + "\n"

    @classmethod
    def thesis_best_trial(cls) -> GaitParams:
        """The thesis' best trial (Table 4.2, test 15; DESIGN.md §3), hip yaw held at 0 and the ZMP
        timing rule (Eq. 3.47) — the controller exactly as printed, with the errata applied."""
        return cls(**THESIS_BEST_TRIAL)

    @property
    def speed(self) -> float:
        """Nominal walking speed S_x/(2T): the body moves half a stride per step; m/s."""
        return self.stride_length / (2.0 * self.step_period)


def read_toml(data: bytes, source: str = "<toml>") -> dict[str, Any]:
    """The mapping a TOML parameters file holds (not yet checked against the fields; the CLI lays it
    over the defaults or ``--thesis`` before :meth:`GaitParams.from_dict`); ``source`` names the
    file in errors.

    UTF-8 with or without a byte-order mark. A file that is not UTF-8 text, not TOML, nested deeper
    than Python's recursion limit, or holds an integer past Python's 4300-digit limit raises
    :class:`FileFormatError`, one line naming ``source``.
    """
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(
            f"cannot read parameters from {source}: not UTF-8 text (byte {exc.start})"
        ) from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(f"cannot read parameters from {source}: {exc}") from exc
    except RecursionError as exc:
        raise FileFormatError(f"cannot read parameters from {source}: nested too deeply") from exc
    except ValueError as exc:  # tomllib's int() of more than 4300 digits
        raise FileFormatError(
            f"cannot read parameters from {source}: an integer of more than 4300 digits"
        ) from exc


THESIS_BEST_TRIAL: dict[str, Any] = {
    "stride_length": 0.104,
    "step_period": 0.536,
    "zmp_offset": 0.011,
    "body_pitch": 10.0 * _DEG,
    "com_offset": 0.005,
    "knee_flexion": 40.0 * _DEG,
    "ground_clearance": 0.025,
    "swing_fraction": 0.25,
    "init_period": 0.8,
    "first_step_period": 0.8,
    "timing": "zmp",
    "double_support_ratio": 0.25,
    "hip_yaw": "zero",
    "swing_profile": "thesis",
    "feedforward": "off",
    "balance": "off",
}
"""Where the defaults differ from the thesis' best trial. On our MuJoCo model that trial, open loop as
printed, walks 3 of the 18 runs of the perturbation set (soft or CoM-shifted robots fall backward; it
plans a swing knee of 9.1 rad/s, above what an MX-28 can do); with the feed-forward and the balance
feedback at the defaults' gains it walks all 18. The defaults are what ``gait-tuner optimize`` found
fastest while walking all 18 runs with every planned joint within 0.9 × the MX-28 no-load speed (the
deploy limit; README, "The default gait"): the servo-timed swing, the controller on, a longer stride
at a shorter period (S_x = 0.18 m, T = 0.43 s: 0.21 m/s), a short double support (8.5 % of T),
a low, quick swing (c_g = 15 mm, α = 0.185), a more bent knee (θkf = 53.3°), a shorter start
(T0 = 0.576 s, S1 0.69 s), and the hip yaw used to keep the torso square to the stance foot."""
