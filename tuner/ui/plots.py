"""uPlot charts of a trial: ZMP x and y, the CoM, and one joint's commanded vs simulated angle.

The charts end where the simulation ended; a fall is a dashed dark-red line on every chart.

The ZMP charts put the three ZMPs the thesis distinguishes side by side — the reference p_ref the
footsteps define (Eq. 3.9), the cart-table ZMP the preview controller plans (Eq. 2.11) and the centre
of pressure measured from the simulated contact forces (Eq. 1.1) — inside the band of the support
polygon's bounds, so a CoP leaving the band is a fall in the making. Double support is shaded.

A trial pinned as the reference (Trials → Pin) is overlaid dashed orange on every chart: its measured
CoP on the ZMP charts, its CoM y, its joint angle. The charts' ranges hold all of it — the value range
(a reference that walked farther is not clipped) and the time range (a reference that outlasted the
charted trial, e.g. one that fell, continues past that trial's end).

viser exposes no uPlot cursor API, so the playback time is drawn as a "now" series: a spike on a
hidden 0..1 scale at the sample nearest the replay time, re-sent a few times a second while playing.
"""

from __future__ import annotations

import csv
import io
import threading
import time
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import viser
import viser.uplot as uplot

from tuner import darwin
from tuner.ui.playback import measured_support_bounds, planned_support_bounds

if TYPE_CHECKING:
    from tuner.gait import Gait
    from tuner.sim import SimResult

MAX_POINTS = 500
"""Samples per chart (the walk is decimated to at most this many); count."""
CURSOR_PERIOD = 0.3
"""Minimum wall time between two cursor updates; s."""
DEFAULT_JOINT = "r_hip_roll"

_PHASE = "phase"
_HIDDEN_SCALE: uplot.Scale = {"auto": False, "range": (0.0, 1.0)}
_X_SCALE: uplot.Scale = {"time": False, "auto": True}
"""Every chart's x scale: a number axis (uPlot's x defaults to a time scale, which labels 1.5 as
":01.500" and 2 as "1/1/70")."""
REFERENCE_COLOUR, REFERENCE_DASH = "#e08a00", (3.0, 3.0)
"""The pinned reference trial's curves: dashed orange on every chart."""
VALUE_AXIS_SIZE = 64.0
"""Width of a value axis (tick labels + gap + ticks); CSS px. uPlot's default (50) clips the left of
labels like "-1,000" (the minus sign vanished on the ZMP x chart of a long backward walk); 64 holds
"-10,000" in uPlot's 12 px axis font."""
CHART_PADDING = (10, 24, 0, 0)
"""Room around every chart's plot area (top, right, bottom, left); CSS px. uPlot centres a value
axis' tick label on its tick, so whenever the value range ends on a tick (ZMP x data up to 1,800 mm
range to 2,000) the top label lies half above the plot area: viser's default top padding of 0 cut
"2,000" in half at the chart's top edge. 10 px holds the upper half (about 6 px in the 12 px axis
font); right is viser's 24 (the time axis' last label); the time axis (bottom) and the value axes
(left, right) hold their own labels."""


def _value_axis(scale: str = "y", side: Literal[1, 3] = 3) -> uplot.Axis:
    """A value (vertical) axis wide enough for signed thousands (``VALUE_AXIS_SIZE``)."""
    return uplot.Axis(scale=scale, side=side, size=VALUE_AXIS_SIZE)


def _reference_series(label: str) -> uplot.Series:
    """The pinned trial's curve: dashed orange, in the axis' auto range like the trial's own curves
    (while nothing is pinned it is all NaN: ``_drawable`` keeps that from blanking the range)."""
    return _series(label, REFERENCE_COLOUR, 2.0, REFERENCE_DASH)


def _series(
    label: str, stroke: str, width: float = 1.5, dash: tuple[float, ...] | None = None, scale: str = "y"
) -> uplot.Series:
    s = uplot.Series(label=label, stroke=stroke, width=width, scale=scale)
    if dash is not None:
        s["dash"] = dash
    return s


def _phase_series() -> tuple[uplot.Series, uplot.Series, uplot.Series]:
    ds = uplot.Series(
        label="double support",
        scale=_PHASE,
        stroke="rgba(0,0,0,0)",
        width=0,
        fill="rgba(90,90,120,0.10)",
        fillTo=0.0,
        auto=False,
    )
    fell = uplot.Series(label="fell", scale=_PHASE, stroke="#7a0016", width=3.0, auto=False)
    fell["dash"] = (3, 3)
    now = uplot.Series(label="now", scale=_PHASE, stroke="rgba(200,0,0,0.85)", width=2, auto=False)
    return ds, fell, now


def _drawable(chart: viser.GuiUplotHandle, data: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """``data`` as a chart can draw it. uPlot's auto range of a scale fails when a curve on it has no
    finite value at all — a plan-only trial's measured curves — and the whole chart draws nothing. Such a
    curve is sent with one finite sample instead, at the first time: the first finite value of another
    curve on its scale (0 if none). A lone sample between gaps draws no line, and the range stays
    that of the drawn curves. (The CSV export reads the data as charted, without it.)"""
    out = list(data)
    scale_of = [s.get("scale", "y") for s in chart.series]
    auto = [s.get("auto", True) is not False for s in chart.series]
    for k in range(1, len(out)):
        if not auto[k] or len(out[k]) == 0 or np.isfinite(out[k]).any():
            continue
        others = [
            v[np.isfinite(v)]
            for j, v in enumerate(out[1:], 1)
            if j != k and auto[j] and scale_of[j] == scale_of[k] and np.isfinite(v).any()
        ]
        out[k] = out[k].copy()
        out[k][0] = others[0][0] if others else 0.0
    return tuple(out)


def _charted(values: Any, n: int, stride: int, length: int, fill: float = np.nan) -> np.ndarray:
    """A curve sampled at the gait's times as charted: its first ``n`` samples, every ``stride``-th,
    then ``fill`` up to ``length`` samples (the time axis runs on to the end of a longer reference)."""
    own = np.asarray(values, float)[:n:stride]
    return np.concatenate([own, np.full((length - len(own), *own.shape[1:]), fill)])


def _resample(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear resampling onto ``t_dst``; NaN outside ``t_src`` (e.g. after a fall ended the sim)."""
    out = np.interp(t_dst, t_src, values)
    out[(t_dst < t_src[0]) | (t_dst > t_src[-1] + 1e-9)] = np.nan
    return out


class Plots:
    """The charts in the plots panel; ``set_trial`` replaces their data, ``set_cursor`` moves 'now'."""

    def __init__(self, target: viser.ViserServer | viser.ClientHandle) -> None:
        """Charts in ``target``'s GUI: one browser tab's (a client), or every tab's (the server)."""
        self._target = target
        server = target
        ds, fell, now = _phase_series()
        legend = uplot.Legend(live=False)
        common: dict[str, Any] = dict(
            scales={"x": _X_SCALE, "y": {"auto": True}, _PHASE: _HIDDEN_SCALE},
            axes=(uplot.Axis(), _value_axis()),
            height=190,
            padding=CHART_PADDING,
            legend=legend,
        )
        empty1 = np.zeros(2)
        self.zmp = {}
        for axis in ("x", "y"):
            series = (
                uplot.Series(label="t [s]"),
                _series(f"support {axis} min", "rgba(0,0,0,0.35)", 1.0),
                _series(f"support {axis} max", "rgba(0,0,0,0.35)", 1.0),
                _series("ZMP ref", "#6e6e6e", 1.5, (6, 4)),
                _series("ZMP planned", "#28aa5a", 2.0),
                _series("CoP measured", "#dc283c", 1.5),
                _reference_series(f"reference ZMP {axis}"),
                ds,
                fell,
                now,
            )
            self.zmp[axis] = server.gui.add_uplot(
                tuple(empty1 for _ in series),
                series,
                title=f"ZMP {axis} [mm]",
                bands=(uplot.Band(series=(2, 1), fill="rgba(52,120,246,0.08)"),),
                **common,
            )
        com_series = (
            uplot.Series(label="t [s]"),
            _series("CoM y planned", "#9b3cc8", 2.0),
            _series("CoM y simulated", "#dc283c", 1.5),
            _series("CoM height simulated", "#444", 1.0, (4, 3), scale="z"),
            _reference_series("reference CoM y"),
            ds,
            fell,
            now,
        )
        self.com = server.gui.add_uplot(
            tuple(empty1 for _ in com_series),
            com_series,
            title="CoM lateral y / height z [mm]",
            scales={"x": _X_SCALE, "y": {"auto": True}, "z": {"auto": True}, _PHASE: _HIDDEN_SCALE},
            axes=(uplot.Axis(), _value_axis(), _value_axis("z", side=1)),
            height=190,
            padding=CHART_PADDING,
            legend=legend,
        )
        self.joint_dropdown = server.gui.add_dropdown(
            "Joint",
            darwin.JOINT_NAMES,
            initial_value=DEFAULT_JOINT,
            hint="Joint shown in the chart below (servo angle).",
        )
        joint_series = (
            uplot.Series(label="t [s]"),
            _series("commanded", "#28aa5a", 2.0),
            _series("simulated", "#dc283c", 1.5),
            _reference_series("reference"),
            ds,
            fell,
            now,
        )
        self.joint = server.gui.add_uplot(
            tuple(empty1 for _ in joint_series),
            joint_series,
            title=f"{DEFAULT_JOINT} [deg]",
            **common,
        )
        self.joint_dropdown.on_update(lambda _event: self._refresh_joint())
        self._lock = threading.RLock()
        """The presenter thread and the joint dropdown's callback both write the charts."""
        self._t = np.zeros(0)
        self._base: dict[str, tuple[np.ndarray, ...]] = {}
        self._trial: tuple[Gait, SimResult | None, int, int] | None = None
        self._reference: tuple[Gait, SimResult | None] | None = None
        self.fall_time: float | None = None
        """When the charted trial fell (its marker is drawn on every chart); None if it did not; s."""
        self._last_cursor = 0.0
        self._cursor_index = -1

    # -- data --------------------------------------------------------------------------------------
    def set_trial(self, gait, result) -> None:
        """Replace every chart's data with one trial (``result`` may be None: plan only)."""
        with self._lock:
            self._set_trial(gait, result)

    def set_reference(self, gait, result) -> None:
        """Overlay one trial's curves (dashed) on every chart, or none (``gait`` None): the measured
        CoP (the planned ZMP without a simulation), the CoM y and the joint angle, each simulated where
        there is a simulation."""
        with self._lock:
            self._reference = None if gait is None else (gait, result)
            if self._trial is not None:
                self._set_trial(*self._trial[:2])

    def _reference_end(self) -> float:
        """Where the pinned reference's own charts would end (its plan's end, or its simulation's if
        that ended first: a fall); -inf if nothing is pinned; s."""
        if self._reference is None:
            return -np.inf
        gait, result = self._reference
        return float(gait.t[-1] if result is None else min(gait.t[-1], result.t[-1]))

    def _reference_curves(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """The reference's curves on the charts' samples ``t`` (NaN where it has none)."""
        none = np.full(len(t), np.nan)
        if self._reference is None:
            return {"zmp_x": none, "zmp_y": none, "com": none, "joint": none}
        gait, result = self._reference
        j = darwin.JOINT_INDEX[self.joint_dropdown.value]
        if result is not None:
            t_src = np.asarray(result.t, float)
            cop = np.where(np.asarray(result.cop_valid, bool)[:, None], np.asarray(result.cop, float), np.nan)
            zmp, com_y, q = cop, np.asarray(result.com, float)[:, 1], np.asarray(result.q, float)[:, j]
        else:
            t_src = np.asarray(gait.t, float)
            zmp, com_y = np.asarray(gait.zmp_plan, float), np.asarray(gait.com, float)[:, 1]
            q = np.asarray(gait.q, float)[:, j]
        mm = 1000.0
        return {
            "zmp_x": _resample(t_src, zmp[:, 0], t) * mm,
            "zmp_y": _resample(t_src, zmp[:, 1], t) * mm,
            "com": _resample(t_src, com_y, t) * mm,
            "joint": np.degrees(_resample(t_src, q, t)),
        }

    def _set_trial(self, gait, result) -> None:
        t_gait = np.asarray(gait.t, float)
        # the charts end where the simulation ended (a fall at 3.7 s: no 20 s axis of planned curves);
        # a gait that was not simulated (not buildable: one standing sample) shows its whole plan
        simulated = result is not None and len(result.t) > 1
        n = int(np.searchsorted(t_gait, float(result.t[-1]), "right")) if simulated else len(t_gait)
        n = max(n, 2)
        # the time axis runs on, at the same spacing, to the end of a reference that lasted longer
        dt = float(t_gait[1] - t_gait[0])
        longer = max(0.0, self._reference_end() - float(t_gait[n - 1]))
        stride = max(1, int(np.ceil((n + longer / dt) / MAX_POINTS)))
        t_own = t_gait[:n:stride]
        more = int((self._reference_end() - t_own[-1]) / (dt * stride) + 1e-9) if longer else 0
        t = np.concatenate([t_own, t_own[-1] + dt * stride * np.arange(1, more + 1)])
        ds = _charted(
            np.asarray(gait.double_support, bool) | (np.asarray(gait.stance) == 0), n, stride, len(t), 0.0
        )
        mm = 1000.0
        if simulated:
            t_sim = np.asarray(result.t, float)
            bounds = np.column_stack([_resample(t_sim, b, t) for b in measured_support_bounds(result).T])
            cop = np.asarray(result.cop, float)
            valid = np.asarray(result.cop_valid, bool)
            cop = np.where(valid[:, None], cop, np.nan)
            cop_xy = [_resample(t_sim, cop[:, k], t) for k in (0, 1)]
            # a missing contact (NaN) must not smear the resampled CoP: mask where no sample is valid
            near = np.clip(np.searchsorted(t_sim, t), 0, len(t_sim) - 1)
            for k in (0, 1):
                cop_xy[k][~valid[near]] = np.nan
            com_sim = np.asarray(result.com, float)
            com_y_sim = _resample(t_sim, com_sim[:, 1], t)
            com_z_sim = _resample(t_sim, com_sim[:, 2], t)
        else:
            bounds = _charted(planned_support_bounds(gait), n, stride, len(t))
            cop_xy = [np.full(len(t), np.nan)] * 2
            com_y_sim = com_z_sim = np.full(len(t), np.nan)
        zmp_ref = _charted(gait.zmp_ref, n, stride, len(t))
        zmp_plan = _charted(gait.zmp_plan, n, stride, len(t))
        verdict = getattr(result, "verdict", None)
        fell = np.full(len(t), -1.0)
        self.fall_time = None
        if verdict is not None and verdict.fell and verdict.fall_time is not None:
            fell[min(int(np.searchsorted(t, verdict.fall_time)), len(t) - 1)] = 2.0  # a vertical line
            self.fall_time = float(verdict.fall_time)
        reference = self._reference_curves(t)
        for k, axis in enumerate(("x", "y")):
            lo, hi = bounds[:, 2 * k], bounds[:, 2 * k + 1]
            self._base[f"zmp_{axis}"] = (
                t,
                lo * mm,
                hi * mm,
                zmp_ref[:, k] * mm,
                zmp_plan[:, k] * mm,
                cop_xy[k] * mm,
                reference[f"zmp_{axis}"],
                ds,
                fell,
            )
        com_plan = _charted(gait.com, n, stride, len(t))
        self._base["com"] = (
            t,
            com_plan[:, 1] * mm,
            com_y_sim * mm,
            com_z_sim * mm,
            reference["com"],
            ds,
            fell,
        )
        self._t = t
        self._trial = (gait, result, n, stride)
        self._cursor_index = -1
        self._joint_base()
        self._send(force_index=0)

    def _joint_base(self) -> None:
        if self._trial is None:
            return
        gait, result, n, stride = self._trial
        j = darwin.JOINT_INDEX[self.joint_dropdown.value]
        t = self._t
        commanded = np.degrees(_charted(np.asarray(gait.q, float)[:, j], n, stride, len(t)))
        if result is not None:
            simulated = np.degrees(
                _resample(np.asarray(result.t, float), np.asarray(result.q, float)[:, j], t)
            )
        else:
            simulated = np.full(len(t), np.nan)
        ds, fell = self._base["com"][-2:]
        self._base["joint"] = (t, commanded, simulated, self._reference_curves(t)["joint"], ds, fell)

    def _refresh_joint(self) -> None:
        with self._lock:
            self._refresh_joint_locked()

    def _refresh_joint_locked(self) -> None:
        self._joint_base()
        self.joint.title = f"{self.joint_dropdown.value} [deg]"
        if "joint" in self._base:
            self.joint.data = _drawable(
                self.joint, (*self._base["joint"], self._cursor_series(self._cursor_index))
            )

    # -- export ------------------------------------------------------------------------------------
    def to_csv(self) -> str:
        """The charted data of the trial on screen as CSV: one row per charted sample, one column per
        curve (mm, deg; an empty cell where a curve has no value, e.g. the CoP in flight); "" before
        the first trial. The Trials folder's export."""
        with self._lock:
            if "joint" not in self._base:
                return ""
            columns: dict[str, np.ndarray] = {"t [s]": self._t}
            for axis in ("x", "y"):
                _t, lo, hi, ref, planned, cop, pinned, _ds, _fell = self._base[f"zmp_{axis}"]
                columns[f"support {axis} min [mm]"], columns[f"support {axis} max [mm]"] = lo, hi
                columns[f"ZMP ref {axis} [mm]"], columns[f"ZMP planned {axis} [mm]"] = ref, planned
                columns[f"CoP measured {axis} [mm]"] = cop
                columns[f"reference ZMP {axis} [mm]"] = pinned
            _t, com_y, com_y_sim, com_z_sim, com_pinned, ds, _fell = self._base["com"]
            columns["CoM y planned [mm]"], columns["CoM y simulated [mm]"] = com_y, com_y_sim
            columns["CoM height simulated [mm]"] = com_z_sim
            columns["reference CoM y [mm]"] = com_pinned
            _t, commanded, simulated, joint_pinned, _ds, _fell = self._base["joint"]
            joint = self.joint_dropdown.value
            columns[f"{joint} commanded [deg]"], columns[f"{joint} simulated [deg]"] = commanded, simulated
            columns[f"reference {joint} [deg]"] = joint_pinned
            columns["double support"] = ds
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(columns)
        for row in zip(*columns.values(), strict=True):
            writer.writerow("" if not np.isfinite(v) else f"{v:.6g}" for v in row)
        return out.getvalue()

    # -- cursor ------------------------------------------------------------------------------------
    def _cursor_series(self, index: int) -> np.ndarray:
        now = np.full(len(self._t), -1.0)
        if 0 <= index < len(now):
            now[index] = 2.0
        return now

    def set_cursor(self, t: float, force: bool = False) -> bool:
        """Move the 'now' spike to replay time ``t``; throttled to one update per CURSOR_PERIOD."""
        with self._lock:
            return self._set_cursor(t, force)

    def _set_cursor(self, t: float, force: bool) -> bool:
        if not len(self._t):
            return False
        wall = time.perf_counter()
        if not force and wall - self._last_cursor < CURSOR_PERIOD:
            return False
        index = int(np.clip(np.searchsorted(self._t, self._t[0] + t), 0, len(self._t) - 1))
        if index == self._cursor_index:
            return False
        self._last_cursor = wall
        self._send(force_index=index)
        return True

    def _send(self, force_index: int) -> None:
        self._cursor_index = force_index
        now = self._cursor_series(force_index)
        with self._target.atomic():
            for chart, key in ((self.zmp["x"], "zmp_x"), (self.zmp["y"], "zmp_y"), (self.com, "com")):
                chart.data = _drawable(chart, (*self._base[key], now))
            self.joint.data = _drawable(self.joint, (*self._base["joint"], now))
