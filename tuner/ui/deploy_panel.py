"""The Deploy panel: connect to a DARwIn-OP, put an accepted gait on it after a confirmation, STOP.

Why it is shaped this way (issue 6, DESIGN.md §6 and §8):

* **STOP is never out of reach.** While a robot is connected, a red STOP button sits at the very top
  of the control panel, outside every folder, with the stream's progress under it; it calls
  :meth:`tuner.robot.stream.Deployment.stop`, which is thread-safe and idempotent, and the robot
  holds its last commanded pose. It is disabled (but still shown) when nothing is streaming.
* **Nothing moves without a confirmation.** "Deploy" runs every check first (constructing the
  :class:`~tuner.robot.stream.Deployment` does: verdict, joint limits, speed, ticks, servos present);
  a refusal is shown as text in the panel and nothing is sent. Only a passed check opens a modal, in
  the browser tab that asked, saying what will move; "Move the robot" starts the stream.
* **Robot I/O never runs on a GUI callback thread where it can block.** Connecting (ping, power the
  bus, survey 20 servos — up to seconds with a servo missing) runs in its own thread with a progress
  bar; streaming runs in the Deployment's thread; a monitor thread mirrors its status and progress
  into the panel at 10 Hz and, when it ends, shows the outcome and logs the deployment into the
  session recording (``Recording.log_deployment``).
* **No dead buttons:** Deploy is disabled until a robot is connected and a gait is chosen, and while a
  stream runs; Disconnect is disabled while streaming; the port fields are locked while connected.

The gait list is the accepted gaits of the gaits folder, newest (= last accepted) first. Gait files
are read with the numpy-only :meth:`tuner.robot.checks.GaitFrames.read`, exactly as ``gait-tuner deploy``
reads them, so the browser and the command line deploy the same bytes.
"""

from __future__ import annotations

import html
import threading
from collections.abc import Callable
from pathlib import Path

import viser

from tuner.errors import TunerError
from tuner.robot import emulator
from tuner.robot.calibration import load_offsets
from tuner.robot.checks import DeployConfig, GaitFrames
from tuner.robot.connect import Robot, connect, list_ports
from tuner.robot.stream import Deployment
from tuner.ui import trials
from tuner.ui.strip import RobotLine

POLL_PERIOD = 0.1
"""How often the monitor copies a running deployment's status and progress into the panel; s."""
NO_PORTS = "(no serial ports found)"
NO_GAITS = "(no accepted gait yet)"
OUTCOME_COLOURS = {"completed": "#1a7f37", "stopped": "#9a6700", "fault": "#b00020"}


def _problem(exc: BaseException) -> str:
    """One line for a person: a TunerError's own text, anything else with its type (never a traceback)."""
    return str(exc) if isinstance(exc, TunerError) else f"{type(exc).__name__}: {exc}"


def _is_usb(port: str) -> bool:
    """A USB serial adapter (the CM-730's FTDI link shows up as ttyUSB*, some adapters as ttyACM*)."""
    name = Path(port).name
    return name.startswith(("ttyUSB", "ttyACM")) or "usb" in port.lower()


def connection_markdown(robot: Robot, voltage: float | None) -> str:
    """The status line of a connected robot: servos found and missing, supply voltage, port notes."""
    supply = "voltage unread" if voltage is None else f"{voltage:.1f} V"
    first, *rest = robot.describe().splitlines()
    head = f"**Connected:** {first}, {supply}"
    if robot.missing:
        head += f" — **{len(robot.missing)} missing, deploy will refuse**"
    return "  \n".join([head, *(html.escape(line) for line in rest)])


def confirmation_markdown(deployment: Deployment, offsets_path: str) -> str:
    """What the confirmation modal says: what will move, which gait, how long, and the checks."""
    cfg = deployment.config
    frames = deployment.frames
    gait_seconds = len(deployment.goals) * cfg.period
    verdict = frames.verdict or {}
    walked = "walked" if verdict.get("walked") else "did not walk"
    figures = [
        f"{verdict[k]:.3f} {unit}" for k, unit in (("distance", "m"), ("speed", "m/s")) if k in verdict
    ]
    simulated = f"simulated verdict: {walked}" + (f" ({', '.join(figures)})" if figures else "")
    offsets = f"offsets from `{offsets_path}`" if offsets_path else "no calibration offsets (all 0)"
    lines = [
        "**This moves the robot.**",
        f"All 20 servos on `{deployment.robot.port}` are torqued on ({cfg.describe_gains()}, robot "
        f"profile {cfg.profile.name!r}). The robot moves from its present "
        f"pose to the gait's first frame in a smooth ramp of at least {cfg.ramp_min_duration:.1f} s, then "
        f"walks **{frames.name}** for {gait_seconds:.2f} s ({len(deployment.goals)} frames every "
        f"{cfg.period * 1e3:.0f} ms).",
        "Checks passed: " + simulated + "; every angle finite and inside its joint limits; every goal "
        f"inside 0..4095 ticks and the servos' own limits; no joint faster than {cfg.speed_fraction:.0%} "
        f"of the MX-28's no-load speed; {offsets}.",
        "Stand the robot on the floor (or hold it by its harness) with room in front. **STOP** at the top "
        "of the panel stops the stream at once; the robot then holds its last pose, torque on.",
    ]
    if deployment.warning:
        lines.insert(1, f"**Warning:** {deployment.warning}")
    return "\n\n".join(lines)


def outcome_html(outcome: str, detail: str, gait: str, logged: str) -> str:
    """How a finished deployment is reported: the outcome in colour, why, and where it was logged."""
    colour = OUTCOME_COLOURS.get(outcome, "#5a6470")
    return (
        f"<div style='font-size:0.875em'><b>{html.escape(gait)}</b>: <span style='color:{colour};"
        f"font-weight:700'>{html.escape(outcome.upper())}</span> — {html.escape(detail)}"
        f"<div style='color:#5a6470;font-size:0.9em'>{html.escape(logged)}</div></div>"
    )


class DeployPanel:
    """The Deploy folder, the top STOP strip, and the connection / deployment state behind them.

    Thread-safe: every GUI callback, the connect thread and the monitor thread go through
    ``self._lock`` for the state (``robot``, ``deployment``) and then redraw the controls from it.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        gaits_dir: Path,
        recording=None,
        *,
        config: DeployConfig | None = None,
        order: float = 35,
        on_robot: Callable[[RobotLine | None], None] | None = None,
    ) -> None:
        """``config`` defaults to the margins ``gait-tuner deploy`` uses; ``order`` places the folder;
        ``on_robot`` hears the robot's state (None: not connected) for the status strip."""
        self._on_robot = on_robot
        self.server = server
        self.gaits_dir = Path(gaits_dir)
        self.recording = recording
        self.config = config or DeployConfig(lock_memory=False)  # see DeployConfig.lock_memory
        self.robot: Robot | None = None
        self.deployment: Deployment | None = None
        """The running deployment, or the last one (its ``log`` stays readable)."""
        self._lock = threading.RLock()
        self._connecting = False
        self._streaming = False
        self._last_outcome = "nothing deployed yet"
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._modals: list = []
        self._build_strip()
        self._build_folder(order)
        self.refresh_ports()
        self.refresh_gaits()

    # -- layout ------------------------------------------------------------------------------------
    def _build_strip(self) -> None:
        """STOP and the stream's progress, at the top of the control panel, outside every folder."""
        gui = self.server.gui
        self.stop_button = gui.add_button(
            "STOP ROBOT (Esc)",
            color="red",
            icon=viser.Icon.HAND_STOP,
            order=-10,
            visible=False,
            disabled=True,
            hint="Stop streaming now; the robot holds its last commanded pose (torque stays on).",
        )
        self.stream_progress = gui.add_progress_bar(0.0, animated=True, color="red", order=-9, visible=False)
        self.strip_status = gui.add_markdown("", order=-8, visible=False)
        self.stop_button.on_click(lambda _e: self.stop())

    def _build_folder(self, order: float) -> None:
        gui = self.server.gui
        with gui.add_folder("Deploy to robot", order=order, expand_by_default=False):
            self.ports = gui.add_dropdown(
                "Serial ports",
                (NO_PORTS,),
                hint="The ptys of running `gait-tuner emulate`s (newest first), then this machine's serial "
                "ports, USB adapters first.",
            )
            self.refresh_ports_button = gui.add_button(
                "Refresh ports", icon=viser.Icon.REFRESH, hint="List the serial ports again."
            )
            self.port = gui.add_text(
                "Port",
                "",
                hint="The port to connect to: pick one above, or type a path such as the pty printed "
                "by `gait-tuner emulate`.",
            )
            self.connect_button = gui.add_button(
                "Connect",
                icon=viser.Icon.PLUG_CONNECTED,
                disabled=True,
                hint="Ping the CM-730, power the servo bus and find the 20 servos (nothing moves).",
            )
            self.disconnect_button = gui.add_button(
                "Disconnect", icon=viser.Icon.PLUG_CONNECTED_X, visible=False, hint="Close the port."
            )
            self.connect_progress = gui.add_progress_bar(100.0, animated=True, visible=False)
            self.connection = gui.add_markdown("Not connected.")
            self.offsets = gui.add_text(
                "Offsets file",
                "",
                hint="Optional: the robot's Data/config.ini; its [Offset] block (ID_01..ID_20, ticks) is "
                "added to every goal.",
            )
            self.gait = gui.add_dropdown(
                "Gait", (NO_GAITS,), hint="An accepted gait from the gaits folder (newest first)."
            )
            self.deploy_button = gui.add_button(
                "Deploy",
                icon=viser.Icon.ROBOT,
                color="orange",
                disabled=True,
                hint="Check the gait against the robot, then ask before anything moves.",
            )
            self.message = gui.add_html("", visible=False)
        self.ports.on_update(self._port_picked)
        self.refresh_ports_button.on_click(lambda _e: self.refresh_ports())
        self.port.on_update(lambda _e: self._redraw())
        self.connect_button.on_click(self._connect_clicked)
        self.disconnect_button.on_click(lambda _e: self.disconnect())
        self.deploy_button.on_click(self._deploy_clicked)

    def _connect_clicked(self, _event: viser.GuiEvent) -> None:
        self.connect()

    # -- lists ---------------------------------------------------------------------------------------
    def refresh_ports(self) -> None:
        """List the emulators' ptys and the serial ports; an empty Port field gets the first emulator or
        USB adapter (never a built-in /dev/ttyS*, which is no robot's bus)."""
        try:
            emulated = emulator.running_ports()
            found = emulated + [p for p in list_ports() if p not in emulated]
        except Exception as exc:  # a broken port enumeration must not break the panel
            emulated = found = []
            self._say(f"Could not list serial ports: {_problem(exc)}")
        self.ports.options = tuple(found) or (NO_PORTS,)
        self.ports.value = self.ports.options[0]  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
        likely = [p for p in found if p in emulated or _is_usb(p)]
        if likely and not self.port.value.strip():
            self.port.value = likely[0]  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
        self._redraw()

    def _port_picked(self, event) -> None:
        if event.client_id is not None and self.ports.value != NO_PORTS:
            self.port.value = self.ports.value  # type: ignore[misc]  # viser's value setter is not adjacent to its getter

    def refresh_gaits(self, select: str | None = None) -> None:
        """List the accepted gaits (newest first) and choose ``select`` or the newest."""
        names = trials.list_saved(self.gaits_dir)
        self.gait.options = tuple(names) or (NO_GAITS,)
        self.gait.value = select if select in names else self.gait.options[0]  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
        self._redraw()

    # -- connect / disconnect ------------------------------------------------------------------------
    def connect(self, port: str | None = None) -> threading.Thread | None:
        """Connect to ``port`` (default: the Port field) in a background thread, which is returned."""
        port = (port if port is not None else self.port.value).strip()
        with self._lock:
            if self._closed or self._connecting or self.robot is not None:
                return None
            if not port:
                self._say("Type or pick a port first.")
                return None
            self._connecting = True
        self.connection.content = (
            f"Connecting to `{port}`: pinging the CM-730, powering the servo bus, finding 20 servos…"
        )
        self._redraw()
        thread = threading.Thread(target=self._connect_job, args=(port,), name="deploy-connect", daemon=True)
        self._threads.append(thread)
        thread.start()
        return thread

    def _connect_job(self, port: str) -> None:
        robot = None
        try:
            robot = connect(port, self.config)
            text = connection_markdown(robot, self._voltage(robot))
        except Exception as exc:  # the panel says why; the session goes on
            text = f"**Not connected** to `{port}`: {_problem(exc)}"
        with self._lock:
            self._connecting = False
            if self._closed and robot is not None:
                robot.close()
                robot = None
            self.robot = robot
        self.connection.content = text
        self._say(None)
        self._redraw()

    @staticmethod
    def _voltage(robot: Robot) -> float | None:
        """The supply voltage for the status line; None if the CM-730 did not answer this one read."""
        try:
            return robot.sensors().voltage
        except TunerError:
            return None

    def disconnect(self) -> None:
        """Close the port (refused while a deployment streams: STOP first)."""
        with self._lock:
            if self._streaming:
                self._say("A deployment is running: press STOP first.")
                return
            robot, self.robot = self.robot, None
            self._close_modals()
        if robot is not None:
            robot.close()
            self.connection.content = f"Disconnected from `{robot.port}`."
        self._redraw()

    # -- deploy ------------------------------------------------------------------------------------
    def prepare(self) -> Deployment | None:
        """Run every check for the chosen gait on the connected robot; the Deployment (not started),
        or None with the refusal shown in the panel. Nothing is sent to the robot here."""
        with self._lock:
            robot, streaming = self.robot, self._streaming
        if robot is None:
            self._say("Connect to the robot first.")
            return None
        if streaming:
            self._say("A deployment is already running.")
            return None
        if self.gait.value == NO_GAITS:
            self._say("Accept a gait in the Trials folder first.")
            return None
        offsets_path = self.offsets.value.strip()
        try:
            frames = GaitFrames.read(self.gaits_dir / f"{trials.check_name(self.gait.value)}.npz")
            offsets = load_offsets(Path(offsets_path).expanduser()) if offsets_path else None
            deployment = Deployment(robot, frames, offsets=offsets, config=self.config)
        except Exception as exc:  # a refusal or an unreadable file: text in the panel, nothing moved
            self._say(
                f"<b style='color:#b00020'>Refused — nothing moved:</b> {html.escape(_problem(exc))}",
                raw=True,
            )
            return None
        self._say(None)
        return deployment

    def _deploy_clicked(self, event) -> None:
        deployment = self.prepare()
        if deployment is None:
            return
        gui = event.client.gui if event.client is not None else self.server.gui
        modal = gui.add_modal(f"Deploy {deployment.frames.name}?")
        with modal:
            gui.add_markdown(confirmation_markdown(deployment, self.offsets.value.strip()))
            move = gui.add_button("Move the robot", color="red", icon=viser.Icon.PLAYER_PLAY)
            cancel = gui.add_button("Cancel", icon=viser.Icon.X)
        with self._lock:
            self._modals.append(modal)

        def answered(go: bool) -> Callable:
            def handler(_event) -> None:
                with self._lock:
                    if modal not in self._modals:
                        return
                    self._modals.remove(modal)
                modal.close()
                if go:
                    self.deploy(deployment)
                else:
                    self._say("Not moved.")

            return handler

        move.on_click(answered(True))
        cancel.on_click(answered(False))

    def deploy(self, deployment: Deployment) -> bool:
        """Start a prepared deployment (after the confirmation); False, with the reason shown, if the
        robot was disconnected meanwhile or another deployment runs."""
        with self._lock:
            if self._closed or deployment.robot is not self.robot:
                self._say("The connection changed since the checks ran: not moved. Deploy again.")
                return False
            if self._streaming:
                self._say("A deployment is already running.")
                return False
            self._close_modals()
            self._streaming = True
            self.deployment = deployment
            deployment.start()
            monitor = threading.Thread(
                target=self._watch, args=(deployment,), name="deploy-monitor", daemon=True
            )
            self._threads.append(monitor)
            monitor.start()
        self._say(None)
        self.stream_progress.value = 0.0  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
        self.strip_status.content = f"**Deploying {deployment.frames.name}:** {deployment.status}"
        self._redraw()
        return True

    def stop(self) -> None:
        """STOP: end the stream now (safe from any thread, any number of times)."""
        with self._lock:
            deployment = self.deployment if self._streaming else None
        if deployment is not None:
            deployment.stop()
            self.strip_status.content = "**Stopping…** the robot holds its last commanded pose."
            self._tell_robot("stopping… the robot holds its last commanded pose")

    def _watch(self, deployment: Deployment) -> None:
        """Monitor thread: mirror status and progress; at the end show the outcome and record it."""
        name = deployment.frames.name
        while not deployment.wait(POLL_PERIOD):
            self.stream_progress.value = round(100.0 * deployment.progress, 1)  # type: ignore[misc]  # viser's value setter is not adjacent to its getter
            self.strip_status.content = f"**Deploying {name}:** {deployment.status}"
            self._tell_robot()
        log = deployment.log
        logged = self._record(log)
        detail = deployment.status.removeprefix(f"{log.outcome}: ")
        self._say(outcome_html(log.outcome, detail, name, logged), raw=True)
        with self._lock:
            self._last_outcome = f"last deployment: {name} {log.outcome}"
            self._streaming = False
            lost = deployment.port_lost and self.robot is deployment.robot
            if lost:
                self.robot = None
        if lost:
            deployment.robot.close()
            self.connection.content = f"**Disconnected:** {html.escape(log.reason)}. Reconnect to go on."
        self._redraw()

    def _record(self, log) -> str:
        """Log a finished deployment into the session recording; where it went, for the panel."""
        if not getattr(self.recording, "enabled", False):
            return "Recording is off: this deployment was not recorded."
        try:
            index = self.recording.log_deployment(log)
        except Exception as exc:  # a full disk must not hide the outcome
            return f"Not recorded: {_problem(exc)}"
        return f"Recorded as deploy/deploy_{index:03d} in {self.recording.path}."

    # -- state -> controls ---------------------------------------------------------------------------
    def _redraw(self) -> None:
        """Set every control from the state, under the lock so two threads cannot interleave."""
        with self._lock:
            connected, connecting, streaming = self.robot is not None, self._connecting, self._streaming
            self.stop_button.visible = connected or streaming
            self.stop_button.disabled = not streaming
            self.stream_progress.visible = streaming
            self.strip_status.visible = connected or streaming
            if self.robot is not None and not streaming:
                self.strip_status.content = (
                    f"Robot on `{self.robot.port}`, nothing streaming ({self._last_outcome})."
                )
            self.connect_progress.visible = connecting
            self.connect_button.visible = not connected
            self.connect_button.disabled = connecting or not self.port.value.strip()
            self.disconnect_button.visible = connected
            self.disconnect_button.disabled = streaming
            locked = connected or connecting
            self.port.disabled = self.refresh_ports_button.disabled = locked
            self.ports.disabled = locked or self.ports.value == NO_PORTS
            self.offsets.disabled = streaming
            self.gait.disabled = streaming or self.gait.value == NO_GAITS
            self.deploy_button.disabled = not connected or streaming or self.gait.value == NO_GAITS
            self._tell_robot()

    def _tell_robot(self, text: str | None = None) -> None:
        """Hand the robot's state to the status strip (``on_robot``)."""
        if self._on_robot is None:
            return
        with self._lock:
            robot, deployment, streaming = self.robot, self.deployment, self._streaming
            outcome = self._last_outcome
        if robot is None and not streaming:
            self._on_robot(None)
            return
        port = robot.port if robot is not None else deployment.robot.port if deployment is not None else ""
        if streaming and deployment is not None:
            status = text or f"{deployment.frames.name}: {deployment.status}"
            line = RobotLine(port, True, deployment.progress, status)
        else:
            line = RobotLine(port, False, 0.0, text or outcome)
        self._on_robot(line)

    def _say(self, text: str | None, raw: bool = False) -> None:
        """Show a message under the Deploy button (plain text is escaped; ``raw`` is trusted HTML)."""
        self.message.content = "" if not text else text if raw else html.escape(text)
        self.message.visible = bool(text)

    def _close_modals(self) -> None:
        for modal in self._modals:
            modal.close()
        self._modals.clear()

    # -- lifecycle ---------------------------------------------------------------------------------
    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until no connect or monitor thread runs (tests); False on timeout."""
        for thread in list(self._threads):
            thread.join(timeout)
        alive = [t for t in self._threads if t.is_alive()]
        self._threads = alive
        return not alive

    def close(self, timeout: float = 5.0) -> None:
        """Stop any deployment (it is still recorded), wait for it, and close the port."""
        with self._lock:
            self._closed = True
            deployment = self.deployment if self._streaming else None
        if deployment is not None:
            deployment.stop()
        self.wait_idle(timeout)
        with self._lock:
            robot, self.robot = self.robot, None
        if robot is not None:
            robot.close()
