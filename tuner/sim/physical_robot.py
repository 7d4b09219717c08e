"""The MuJoCo DARwIn-OP behind the emulated bus: ``gait-tuner emulate --physics``.

Why: the kinematic emulator's servos follow their goals whatever the robot does, so a deploy to it
can never walk, sag or fall. Here the 20 MX-28 of :class:`~tuner.robot.emulator.Emulator` are the
position actuators of the model :func:`~tuner.sim.model.load_model` builds for a
:class:`~tuner.sim.model.ModelVariant` (the same model, servo figures and contacts ``simulate``
judges a gait on), and the CM-730's gyro and accelerometer are the model's IMU-site sensors. A
deployment streamed over the pty then walks, or falls, the simulated robot, and deploy's own fall
check sees it through the accelerometer, as it would on the robot.

The bus side stays in ``tuner.robot`` (numpy and pyserial only); this is its
:class:`~tuner.robot.emulator.ServoBackend`:

- **Commands.** After every write, the backend reads each servo's goal position, P gain, torque
  enable and torque limit registers. Goal -> ``ctrl`` (DESIGN.md §2: 0 rad = tick 2048); the
  actuator's stiffness scales with P (the firmware's Kp = P/8 acts on the duty cycle, so the
  stall-side torque per radian is linear in P; the model's figure of each joint is the profile's
  stiffness at that joint's profile P, so deploy's gains give the profile's robot, soft arms
  included); the torque clip scales with the torque limit (address 34, 1023 =
  the model's stall torque); a servo with torque off exerts nothing (back-EMF damping and gear
  friction stay: they are joint properties of the model). I and D gains are not modelled (deploy
  writes 0; the model card's servo section says what the P-only servo leaves out).
- **Readings.** Present position is the joint angle in ticks (the emulator rounds it to 12 bits),
  present speed the joint speed, present load the actuator torque over the stall torque (0.1 %
  units, CW negative); the gyro is the IMU site's angular rate (°/s, torso frame x fwd / y left /
  z up) and the accelerometer its specific force in g (+1 on z standing upright), which is how
  :class:`~tuner.robot.devices.SensorReading` decodes them and what deploy's fall check (tilt of
  the measured gravity from +z, forward when x < 0) expects. Readings are the state after the
  last physics step, so they are up to one step (2 ms) plus one batch old: a servo's reply lags its
  motion as the real one's does.
- **Support.** On the floor in the ``walk_ready`` keyframe (the default gait's first pose, soles
  flat), or ``hang``: the torso welded to a mocap handle :data:`HANG_LIFT` above that pose
  (``models/darwin_op/hang.xml``), legs free, for identification runs.
- **Motion start.** The robot first settles for :data:`~tuner.sim.run.SETTLE_TIME` holding the
  pose at the model's own gains (as simulate does; not counted as time). Then, as a person holds
  a robot whose servos are limp, it stands frozen in that pose, reporting it, until all 20 servos
  have torque on for the first time: the simulation (and its clock) starts there. After that a
  servo switched off goes limp.

Clocks. **Real time** (default): a physics thread steps the model on the wall clock, one
``mj_step`` per model timestep, catching up in batches (at most :data:`MAX_BATCH` of physics per
batch) when it was descheduled and sleeping to the next step's deadline otherwise. Commands are
time-stamped when they arrive and applied at that simulated time even when the physics catches up
late, so a late physics thread delays the readings, not the robot's response. :meth:`report` says
how far it fell behind. **Lockstep**: the physics clock follows the bus instead — every goal
SYNC_WRITE (the framework's 8 ms tick) advances the model by exactly one control period with the
previous goals, then applies the new ones, as :func:`~tuner.sim.run.simulate` does (zero-order
hold, DESIGN.md §5). A deploy over a lockstep emulator is deterministic however loaded the machine,
which is what the simulate-vs-emulator test needs; between ticks no time passes.

Live state: :meth:`subscribe` a callback that receives a :class:`LiveState` (qpos, CoM, time) after
each batch (real time) or tick (lockstep), on the thread that stepped; keep it short (e.g. put the
state into a ``queue.Queue`` for a viewer).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from tuner import darwin
from tuner.errors import ParameterError
from tuner.robot.bus import raise_thread_priority
from tuner.robot.devices import MX28, SERVO_IDS, word
from tuner.sim.metrics import FALL_TILT
from tuner.sim.model import (
    MODEL_DIR,
    SCENE_XML,
    ModelVariant,
    joint_actuator_ids,
    joint_dof_adr,
    joint_qpos_adr,
    load_model,
)
from tuner.sim.run import SETTLE_TIME

if TYPE_CHECKING:
    from tuner.robot.emulator import EmulatedServo

HANG_XML = MODEL_DIR / "hang.xml"
"""scene.xml plus a weld of the torso to a mocap handle."""
HANG_LIFT = 0.10
"""How far above its standing pose the hung torso is held: the soles clear the floor; m."""
REFERENCE_P_GAIN = 32
"""The P gain a bare model's servo figures are taken to be for (:meth:`PhysicalRobot.for_variant`
passes each joint's profile P instead: the model's stiffness is the profile's at that gain)."""
MAX_BATCH = 0.05
"""Most physics one real-time batch advances before the state is published again; s."""
MAX_TORQUE_REGISTER = 1023
"""Torque limit register value of 100 % (the stall torque); count."""


@dataclass(frozen=True, eq=False)
class LiveState:
    """The simulated robot at one moment, for a live view."""

    t: float
    """Simulated time since motion start (all 20 servos on); s."""
    qpos: np.ndarray
    """(nq,) MuJoCo qpos: free joint (position m, quaternion wxyz), then the joints in tree order
    (:func:`~tuner.sim.model.joint_qpos_adr` maps them to ID order); m, rad."""
    com: np.ndarray
    """(3,) whole-body centre of mass, world (one physics step before ``qpos``, as in simulate); m."""
    lag: float
    """How far the physics was behind the wall clock when it reached this state (0 in lockstep); s."""


@dataclass(frozen=True)
class RealtimeReport:
    """How the physics kept up with the wall clock since motion start."""

    simulated: float
    """Physics time advanced; s."""
    wall: float
    """Wall-clock time since motion start (equals ``simulated`` in lockstep); s."""
    busy: float
    """Wall time spent inside ``mj_step``; s."""
    max_lag: float
    """Largest delay between when a physics step was due and when it ran (0 in lockstep); s."""
    late_batches: int
    """Batches that started more than one control period (8 ms) behind; count."""
    batches: int
    """Batches (real time) or ticks (lockstep) stepped; count."""

    @property
    def realtime_factor(self) -> float:
        """Simulated time per wall second (1.0 = kept up; in lockstep the bus sets the pace); 1."""
        return self.simulated / self.wall if self.wall > 0 else 0.0

    @property
    def headroom(self) -> float:
        """Simulated time per second of stepping: how many times faster than real time it could run; 1."""
        return self.simulated / self.busy if self.busy > 0 else math.inf

    def describe(self) -> str:
        """One line for a person."""
        if self.batches == 0:
            return "physics: never started (no servo had torque on)"
        return (
            f"physics: {self.simulated:.2f} s simulated in {self.wall:.2f} s wall "
            f"(real-time factor {self.realtime_factor:.3f}, "
            f"stepping {self.headroom:.0f}x faster than real time), "
            f"max lag {self.max_lag * 1e3:.1f} ms, {self.late_batches} of {self.batches} batches "
            f"more than {darwin.CONTROL_PERIOD * 1e3:.0f} ms late"
        )


@dataclass(frozen=True, eq=False)
class _Command:
    """What the 20 servos' registers ask of the actuators from simulated time ``t`` on (ID order)."""

    t: float
    """Simulated time it takes effect; s."""
    ctrl: np.ndarray
    """(20,) goal angles; rad."""
    kp: np.ndarray
    """(20,) stiffness (0 with torque off); N·m/rad."""
    kv: np.ndarray
    """(20,) actuator damping, if the model has any (0 with torque off); N·m·s/rad."""
    force: np.ndarray
    """(20,) torque clip (stall torque × torque limit, 0 with torque off); N·m."""


@dataclass(frozen=True, eq=False)
class _Readings:
    """The servos' and the IMU's view of one physics state (ID order): rad, rad/s, fraction of the
    stall torque, °/s, g."""

    q: np.ndarray
    qd: np.ndarray
    load: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


class PhysicalRobot:
    """A :class:`~tuner.robot.emulator.ServoBackend` that is the MuJoCo robot (module docstring).

    ``model`` is what :func:`~tuner.sim.model.load_model` built for the robot (scene or hang), owned
    from now on: its actuator gains are rewritten as P gains and torque limits arrive.
    ``reference_p_gain`` is the P gain its actuator figures stand for, per ID or for all;
    ``latency`` delays every command from its arrival on the bus to the actuators (0: the next
    physics step, as simulate applies a tick's targets at once); a latency is a servo figure to
    identify, and the perturbation set's "one tick of extra latency" is ``latency=0.008``.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        hang: bool = False,
        lockstep: bool = False,
        reference_p_gain: int | np.ndarray = REFERENCE_P_GAIN,
        period: float = darwin.CONTROL_PERIOD,
        latency: float = 0.0,
        realtime_priority: int = 0,
    ) -> None:
        if not (math.isfinite(latency) and 0.0 <= latency <= 1.0):
            raise ParameterError("latency", latency, "0..1 s")
        self.model = model
        self.latency = latency
        self.hang = hang
        self.lockstep = lockstep
        self.realtime_priority = realtime_priority
        self.scheduling = "not started"
        dt = float(model.opt.timestep)
        self._dt = dt
        self._steps_per_period = max(1, round(period / dt))
        self._act = joint_actuator_ids(model)
        self._qadr = joint_qpos_adr(model)
        self._dadr = joint_dof_adr(model)
        p_ref = np.broadcast_to(np.asarray(reference_p_gain, dtype=float), (darwin.NUM_JOINTS,))
        if not np.all(p_ref > 0):
            raise ParameterError("reference_p_gain", reference_p_gain, "P gains > 0 (1..254)")
        # A position actuator: force = kp (ctrl - q) - kv q̇, i.e. gain kp, bias (0, -kp, -kv).
        self._kp_per_p = model.actuator_gainprm[self._act, 0] / p_ref
        self._kv = -model.actuator_biasprm[self._act, 2].copy()
        self._stall = model.actuator_forcerange[self._act, 1].copy()
        self._torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, darwin.TORSO_BODY)
        self._gyro = self._sensor_adr(darwin.GYRO_SENSOR)
        self._accel = self._sensor_adr(darwin.ACCEL_SENSOR)
        self.data = mujoco.MjData(model)
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, darwin.WALK_READY_KEY)
        if key < 0:
            raise ParameterError("model", "no walk_ready keyframe", "a model with tuner's keyframes")
        mujoco.mj_resetDataKeyframe(model, self.data, key)
        if hang:
            if model.nmocap != 1 or model.neq < 1:
                raise ParameterError("model", "no hang handle", f"the hang scene ({HANG_XML.name})")
            self.data.qpos[2] += HANG_LIFT
            self.data.mocap_pos[0] = self.data.qpos[:3]
            self.data.mocap_quat[0] = self.data.qpos[3:7]
        # Settle as simulate does: on the first step the soles only just touch (no contact force yet).
        mujoco.mj_step(model, self.data, nstep=max(1, round(SETTLE_TIME / dt)))
        self._lock = threading.Lock()
        self._pending: collections.deque[_Command] = collections.deque()
        self._listeners: list[Callable[[LiveState], None]] = []
        self.motion_start: float | None = None
        """perf_counter time when all 20 servos first had torque on: simulated time 0 (None: not yet)."""
        self._steps = 0
        self._started = threading.Event()
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self._busy = self._max_lag = 0.0
        self._batches = self._late = 0
        self._readings = self._read()
        self._live = self._live_state(0.0)
        self._origin = self._live
        """The state at motion start (before it: the settled start pose)."""

    @classmethod
    def for_variant(
        cls,
        variant: ModelVariant | None = None,
        *,
        hang: bool = False,
        lockstep: bool = False,
        latency: float | None = None,
        realtime_priority: int = 0,
    ) -> PhysicalRobot:
        """The robot of ``variant`` (nominal by default), on the floor or hung.

        ``latency`` None: the variant's bus delay (its profile's delay ticks, as ``simulate`` plays it),
        so the emulator's robot answers a goal as late as the simulated one does."""
        variant = variant or ModelVariant()
        if latency is None:
            latency = variant.delay_ticks * darwin.CONTROL_PERIOD
        model = load_model(variant, HANG_XML if hang else SCENE_XML)
        # The model's stiffness of each joint is the profile's at that joint's P gain (arms at 8).
        reference = np.array([variant.profile.gains(i).p for i in darwin.JOINT_IDS])
        return cls(
            model,
            hang=hang,
            lockstep=lockstep,
            reference_p_gain=reference,
            latency=latency,
            realtime_priority=realtime_priority,
        )

    def _sensor_adr(self, name: str) -> int:
        sensor = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        if sensor < 0:
            raise ParameterError(
                "model", f"no sensor {name!r}", "a model with the IMU site's gyro and accelerometer"
            )
        return int(self.model.sensor_adr[sensor])

    # -- ServoBackend ----------------------------------------------------------------------------

    def start(self) -> None:
        if self.lockstep or self._thread is not None:
            return
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="physics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running.clear()
        self._started.set()  # wake a thread still waiting for motion start
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def command(self, now: float, servos: Mapping[int, EmulatedServo], tick: bool) -> None:
        tables = [servos[i].table for i in SERVO_IDS]
        enabled = np.array([t[MX28.TORQUE_ENABLE] for t in tables], dtype=float)
        if not self._started.is_set():
            if not enabled.all():
                return  # the robot is still held: the registers are read again at the next write
            self.motion_start = now
            self._origin = self._live
            self._started.set()
        elif self.lockstep and tick:
            self._advance(self._steps_per_period, lag=0.0)
        goal = np.array([word(t, MX28.GOAL_POSITION) for t in tables], dtype=float)
        p_gain = np.array([t[MX28.P_GAIN] for t in tables], dtype=float)
        limit = np.array([word(t, MX28.TORQUE_LIMIT) for t in tables], dtype=float)
        at = self.latency + (self._steps * self._dt if self.lockstep else now - (self.motion_start or now))
        with self._lock:
            self._pending.append(
                _Command(
                    t=at,
                    ctrl=(goal - darwin.TICK_CENTRE) * darwin.RAD_PER_TICK,
                    kp=self._kp_per_p * p_gain * enabled,
                    kv=self._kv * enabled,
                    force=self._stall
                    * np.minimum(limit, MAX_TORQUE_REGISTER)
                    / MAX_TORQUE_REGISTER
                    * enabled,
                )
            )

    def servo_state(self, servo_id: int, now: float) -> tuple[float, float, float]:
        r, i = self._readings, servo_id - 1
        return (
            darwin.TICK_CENTRE + float(r.q[i]) / darwin.RAD_PER_TICK,
            float(r.qd[i]) / darwin.RAD_PER_TICK,
            float(r.load[i]),
        )

    def imu(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        r = self._readings
        return r.gyro, r.accel

    # -- live state and report -------------------------------------------------------------------

    def subscribe(self, callback: Callable[[LiveState], None]) -> None:
        """Call ``callback(state)`` after every batch / tick, on the stepping thread (keep it short)."""
        self._listeners.append(callback)

    def unsubscribe(self, callback: Callable[[LiveState], None]) -> None:
        self._listeners.remove(callback)

    @property
    def live(self) -> LiveState:
        """The latest state."""
        return self._live

    def describe_robot(self) -> str:
        """Where the robot went since motion start and whether it is still up, for a person."""
        moved = self._live.com - self._origin.com
        x, y = self._live.qpos[4:6]
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))
        state = "fallen" if tilt > math.degrees(FALL_TILT) else "upright"
        return (
            f"robot: centre of mass moved {moved[0]:+.3f} m forward, {moved[1]:+.3f} m left since motion "
            f"start; {state} (torso tilted {tilt:.0f}°)"
        )

    def report(self) -> RealtimeReport:
        """How the physics has kept up so far."""
        simulated = self._steps * self._dt
        if self.lockstep or self.motion_start is None:
            wall = simulated
        else:
            wall = time.perf_counter() - self.motion_start
        return RealtimeReport(simulated, wall, self._busy, self._max_lag, self._late, self._batches)

    # -- stepping --------------------------------------------------------------------------------

    def _run(self) -> None:
        self.scheduling = raise_thread_priority(self.realtime_priority)
        self._started.wait()
        max_batch = max(1, round(MAX_BATCH / self._dt))
        while self._running.is_set():
            assert self.motion_start is not None
            due = time.perf_counter() - self.motion_start
            behind = math.floor(due / self._dt) - self._steps
            if behind <= 0:
                time.sleep(max(0.0, self.motion_start + (self._steps + 1) * self._dt - time.perf_counter()))
                continue
            lag = due - (self._steps + 1) * self._dt
            self._advance(min(behind, max_batch), lag)

    def _advance(self, steps: int, lag: float) -> None:
        """Step ``steps`` timesteps, applying each pending command at its time; publish the state."""
        model, data = self.model, self.data
        end = self._steps + steps
        while self._steps < end:
            now_sim = self._steps * self._dt
            with self._lock:
                while self._pending and self._pending[0].t <= now_sim + 1e-9:
                    self._apply(self._pending.popleft())
                next_at = self._pending[0].t if self._pending else math.inf
            until = end if math.isinf(next_at) else min(end, math.ceil(next_at / self._dt - 1e-9))
            n = max(1, until - self._steps)
            start = time.perf_counter()
            mujoco.mj_step(model, data, nstep=n)
            self._busy += time.perf_counter() - start
            self._steps += n
        self._batches += 1
        self._max_lag = max(self._max_lag, lag)
        self._late += lag > darwin.CONTROL_PERIOD
        self._readings = self._read()
        self._live = self._live_state(lag)
        for listener in list(self._listeners):
            listener(self._live)

    def _apply(self, c: _Command) -> None:
        act = self._act
        self.data.ctrl[act] = c.ctrl
        self.model.actuator_gainprm[act, 0] = c.kp
        self.model.actuator_biasprm[act, 1] = -c.kp
        self.model.actuator_biasprm[act, 2] = -c.kv
        self.model.actuator_forcerange[act, 0] = -c.force
        self.model.actuator_forcerange[act, 1] = c.force

    def _read(self) -> _Readings:
        d = self.data
        return _Readings(
            q=d.qpos[self._qadr].copy(),
            qd=d.qvel[self._dadr].copy(),
            load=d.actuator_force[self._act] / self._stall,
            gyro=np.degrees(d.sensordata[self._gyro : self._gyro + 3]),
            accel=d.sensordata[self._accel : self._accel + 3] / darwin.GRAVITY,
        )

    def _live_state(self, lag: float) -> LiveState:
        return LiveState(
            t=self._steps * self._dt,
            qpos=self.data.qpos.copy(),
            com=self.data.subtree_com[self._torso].copy(),
            lag=lag,
        )
