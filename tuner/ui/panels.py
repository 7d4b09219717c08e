"""The control panel: parameter controls, status and verdict, trials and saved gaits.

Controls are generated from GaitParams' field metadata (``doc``, ``unit``, ``range``) so a new
parameter appears in the UI without touching this file; what the metadata cannot say — which
parameters a person tunes first, the display unit, a sensible step — is in the tables below. Lengths
are shown in millimetres and angles in degrees (DESIGN.md §2: degrees only where a person reads them);
everything handed back is SI.

All GUI elements are created on ``server.gui`` (shared by every browser tab), so two tabs always show
the same state; only the camera is per client.
"""

from __future__ import annotations

import dataclasses
import html
import math
import threading
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import viser

from tuner.sim.metrics import CORRIDOR_HALF_WIDTH, FOOTPRINT_TOLERANCE, MIN_DISTANCE_FRACTION
from tuner.ui.trials import Trial

WEB_ASSETS = Path(__file__).resolve().parents[1] / "web_assets"
"""The package's web_assets/ folder (logo, theme, help text), shipped in the wheel."""

MAIN_FIELDS = (
    "stride_length",
    "stride_width",
    "step_period",
    "zmp_offset",
    "body_pitch",
    "com_offset",
    "knee_gain",
)
"""The parameters a person tunes first (DESIGN.md §6); the others go in the Advanced folder."""

STEPS = {
    "stride_length": 1.0,
    "stride_width": 1.0,
    "step_period": 0.01,
    "zmp_offset": 0.5,
    "body_pitch": 0.1,
    "com_offset": 0.5,
    "knee_gain": 0.01,
    "knee_flexion": 0.1,
    "body_pitch_gain": 0.01,
    "ground_clearance": 1.0,
    "swing_fraction": 0.005,
    "num_steps": 1,
    "init_period": 0.008,
    "first_step_fraction": 0.05,
    "first_step_period": 0.01,
    "preview_time": 0.1,
    "zc": 0.1,
    "double_support_ratio": 0.005,
    "sample_time": 0.001,
    "feedforward_gain": 0.05,
}
"""Slider step of each parameter, in its display unit (mm, deg, s, or none).

A slider runs from its range's lower bound in these steps (the browser snaps to min + k·step), so each
step divides the distance from the lower bound to the default: the default is on the slider's grid."""

UI_RANGES = {"num_steps": (2, 60)}
"""Slider ranges narrower than the parameter's allowed range, where the full one is unwieldy (SI)."""

LOG_FIELDS = ("qe", "r")
"""Weights spanning decades: the slider sets their log10 (a number box rounds to 7 decimals; R goes
down to 1e-10)."""
LOG_STEP = 0.1
"""Slider step of the log10 sliders; decades."""
LOG_SUFFIX = " [log10]"
"""Label suffix of a log10 slider, in place of a unit."""

CHOICES_FALLBACK = {"timing": ("zmp", "fixed"), "swing_profile": ("thesis", "smooth")}


@dataclass(frozen=True)
class DisplayUnit:
    """How an SI quantity is shown: label and factor (display = SI × factor)."""

    label: str
    factor: float


def display_unit(si_unit: str) -> DisplayUnit:
    """mm for lengths, degrees for angles, the SI unit otherwise."""
    if si_unit == "m":
        return DisplayUnit("mm", 1000.0)
    if si_unit == "rad":
        return DisplayUnit("deg", 180.0 / math.pi)
    return DisplayUnit(si_unit, 1.0)


def load_help(path: Path = WEB_ASSETS / "help.toml") -> dict[str, dict[str, str]]:
    """Per-parameter help (label, symbol, text, equation) from tuner/web_assets/help.toml."""
    with open(path, "rb") as fh:
        return tomllib.load(fh)


@dataclass(frozen=True)
class ControlSpec:
    """One parameter's control: what it edits and how it is displayed."""

    name: str
    label: str
    kind: str
    """'slider', 'log10' (a slider over log10 of the value), 'dropdown', 'checkbox'."""
    unit: DisplayUnit
    lo: float | None = None
    hi: float | None = None
    step: float | None = None
    choices: tuple[str, ...] = ()
    hint: str = ""
    advanced: bool = False
    si_range: tuple[float, float] | None = None
    """The parameter's allowed range (SI): a value shown at a bound hands back the bound exactly."""

    @property
    def is_slider(self) -> bool:
        return self.kind in ("slider", "log10")

    def to_display(self, si_value):
        if self.kind in ("dropdown", "checkbox"):
            return si_value
        if self.kind == "log10":
            return math.log10(si_value)
        if isinstance(si_value, int) and not isinstance(si_value, bool):
            return round(si_value * self.unit.factor)
        # 9 decimals: 6° shows as 6.0, not 6.000000000000001 (rad → deg); to_si rounds finer anyway
        return round(si_value * self.unit.factor, 9)

    def to_si(self, shown, is_int: bool):
        if self.kind in ("dropdown", "checkbox"):
            return shown
        if self.kind == "log10":  # 14 significant digits: exact decades, no slider float noise
            return float(f"{10.0 ** float(shown):.14g}")
        if is_int:
            return round(shown)
        value = round(float(shown) / self.unit.factor, 12)
        for bound in self.si_range or ():  # -20 deg -> -0.349065850399 would be just outside the range
            if abs(value - bound) <= 1e-9 * max(1.0, abs(bound)):
                return bound
        return value

    def live_label(self, si_value) -> str:
        """The label with the actual value where the slider shows something else (log10 sliders)."""
        if self.kind != "log10":
            return self.label
        return f"{self.label.removesuffix(LOG_SUFFIX)} = {si_value:.3g}{LOG_SUFFIX}"


def control_specs(params_cls, help_text: dict[str, dict[str, str]]) -> list[ControlSpec]:
    """A control per GaitParams field, main fields first in MAIN_FIELDS order."""
    defaults = params_cls()
    specs = []
    for f in dataclasses.fields(params_cls):
        meta = f.metadata
        info = help_text.get(f.name, {})
        unit = display_unit(str(meta.get("unit", "")))
        default = getattr(defaults, f.name)
        label = info.get("label", f.name.replace("_", " ").capitalize())
        symbol = info.get("symbol", "")
        shown_label = f"{label} {symbol}".strip() if symbol and symbol != "—" else label
        if unit.label and unit.label not in ("", "1", "-"):
            shown_label += f" [{unit.label}]"
        hint = info.get("text") or str(meta.get("doc", "")).split("\n")[0]
        if info.get("equation"):
            hint += f" ({info['equation']})"
        rng = meta.get("range")
        advanced = f.name not in MAIN_FIELDS
        if isinstance(default, bool):
            specs.append(ControlSpec(f.name, shown_label, "checkbox", unit, hint=hint, advanced=advanced))
        elif isinstance(default, str):
            choices = tuple(
                meta.get("choices") or (rng if rng and isinstance(rng[0], str) else ())
            ) or CHOICES_FALLBACK.get(f.name, (default,))
            specs.append(
                ControlSpec(
                    f.name,
                    shown_label,
                    "dropdown",
                    unit,
                    choices=tuple(choices),
                    hint=hint,
                    advanced=advanced,
                )
            )
        else:
            lo, hi = (float(rng[0]), float(rng[1])) if rng else (0.0, 2.0 * abs(default) or 1.0)
            if f.name in UI_RANGES:
                lo, hi = max(lo, UI_RANGES[f.name][0]), min(hi, UI_RANGES[f.name][1])
            if f.name in LOG_FIELDS:
                specs.append(
                    ControlSpec(
                        f.name,
                        shown_label + LOG_SUFFIX,
                        "log10",
                        unit,
                        math.log10(lo),
                        math.log10(hi),
                        LOG_STEP,
                        hint=f"The slider sets log10 of the value. {hint}",
                        advanced=advanced,
                    )
                )
                continue
            step = STEPS.get(f.name) or _nice_step((hi - lo) * unit.factor / 100.0)
            # the range's bounds exactly (rounded only to shed float noise such as -20.000000000000004
            # deg): a slider minimum rounded up to a multiple of the step would hide allowed values
            smin, smax = round(lo * unit.factor, 9), round(hi * unit.factor, 9)
            if isinstance(default, int):
                smin, smax = round(smin), round(smax)
            specs.append(
                ControlSpec(
                    f.name,
                    shown_label,
                    "slider",
                    unit,
                    smin,
                    smax,
                    step,
                    hint=hint,
                    advanced=advanced,
                    si_range=(lo, hi),
                )
            )
    order = {name: i for i, name in enumerate(MAIN_FIELDS)}
    specs.sort(key=lambda s: (s.advanced, order.get(s.name, 0)))
    return specs


def _nice_step(raw: float) -> float:
    if raw <= 0:
        return 1.0
    exp = math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if m * 10**exp >= raw:
            return m * 10.0**exp
    return 10.0 ** (exp + 1)


class Controls:
    """The parameter controls; ``on_change(values)`` fires for user edits only (SI dict).

    Every slider has a note under it (hidden until needed): a value typed into its number box that is
    outside the allowed range is refused there, in the units shown, nothing is evaluated and the box
    and slider get the last accepted value back, so both always show what was evaluated. (Text that
    is not a number never reaches the server: ``web_assets/page.js`` refuses it in the box.)
    """

    def __init__(
        self,
        server: viser.ViserServer,
        params_cls,
        help_text: dict,
        on_change: Callable[[dict], None],
        on_reset: Callable[[], None],
    ) -> None:
        self._params_cls = params_cls
        self._on_change = on_change
        self._quiet = threading.local()
        self._lock = threading.Lock()
        self.specs = {s.name: s for s in control_specs(params_cls, help_text)}
        self._int = {
            f.name
            for f in dataclasses.fields(params_cls)
            if isinstance(getattr(params_cls(), f.name), int)
            and not isinstance(getattr(params_cls(), f.name), bool)
        }
        defaults = params_cls()
        self.handles: dict[str, viser.GuiInputHandle] = {}
        self.notes: dict[str, viser.GuiMarkdownHandle] = {}
        self._accepted: dict[str, object] = {}
        """The last value of each control that was accepted (display units)."""
        with server.gui.add_folder("Gait", order=10):
            for spec in self.specs.values():
                if not spec.advanced:
                    self._add(server, spec, getattr(defaults, spec.name))
            self.reset_button = server.gui.add_button(
                "Reset to defaults", icon=viser.Icon.RESTORE, hint="Back to the documented default gait."
            )
        with server.gui.add_folder("Advanced", order=11, expand_by_default=False):
            for spec in self.specs.values():
                if spec.advanced:
                    self._add(server, spec, getattr(defaults, spec.name))
        self.reset_button.on_click(lambda _e: on_reset())
        for name, handle in self.handles.items():
            self._accepted[name] = handle.value
            handle.on_update(self._changed_callback(name))

    def _add(self, server: viser.ViserServer, spec: ControlSpec, default) -> None:
        value = spec.to_display(default)
        handle: viser.GuiInputHandle
        if spec.is_slider:
            value = min(max(value, spec.lo), spec.hi)
            handle = server.gui.add_slider(
                spec.live_label(default),
                min=spec.lo,
                max=spec.hi,
                step=spec.step,
                initial_value=value,
                hint=spec.hint,
            )
            self.notes[spec.name] = server.gui.add_markdown("", visible=False)
        elif spec.kind == "dropdown":
            handle = server.gui.add_dropdown(spec.label, spec.choices, initial_value=value, hint=spec.hint)
        else:
            handle = server.gui.add_checkbox(spec.label, initial_value=bool(value), hint=spec.hint)
        self.handles[spec.name] = handle

    def refusal(self, name: str, shown) -> str | None:
        """Why a value shown in control ``name`` is refused (in its display unit), or None if allowed."""
        spec = self.specs[name]
        if not spec.is_slider or spec.lo is None or spec.hi is None:
            return None
        unit = "" if spec.kind == "log10" else f" {spec.unit.label}".rstrip()
        lo, hi = (spec.lo, spec.hi) if spec.kind == "log10" else _display_range(spec)
        try:
            value = float(shown)
        except (TypeError, ValueError):
            return f"{shown!r} is not a number: allowed {lo:g} to {hi:g}{unit}. Not evaluated."
        if not (math.isfinite(value) and lo - 1e-9 <= value <= hi + 1e-9):
            what = "log10 value " if spec.kind == "log10" else ""
            return f"{what}{value:g}{unit} is out of range: allowed {lo:g} to {hi:g}{unit}. Not evaluated."
        return None

    def note(self, name: str, text: str | None) -> None:
        """Show (or, with None, hide) a message under control ``name``."""
        note = self.notes.get(name)
        if note is None:
            return
        note.content = f"<span style='color:#b00020;font-size:0.85em'>{html.escape(text or '')}</span>"
        note.visible = bool(text)

    def _changed_callback(self, name: str):
        def changed(_event) -> None:
            handle = self.handles[name]
            if getattr(self._quiet, "on", False):
                self._relabel(name)
                return
            problem = self.refusal(name, handle.value)
            if problem is not None:
                self.note(name, problem)
                self._set_quietly(name, self._accepted[name])
                return
            self.note(name, None)
            with self._lock:
                if handle.value == self._accepted[name]:
                    return  # the box got the value it already had: nothing new to evaluate
                self._accepted[name] = handle.value
            self._relabel(name)
            self._on_change(self.values())

        return changed

    def _relabel(self, name: str) -> None:
        spec = self.specs[name]
        if spec.kind == "log10":
            handle = self.handles[name]
            handle.label = spec.live_label(spec.to_si(handle.value, False))

    def _set_quietly(self, name: str, value) -> None:
        self._quiet.on = True
        try:
            self.handles[name].value = value  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
        finally:
            self._quiet.on = False

    def values(self) -> dict:
        """The shown values, in SI units, keyed by GaitParams field."""
        return {name: self.specs[name].to_si(h.value, name in self._int) for name, h in self.handles.items()}

    def show(self, params) -> None:
        """Display ``params`` without firing ``on_change`` (restores, resets, loads)."""
        self._quiet.on = True
        try:
            for name, handle in self.handles.items():
                spec = self.specs[name]
                value = spec.to_display(getattr(params, name))
                # a slider widens rather than clamps: the next change must not alter the value
                if isinstance(handle, viser.GuiSliderHandle):
                    handle.min, handle.max = min(handle.min, value), max(handle.max, value)
                handle.value = value  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
                with self._lock:
                    self._accepted[name] = value
                self.note(name, None)
        finally:
            self._quiet.on = False


def change_label(specs: dict[str, ControlSpec], before, after, limit: int = 2) -> str:
    """What changed between two parameter sets, in display units: "stride 90→119 mm" (the first
    ``limit`` changes, then "+k more"); "" when nothing did."""
    changes = []
    for name, spec in specs.items():
        old, new = getattr(before, name), getattr(after, name)
        if old == new:
            continue
        short = spec.label.split(" [")[0]
        if spec.kind in ("dropdown", "checkbox"):
            changes.append(f"{short} {old}→{new}")
            continue
        a, b = spec.to_display(old), spec.to_display(new)
        unit = "" if spec.kind == "log10" else f" {spec.unit.label}".rstrip()
        changes.append(f"{short} {a:.4g}→{b:.4g}{unit}")
    if len(changes) > limit:
        changes = [*changes[:limit], f"+{len(changes) - limit} more"]
    return ", ".join(changes)


def _display_range(spec: ControlSpec) -> tuple[float, float]:
    """A slider's allowed range in its display unit (the parameter's range, not the slider's)."""
    if spec.si_range is None:
        assert spec.lo is not None and spec.hi is not None, f"{spec.name} is not a slider"
        return float(spec.lo), float(spec.hi)
    lo, hi = spec.si_range
    return round(lo * spec.unit.factor, 9), round(hi * spec.unit.factor, 9)


# -- verdict --------------------------------------------------------------------------------------
def _mm_number(x: float | None) -> str:
    """Millimetres to 0.1 mm; a value that rounds to zero is "0.0", never "-0.0"."""
    if x is None:
        return "—"
    text = f"{x * 1000:.1f}"
    return "0.0" if text == "-0.0" else text


def _mm(x: float | None) -> str:
    return "—" if x is None else f"{_mm_number(x)} mm"


def _min_p5(lowest: float | None, p5: float | None) -> str:
    return f"min {_mm_number(lowest)} / p5 {_mm_number(p5)} mm"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{x * 100:.0f} %"


GREEN, AMBER, RED = "#1a7f37", "#9a6700", "#b00020"

THRESHOLDS: dict[str, tuple[float, float, bool]] = {
    "multibody ZMP p5 margin": (0.005, 0.0, True),
    "CoP on a sole edge": (0.10, 0.30, False),
    "peak torque": (0.80, 1.00, False),
    "peak speed": (0.80, 1.00, False),
    "foot slip": (0.005, 0.015, False),
    "swing foot loaded": (0.10, 0.35, False),
    "footprint error": (0.5 * FOOTPRINT_TOLERANCE, FOOTPRINT_TOLERANCE, False),
    "corridor": (CORRIDOR_HALF_WIDTH / 3, CORRIDOR_HALF_WIDTH, False),
    "lateral drift": (0.03, 0.08, False),
    "IK reach margin": (0.005, 0.0, True),
}
"""Row colours: (green up to, amber up to, higher is better) per verdict row, SI (m, fractions).
Green is comfortable, amber works but has little room, red is what fails (or would on the robot):
a torque or speed over 100 % of the MX-28's, a footprint missed or a corridor left by the verdict's own
limits (tuner.sim.metrics), a ZMP outside the support polygon. Scuffing is a graded quality figure
(the thesis' robot scuffed and still walked two tracks): it is never red by the verdict's rule, only
past a third of single support, where the foot rarely reaches its footprint any more."""


def grade(row: str, value: float | None) -> str:
    """GREEN / AMBER / RED for a verdict row's value against THRESHOLDS (grey when unknown)."""
    if value is None or not math.isfinite(value):
        return "#5a6470"
    good, limit, higher_better = THRESHOLDS[row]
    if higher_better:
        return GREEN if value >= good else AMBER if value >= limit else RED
    return GREEN if value <= good else AMBER if value <= limit else RED


def advice(v) -> str:
    """One plain sentence from the measured failure mode: what went wrong and which slider to move."""
    if v.fell:
        direction = v.fall_direction or ""
        if "forward" in direction:
            what = "lower the body pitch θ_bp or shorten the stride"
        elif "backward" in direction:
            what = "raise the body pitch θ_bp or the ZMP offset δ"
        else:
            what = "lengthen the step period T or move the CoM offset ν"
        return f"It fell {direction} at {v.fall_time:.1f} s after {v.steps_completed} steps: {what}."
    if v.footprints_missed:
        return (
            f"The swing foot misses {v.footprints_missed} footprint(s) (worst "
            f"{_mm(v.footprint_error_max)} off; scuff {v.swing_drag_fraction:.0%} of single "
            "support): raise the ground clearance or lengthen the step period T."
        )
    if v.corridor_deviation_max > CORRIDOR_HALF_WIDTH:
        return (
            f"It strays {v.corridor_deviation_max * 1e3:.0f} mm sideways off its path: move the CoM "
            "offset ν or raise the ZMP offset δ."
        )
    if v.distance < MIN_DISTANCE_FRACTION * v.planned_distance:
        return (
            f"It covered {v.distance:.2f} m of {v.planned_distance:.2f} m: the feet slip or shuffle — "
            "shorten the stride or raise the knee flexion."
        )
    planned = max(v.peak_torque_frac_planned or 0.0, v.peak_speed_frac_planned or 0.0)
    if planned > 1.0:
        return (
            f"It walks, but the plan asks {planned:.0%} of what an MX-28 can do: lengthen the step "
            "period T or shorten the stride before deploying."
        )
    if v.walked:
        return "It walks; the rows below show how much room is left."
    return "It did not walk: " + "; ".join(getattr(v, "reasons", ()) or ("see the rows below",)) + "."


def _row(label: str, text: str, colour: str = "#1f2328", flag: str = "") -> str:
    dot = f"<span style='color:{colour}'>●</span>"
    flag_html = f" <b style='color:{RED}'>{html.escape(flag)}</b>" if flag else ""
    return (
        f"<tr><td style='padding-right:4px'>{dot}</td><td style='color:#5a6470;padding-right:8px'>"
        f"{label}</td><td>{html.escape(text)}{flag_html}</td></tr>"
    )


def _over(planned: float | None) -> str:
    return "⚠ planned over 100 %" if planned is not None and planned > 1.0 else ""


def verdict_html(trial: Trial) -> str:
    """The verdict panel for one trial: the outcome, a sentence saying what to change, the rows that
    matter coloured against THRESHOLDS, and the rest behind a toggle."""
    esc = html.escape
    head = f"<b>Trial #{trial.index}</b>"
    v = trial.verdict
    if v is None:
        return (
            f"{head}: <span style='color:{RED};font-weight:700'>not simulated</span><br>"
            f"<span style='color:{RED}'>{esc(trial.error or 'unknown error')}</span>"
        )
    if v.unbuildable:
        badge = f"<span style='color:{RED};font-weight:700'>NOT BUILDABLE</span>"
        return f"{head}: {badge}<br>{esc(v.unbuildable)}"
    if v.walked:
        badge = f"<span style='color:{GREEN};font-weight:700'>WALKED</span>"
    elif v.fell:
        badge = (
            f"<span style='color:{RED};font-weight:700'>FELL {esc(v.fall_direction or '')}"
            f" at {v.fall_time:.2f} s</span>"
        )
    else:
        badge = f"<span style='color:{AMBER};font-weight:700'>DID NOT WALK</span>"
    distance_ok = v.distance >= MIN_DISTANCE_FRACTION * v.planned_distance
    main = [
        _row(
            "distance",
            f"{v.distance:.3f} m of {v.planned_distance:.3f} m · {v.speed:.3f} m/s"
            f" · {v.steps_completed} steps",
            GREEN if distance_ok and not v.fell else RED,
        ),
        _row(
            "ZMP margin",
            f"multibody p5 {_mm(v.zmp_margin_multibody_p5)} (green ≥ 5, red < 0)",
            grade("multibody ZMP p5 margin", v.zmp_margin_multibody_p5),
        ),
        _row(
            "CoP on sole edge",
            f"{_pct(v.cop_edge_fraction)} of ticks (green ≤ 10 %, red > 30 %)",
            grade("CoP on a sole edge", v.cop_edge_fraction),
        ),
        _row(
            "peak torque",
            f"{_pct(v.peak_torque_frac)} of the MX-28's (planned {_pct(v.peak_torque_frac_planned)})",
            grade("peak torque", max(v.peak_torque_frac or 0.0, v.peak_torque_frac_planned or 0.0)),
            _over(v.peak_torque_frac_planned),
        ),
        _row(
            "peak speed",
            f"{_pct(v.peak_speed_frac)} of no-load speed (planned {_pct(v.peak_speed_frac_planned)})",
            grade("peak speed", max(v.peak_speed_frac or 0.0, v.peak_speed_frac_planned or 0.0)),
            _over(v.peak_speed_frac_planned),
        ),
        _row(
            "swing foot",
            f"scuff: loaded {_pct(v.swing_drag_fraction)} of a single support "
            f"(graded, amber > 10 %); max {_pct(v.swing_load_max)} of weight",
            grade("swing foot loaded", v.swing_drag_fraction),
        ),
        _row(
            "footprints",
            f"worst {_mm(v.footprint_error_max)} off, {v.footprints_missed} missed "
            f"(red > {FOOTPRINT_TOLERANCE * 1e3:.0f} mm)",
            grade("footprint error", v.footprint_error_max),
        ),
        _row(
            "corridor",
            f"{_mm(v.corridor_deviation_max)} off the planned path "
            f"(red > {CORRIDOR_HALF_WIDTH * 1e3:.0f} mm)",
            grade("corridor", v.corridor_deviation_max),
        ),
    ]
    details = [
        _row(
            "ZMP margin",
            f"CoP {_min_p5(v.zmp_margin_min, v.zmp_margin_p5)} · multibody ZMP"
            f" {_min_p5(v.zmp_margin_multibody_min, v.zmp_margin_multibody_p5)}",
        ),
        _row("CoP − ZMP rms", _mm(v.cop_error_rms)),
        _row(
            "drift",
            f"lateral {_mm(v.lateral_drift)}, yaw {math.degrees(v.yaw_drift):.1f}°",
            grade("lateral drift", abs(v.lateral_drift) if v.lateral_drift is not None else None),
        ),
        _row("foot slip", _mm(v.foot_slip), grade("foot slip", v.foot_slip)),
        _row("foot–foot", f"{v.foot_foot_contact}"),
        _row("IK reach margin", _mm(v.reach_margin), grade("IK reach margin", v.reach_margin)),
    ]
    parts = [f"{head}: {badge}", f"<div style='margin:2px 0'>{esc(advice(v))}</div>"]
    parts += [f"<div style='color:{AMBER}'>because: {esc(r)}</div>" for r in getattr(v, "reasons", ())]
    violations = getattr(trial.gait, "violations", ()) if trial.gait is not None else ()
    if violations:
        first = violations[0]
        parts.append(
            f"<div style='color:{AMBER}'>reach: {len(violations)} warning(s), first at "
            f"{first.t:.2f} s — {esc(str(first.detail))}</div>"
        )
    parts.append(f"<table style='font-size:0.85em;margin-top:4px'>{''.join(main)}</table>")
    parts.append(
        "<details style='font-size:0.85em'><summary style='cursor:pointer;color:#5a6470'>details</summary>"
        f"<table>{''.join(details)}</table></details>"
    )
    if trial.robustness is not None:
        parts.append(f"<div><b>Robustness:</b> {esc(robustness_line(trial.robustness))}</div>")
    if trial.source.startswith("loaded"):
        parts.append(f"<div><i>{esc(trial.source)}</i></div>")
    parts.append(
        f"<div style='color:#8a9099;font-size:0.8em'>plan {trial.plan_seconds * 1000:.0f} ms ·"
        f" simulate {trial.sim_seconds * 1000:.0f} ms</div>"
    )
    return "".join(parts)


def robustness_line(report) -> str:
    """'walked k of N (worst: …)' from a RobustnessReport."""
    text = report.describe().strip().splitlines()
    first = text[0] if text else f"walked {report.walked} of {report.total}"
    return first.removeprefix("robustness:").strip()


def verdict_line(trial: Trial) -> str:
    """The status strip's one line for a trial: outcome, speed, k of N, the worst failure (HTML)."""
    esc = html.escape
    head = f"<b>Trial #{trial.index}</b>"
    v = trial.verdict
    if v is None:
        return f"{head} <b style='color:#b00020'>NOT SIMULATED</b> {esc(trial.error or '')}"
    if v.unbuildable:
        return f"{head} <b style='color:#b00020'>NOT BUILDABLE</b> {esc(v.unbuildable)}"
    if v.walked:
        badge = "<b style='color:#1a7f37'>WALKED</b>"
    elif v.fell:
        badge = f"<b style='color:#b00020'>FELL {esc(v.fall_direction or '')} at {v.fall_time:.2f} s</b>"
    else:
        badge = "<b style='color:#9a6700'>DID NOT WALK</b>"
    parts = [f"{head} {badge}", f"{v.speed:.3f} m/s"]
    report = trial.robustness
    if report is not None:
        colour = "#1a7f37" if report.walked == report.total else "#b00020" if not report.walked else "#9a6700"
        parts.append(f"<span style='color:{colour}'>{esc(robustness_line(report))}</span>")
    reasons = [r for r in getattr(v, "reasons", ()) if not r.startswith("fell ")]
    if reasons:
        parts.append(f"<span style='color:#9a6700'>{esc(reasons[0])}</span>")
    return " · ".join(parts)
