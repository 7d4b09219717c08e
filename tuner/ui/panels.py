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
    "body_pitch": 0.5,
    "com_offset": 0.5,
    "knee_gain": 0.01,
    "knee_flexion": 1.0,
    "body_pitch_gain": 0.01,
    "ground_clearance": 1.0,
    "swing_fraction": 0.01,
    "num_steps": 1,
    "init_period": 0.008,
    "first_step_fraction": 0.05,
    "first_step_period": 0.01,
    "preview_time": 0.1,
    "zc": 0.1,
    "double_support_ratio": 0.01,
    "sample_time": 0.001,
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
        value = si_value * self.unit.factor
        return round(value) if isinstance(si_value, int) and not isinstance(si_value, bool) else value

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
    """The parameter controls; ``on_change(values)`` fires for user edits only (SI dict)."""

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
        self.specs = {s.name: s for s in control_specs(params_cls, help_text)}
        self._int = {
            f.name
            for f in dataclasses.fields(params_cls)
            if isinstance(getattr(params_cls(), f.name), int)
            and not isinstance(getattr(params_cls(), f.name), bool)
        }
        defaults = params_cls()
        self.handles: dict[str, viser.GuiInputHandle] = {}
        with server.gui.add_folder("Gait", order=10):
            for spec in self.specs.values():
                if not spec.advanced:
                    self.handles[spec.name] = self._add(server, spec, getattr(defaults, spec.name))
            self.reset_button = server.gui.add_button(
                "Reset to defaults", icon=viser.Icon.RESTORE, hint="Back to the documented default gait."
            )
        with server.gui.add_folder("Advanced", order=11, expand_by_default=False):
            for spec in self.specs.values():
                if spec.advanced:
                    self.handles[spec.name] = self._add(server, spec, getattr(defaults, spec.name))
        self.reset_button.on_click(lambda _e: on_reset())
        for name, handle in self.handles.items():
            handle.on_update(self._changed_callback(name))

    def _add(self, server: viser.ViserServer, spec: ControlSpec, default) -> viser.GuiInputHandle:
        value = spec.to_display(default)
        if spec.is_slider:
            value = min(max(value, spec.lo), spec.hi)
            return server.gui.add_slider(
                spec.live_label(default),
                min=spec.lo,
                max=spec.hi,
                step=spec.step,
                initial_value=value,
                hint=spec.hint,
            )
        if spec.kind == "dropdown":
            return server.gui.add_dropdown(spec.label, spec.choices, initial_value=value, hint=spec.hint)
        return server.gui.add_checkbox(spec.label, initial_value=bool(value), hint=spec.hint)

    def _changed_callback(self, name: str):
        spec = self.specs[name]

        def changed(_event) -> None:
            if spec.kind == "log10":
                handle = self.handles[name]
                handle.label = spec.live_label(spec.to_si(handle.value, False))
            if getattr(self._quiet, "on", False):
                return
            self._on_change(self.values())

        return changed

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
        finally:
            self._quiet.on = False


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


def verdict_html(trial: Trial) -> str:
    """The verdict panel for one trial: the outcome first, then the numbers that explain it."""
    esc = html.escape
    head = f"<b>Trial #{trial.index}</b>"
    v = trial.verdict
    if v is None:
        return (
            f"{head}: <span style='color:#b00020;font-weight:700'>not simulated</span><br>"
            f"<span style='color:#b00020'>{esc(trial.error or 'unknown error')}</span>"
        )
    if v.unbuildable:
        badge = "<span style='color:#b00020;font-weight:700'>NOT BUILDABLE</span>"
        return f"{head}: {badge}<br>{esc(v.unbuildable)}"
    if v.walked:
        badge = "<span style='color:#1a7f37;font-weight:700'>WALKED</span>"
    elif v.fell:
        badge = (
            f"<span style='color:#b00020;font-weight:700'>FELL {esc(v.fall_direction or '')}"
            f" at {v.fall_time:.2f} s</span>"
        )
    else:
        badge = "<span style='color:#9a6700;font-weight:700'>DID NOT WALK</span>"
    rows = [
        ("distance", f"{v.distance:.3f} m of {v.planned_distance:.3f} m"),
        ("speed", f"{v.speed:.3f} m/s"),
        ("steps", f"{v.steps_completed}"),
        (
            "ZMP margin",
            f"CoP {_min_p5(v.zmp_margin_min, v.zmp_margin_p5)} · multibody ZMP"
            f" {_min_p5(v.zmp_margin_multibody_min, v.zmp_margin_multibody_p5)}"
            f" · on sole edge {_pct(v.cop_edge_fraction)}",
        ),
        ("CoP − ZMP rms", _mm(v.cop_error_rms)),
        ("drift", f"lateral {_mm(v.lateral_drift)}, yaw {math.degrees(v.yaw_drift):.1f}°"),
        ("peak torque", f"{_pct(v.peak_torque_frac)} (planned {_pct(v.peak_torque_frac_planned)})"),
        ("peak speed", f"{_pct(v.peak_speed_frac)} (planned {_pct(v.peak_speed_frac_planned)})"),
        ("foot slip", _mm(v.foot_slip)),
        (
            "swing load",
            f"max {_pct(v.swing_load_max)} of weight;"
            f" loaded {_pct(v.swing_drag_fraction)} of a single support",
        ),
        ("foot–foot", f"{v.foot_foot_contact}"),
        ("IK reach margin", _mm(v.reach_margin)),
    ]
    body = "".join(
        f"<tr><td style='color:#5a6470;padding-right:8px'>{k}</td><td>{esc(val)}</td></tr>" for k, val in rows
    )
    parts = [f"{head}: {badge}"]
    parts += [f"<div style='color:#9a6700'>because: {esc(r)}</div>" for r in getattr(v, "reasons", ())]
    violations = getattr(trial.gait, "violations", ()) if trial.gait is not None else ()
    if violations:
        first = violations[0]
        parts.append(
            f"<div style='color:#9a6700'>reach: {len(violations)} warning(s), first at "
            f"{first.t:.2f} s — {esc(str(first.detail))}</div>"
        )
    parts.append(f"<table style='font-size:0.85em;margin-top:4px'>{body}</table>")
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
