"""A simulated ArduSub vehicle on the wire: the plant, the actuation chain and the sensing
models behind a MAVLink 2 endpoint that behaves like ArduSub SITL as observed
(docs/ardusub.md, section 8 above all; sections 1-5 where 8 is silent).

What it does, and where each behaviour comes from:
- Listens where SITL's SERIAL0 does, tcp:127.0.0.1:5760 (sec. 4), so one daemon configuration
  works for both; also `udp:HOST:PORT` (answer whoever sends) and `udpout:HOST:PORT` (send to a
  fixed address, as SITL's MAVProxy --out). Each client is its own "port" with its own message
  intervals and stream rates, as ArduPilot keeps them per channel.
- HEARTBEAT at 1 Hz: type 12, autopilot 3, component 1, base_mode 81 / 209 (+8 in AUTO, GUIDED,
  CIRCLE, POSHOLD), custom_mode = mode number, system_status 3 standby / 4 armed / 5 while a
  failsafe holds (sec. 5, 8). Boots in MANUAL.
- COMMAND_LONG with COMMAND_ACK: ARM_DISARM (400) from any sender (sec. 5: arming is not
  sysid-checked), DO_SET_MODE (176), SET_MESSAGE_INTERVAL (511), REQUEST_MESSAGE (512); others
  UNSUPPORTED. SET_MODE (11) is ACKed with command 11, as ArduPilot does.
- SET_MESSAGE_INTERVAL as observed (sec. 8): 4000 us is the fastest accepted; faster (1000 us
  was observed) is DENIED with a STATUSTEXT (the text here is ours); NAMED_VALUE_FLOAT, and any
  message the vehicle cannot schedule, DENIED; 0 = back to the stream rate, -1 = stop; above
  60 s clamped to 60 s (sec. 5).
- REQUEST_DATA_STREAM sets a stream's rate and, as in ArduPilot, resets the intervals of the
  messages in that stream to it. Defaults with nothing requested (sec. 8): ATTITUDE, AHRS2,
  VFR_HUD 10 Hz; GLOBAL_POSITION_INT, LOCAL_POSITION_NED 3 Hz; SYS_STATUS, RC_CHANNELS,
  SERVO_OUTPUT_RAW 2 Hz; NAMED_VALUE_FLOAT (9 names incl. PilotGain) 2 Hz each.
  ATTITUDE_QUATERNION is in no stream: only sent when requested.
- Messages of equal interval go out together, in one write, as ArduPilot's deferred-message
  buckets send them (GCS_Common.cpp); a client sees one burst per interval, not one per message.
- Pilot input (MANUAL_CONTROL, RC_CHANNELS_OVERRIDE): accepted only from the GCS sysid with the
  right target, turned into RC channels read at 50 Hz, mixed into servo PWMs, by sim/pilot.py
  and sim/thrusters.py unchanged (sec. 1-3, 8). The sim only moves bytes.
- The pilot-input failsafe of a vehicle without an RC receiver (sec. 8, SIM_RC_FAIL=1): no GCS
  pilot input for FS_PILOT_TIMEOUT (3 s) -> STATUSTEXT "Lost manual control" (severity 2),
  neutral, "Disarming motors" (FS_PILOT_INPUT=2), system_status 5 until input resumes.
- Paced in real time on absolute deadlines (400 Hz, ArduSub's main loop); the plant
  (sim/vehicle.py) and the thrusters' lag step once per loop. The vehicle in the water is a
  sim/plant.py PlantSpec (`--plant FILE`: body, thrust curve, lag, control authority, current;
  default the Wu 2018 Heavy), which no MAVLink message reveals. Telemetry optionally through
  sim/sensors.py's noise models (`noise=True`).
- PARAM_REQUEST_READ / _LIST for a few read-only parameters (4.7 names: MAV_SYSID,
  MAV_GCS_SYSID, MAV_GCS_SYSID_HI, FRAME_CONFIG, JS_GAIN_DEFAULT, JS_THR_GAIN, FS_PILOT_INPUT,
  FS_PILOT_TIMEOUT, RC_OVERRIDE_TIME); no PARAM_SET.
- Not modelled: the attitude/depth controllers of STABILIZE, ALT_HOLD, POSHOLD (every mode mixes
  the channels as MANUAL does; the daemon only flies MANUAL), the ALT_HOLD->MANUAL throttle
  filter, the GCS heartbeat failsafe, setting parameters, the EKF's 40 s wait
  before LOCAL_POSITION_NED, the sensors of RAW_SENS / EXTRA3.
- For comparisons with the offline runner (not ArduSub behaviour): `hold_until_thrust` carries
  the vehicle with the moving object at its starting relative pose until the motors first turn;
  `freeze_until_thrust` holds vehicle and object still (the object's clock at 0) until the
  motors first turn: at engage, the offline runner's initial conditions exactly.
- The true state goes to `truth_sink(record)` at 100 Hz (dry runs; relsvc.logs TRUTH_SCHEMA),
  and each wake-up of its loop later than STALL_REPORT_S to `stall_sink(record)` (SIM_STALL_SCHEMA):
  a witness on another CPU, so that the analysis can tell a daemon's missed deadline from a
  pause of the whole machine.
- The drifting object (sim/ocean.py) is measured at 15 Hz (sim/sensors.py PoseSensor with
  noise, the truth otherwise) and handed to `pose_sink(t_ns, frame, p, q)` at its delivery
  time; sim never imports relsvc.io, so the caller (relsvc.cli) passes a zenoh publisher in.

Entry point: main(argv, pose_sink=None, truth_sink=None, stall_sink=None) -> exit code; SIGINT/SIGTERM stop it
cleanly. CPU: about 4 % of a core idle and 10-12 % serving one client at 100 Hz telemetry.
"""
from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

os.environ.setdefault("MAVLINK20", "1")   # reference sec. 9, for any mavutil import after this one
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from relsvc.core.so3 import R_to_euler, R_to_quat, euler_to_R, quat_to_R  # noqa: E402
from relsvc import mavlink_signing as signing  # noqa: E402
from relsvc.osthread import ThreadSchedStat  # noqa: E402

from . import thrusters as thr  # noqa: E402
from .pilot import Pilot, PilotParams, accept_manual_control, accept_rc_override  # noqa: E402
from .ocean import DriftingObject  # noqa: E402
from .plant import PlantSpec, resolve_plant  # noqa: E402
from .vehicle import Plant  # noqa: E402

MAV_TYPE_SUBMARINE = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
SUB_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
             "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21}
_GUIDED_FLAG_MODES = {3, 4, 7, 16}          # base_mode gets MAV_MODE_FLAG_GUIDED_ENABLED (sec. 5)

# MAV_DATA_STREAM ids and what each carries here (sec. 5 table, the modelled subset)
STREAM_EXT_STAT, STREAM_RC_CHAN, STREAM_POSITION = 2, 3, 6
STREAM_EXTRA1, STREAM_EXTRA2, STREAM_EXTRA3 = 10, 11, 12
M = mavlink2
STREAM_OF = {M.MAVLINK_MSG_ID_SYS_STATUS: STREAM_EXT_STAT,
             M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: STREAM_EXT_STAT,
             M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: STREAM_RC_CHAN,
             M.MAVLINK_MSG_ID_RC_CHANNELS: STREAM_RC_CHAN,
             M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: STREAM_POSITION,
             M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: STREAM_POSITION,
             M.MAVLINK_MSG_ID_ATTITUDE: STREAM_EXTRA1,
             M.MAVLINK_MSG_ID_AHRS2: STREAM_EXTRA1,
             M.MAVLINK_MSG_ID_VFR_HUD: STREAM_EXTRA2,
             M.MAVLINK_MSG_ID_SYSTEM_TIME: STREAM_EXTRA3}
DEFAULT_STREAM_HZ = {STREAM_EXT_STAT: 2.0, STREAM_RC_CHAN: 2.0, STREAM_POSITION: 3.0,
                     STREAM_EXTRA1: 10.0, STREAM_EXTRA2: 10.0, STREAM_EXTRA3: 3.0}
# messages the vehicle can schedule by interval (NAMED_VALUE_FLOAT is not one of them, sec. 8)
SCHEDULABLE = (set(STREAM_OF) - {M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT}) | {M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
SCHEDULED = sorted(SCHEDULABLE | {M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT})     # in a fixed order
NAMED_VALUES = ("CamTilt", "CamPan", "TetherTrn", "Lights1", "Lights2", "PilotGain", "InputHold",
                "RollPitch", "RFTarget")
PRE_RELEASE_SEED = 1 << 32  # the sensors' seed offset before a freeze_until_thrust release
MIN_INTERVAL_US = 4000      # fastest accepted on the 400 Hz loop (sec. 8)
MAX_INTERVAL_US = 60_000_000
HOME = (-27.563, -48.459, 0.0)   # BlueOS SITL's --home (sec. 4)
EARTH_R = 6378137.0
_FRESH = {M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED}
TRUTH_HZ = 100.0                # the true state for dry runs, at the daemon's rate
STALL_REPORT_S = 2e-3           # a loop wake-up this late is reported to stall_sink (its normal: < 0.5 ms)
CATCH_UP_MAX_S = 1.0            # a stall up to this long is integrated through (run()); longer: resynchronised


@dataclass(frozen=True)
class SimConfig:
    listen: tuple = ("tcp:127.0.0.1:5760",)
    sysid: int = 1                  # SYSID_THISMAV / MAV_SYSID
    compid: int = 1
    gcs_sysid: int = 255            # SYSID_MYGCS / MAV_GCS_SYSID
    gcs_sysid_hi: int = 0           # MAV_GCS_SYSID_HI (4.7): > gcs_sysid makes the GCS ids a range
    js_thr_gain: float = 1.0        # JS_THR_GAIN
    fs_pilot_input: int = 2         # FS_PILOT_INPUT: 0 off, 1 warn, 2 disarm
    fs_pilot_timeout_s: float = 3.0  # FS_PILOT_TIMEOUT
    rc_override_time_s: float = 3.0  # RC_OVERRIDE_TIME
    loop_hz: float = 400.0
    heartbeat_hz: float = 1.0       # ArduSub: 1 Hz (a faster one only shortens tests)
    noise: bool = False             # telemetry and object pose through sim/sensors.py
    # Until the motors first turn (armed and a servo off 1500: the controller's first command)
    # carry the vehicle rigidly with the object at the relative pose it starts in, so the
    # mission starts from the offline runner's relative initial condition (sim/runner.py) while
    # the object moves all along (the daemon's estimator sees a moving object from the start,
    # not one that jumps into motion). Not ArduSub behaviour; for comparisons.
    hold_until_thrust: bool = False
    # Hold the vehicle at its start and the object's clock at 0 until the first arming (the
    # vehicle then drifts until the controller engages). Not ArduSub behaviour.
    freeze_until_thrust: bool = False
    seed: int = 1
    pose_hz: float = 15.0
    pose_frame: str = "body"
    vehicle_p0_m: tuple = (5.0, 0.0, 1.0)        # the paper's start (sim/runner.py Scenario)
    vehicle_euler0_rad: tuple = (0.0, 0.0, math.pi / 2)
    obj: DriftingObject = field(default_factory=DriftingObject)
    # the vehicle in the water (sim/plant.py): frame (SITL --model), body, thrusters, authority, current
    plant: PlantSpec = field(default_factory=PlantSpec)
    # MAVLink 2 signing set up with this 32-byte key (relsvc/mavlink_signing.py): as ArduPilot does
    # then, every message it sends is signed and every one it receives without a valid
    # signature is ignored (RADIO_STATUS excepted), counted in stats["bad_signature"]. None: off
    signing_key: bytes | None = None

    @property
    def frame(self) -> str:
        return self.plant.frame

    def __post_init__(self):
        for k in ("sysid", "gcs_sysid"):
            if not 1 <= getattr(self, k) <= 255:
                raise ValueError(f"{k}: expected 1..255, got {getattr(self, k)!r}")
        if not 0.2 <= self.heartbeat_hz <= 50.0:
            raise ValueError(f"heartbeat_hz: expected 0.2..50, got {self.heartbeat_hz!r}")
        if not 50.0 <= self.loop_hz <= 2000.0:
            raise ValueError(f"loop_hz: expected 50..2000, got {self.loop_hz!r}")
        if self.pose_frame not in ("body", "world"):
            raise ValueError(f"pose_frame {self.pose_frame!r}: expected 'body' or 'world'")
        if not 0.1 <= self.fs_pilot_timeout_s <= 3.0:
            raise ValueError(f"fs_pilot_timeout_s: FS_PILOT_TIMEOUT range is 0.1..3.0, got {self.fs_pilot_timeout_s!r}")
        if isinstance(self.listen, str):
            object.__setattr__(self, "listen", (self.listen,))
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"signing_key: expected 32 bytes, got {len(self.signing_key)}")


# -- clients (one per TCP connection or UDP peer) -------------------------------------------------

class _Client:
    TAIL_MAX = 1 << 16

    def __init__(self, sim: "SimArduSub", sock: socket.socket, addr, stream: bool, name: str):
        self.sim, self.sock, self.addr, self.stream, self.name = sim, sock, addr, stream, name
        self.enc = mavlink2.MAVLink(None, srcSystem=sim.cfg.sysid, srcComponent=sim.cfg.compid)
        if sim.cfg.signing_key is not None:
            signing.sign(self.enc, sim.cfg.signing_key, outgoing=True)
        self.new_decoder()
        self.tail = b""
        self.out: list = []
        self.stream_hz = dict(DEFAULT_STREAM_HZ)
        self.interval_s: dict = {}      # msg id -> seconds (> 0) or -1 (stopped); absent: stream
        self.bucket_due: dict = {}      # interval [ms] -> when its bucket is due (see _telemetry)
        self.dropped = 0
        self.closed = False

    def new_decoder(self) -> None:
        self.dec = mavlink2.MAVLink(None)
        self.dec.robust_parsing = True
        if self.sim.cfg.signing_key is not None:
            signing.sign(self.dec, self.sim.cfg.signing_key, outgoing=False, allow=self.sim._unsigned)

    def period_of(self, msg_id: int) -> float | None:
        iv = self.interval_s.get(msg_id)
        if iv is not None:
            return None if iv < 0 else iv
        st = STREAM_OF.get(msg_id)
        hz = self.stream_hz.get(st, 0.0) if st is not None else 0.0
        return 1.0 / hz if hz > 0 else None

    def send(self, msg) -> None:
        """Queue a message; flush() writes the loop's messages in one system call per client
        (5x fewer syscalls at 100 Hz telemetry, and one wake-up of the reader instead of five)."""
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        if self.stream:
            self.out.append(buf)
        else:
            self.send_bytes(buf)        # UDP: one datagram per message, as ArduPilot does

    def flush(self) -> None:
        if self.out:
            buf = b"".join(self.out)
            self.out.clear()
            self.send_bytes(buf)

    def send_bytes(self, buf: bytes) -> None:
        """Never blocks: a full socket drops the message (as ArduPilot skips a message when the
        UART has no room), a partly written one keeps its tail so the stream stays framed."""
        if self.closed:
            return
        try:
            if self.stream:
                if self.tail:
                    n = self.sock.send(self.tail)
                    self.tail = self.tail[n:]
                    if self.tail:
                        self.dropped += 1
                        return
                n = self.sock.send(buf)
                if n < len(buf):
                    self.tail = buf[n:]
            else:
                self.sock.sendto(buf, self.addr)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
        except OSError:
            if self.stream:
                self.sim._drop_client(self)
            else:
                self.dropped += 1


# -- the vehicle ----------------------------------------------------------------------------------

class SimArduSub:
    """The simulated vehicle. `start()` runs it on a thread (tests), `run()` in the caller's
    thread (main). `ports` are the bound ports (listen on port 0 to get a free one)."""

    def __init__(self, cfg: SimConfig = SimConfig(), pose_sink=None, truth_sink=None, clock=time.monotonic,
                 stall_sink=None):
        self.cfg = cfg
        self.clock = clock
        self.pose_sink = pose_sink
        self.truth_sink = truth_sink
        self.stall_sink = stall_sink
        self._sched: ThreadSchedStat | None = None  # run(): the loop thread's scheduling figures
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._servers: list = []        # (kind, socket) listening
        self._udp_socks: dict = {}      # fileno -> (socket, fixed_addr or None)
        self.clients: list[_Client] = []
        self.ports: list[int] = []
        self.custom_mode = SUB_MODES["MANUAL"]
        self.statustexts: list = []     # (t, severity, text): everything it said
        self.stats = {"overruns": 0, "steps": 0, "rx_msgs": 0, "rx_bad": 0, "pilot_accepted": 0,
                      "pilot_ignored": 0, "max_step_us": 0.0, "bad_signature": 0}
        self._build_vehicle()
        self._open()

    # -- construction -----------------------------------------------------------------------------
    def _build_vehicle(self):
        c = self.cfg
        spec = c.plant.chain_spec()
        self.motors = thr.Motors6DOF(frame=spec.frame)
        pos, dirs = thr.thruster_layout(spec.frame)     # MOT_n_DIRECTION all +1 (ArduSub's default)
        self.bank = thr.ThrusterBank(spec.thruster(), pos, dirs, lag_s=spec.lag_s)
        self._authority = c.plant.authority
        self.plant = Plant(c.plant.vehicle_params(), current_W=c.plant.current_W_mps,
                           dt_max=1.0 / c.loop_hz + 1e-9)
        self.plant.set_state(c.vehicle_p0_m, euler_to_R(*c.vehicle_euler0_rad), np.zeros(6))
        self.servo_pwm = self.motors.neutral_pwm()
        # ArduSub's pilot-input rules, RC channels and failsafe (sim/pilot.py); no RC receiver,
        # as on a tethered ROV (sec. 8, SIM_RC_FAIL=1)
        self.pilot = Pilot(PilotParams(sysid_thismav=c.sysid, gcs_sysid=c.gcs_sysid,
                                       js_gain_default=c.plant.js_gain_default, js_thr_gain=c.js_thr_gain,
                                       fs_pilot_input=c.fs_pilot_input, fs_pilot_timeout_s=c.fs_pilot_timeout_s,
                                       gcs_sysid_hi=c.gcs_sysid_hi, rc_override_time_s=c.rc_override_time_s,
                                       rc_receiver=False))
        # the same chain object the offline runner steps (sim/thrusters.py), fed by the wire
        # instead of its queue: 50 Hz read, remix on change, T200s with lag, body wrench
        self.chain = thr.ActuatorChain(self.pilot, self.motors, self.bank, 0.0, sysid=c.gcs_sysid)
        self._t_last = 0.0              # end of the last loop = when the vehicle takes new input
        self.telemetry = self.pose_sensor = None
        self._sensing_t0 = 0.0          # sim time the sensor models' own clock starts at
        # with freeze_until_thrust the mission's sensing starts at the release (_restart_sensing);
        # until then a stream of its own, so that what start-up took does not shift the mission's
        self._make_sensors(c.seed + PRE_RELEASE_SEED if c.freeze_until_thrust else c.seed)
        self._meas = None               # (q, w_B, p, v_W, rpy): the newest measurement
        # an error of the autopilot's own estimate (an EKF reset or glitch, for tests): added to
        # the position and the heading that telemetry reports, never to the vehicle or its poses
        self.estimate_error_m = (0.0, 0.0, 0.0)
        self.estimate_error_yaw_rad = 0.0
        self._meas_step = -1            # the loop it was drawn in
        self._pose_queue: list = []     # (t_deliver, t_meas, frame, p, q)
        self._next_pose = 0.0
        self._next_truth = 0.0
        self._step_wall: float | None = None    # wall time of the steps being computed (run())
        self._t_release = None          # sim time of the release (hold_until_thrust, freeze_until_thrust)
        om0 = c.obj.motion(0.0)
        self._rel0 = (om0.R_WC.T @ (self.plant.p_WB - om0.p_WC), om0.R_WC.T @ self.plant.R_WB)
        if c.hold_until_thrust:
            self._carry(0.0)

    def _make_sensors(self, seed: int) -> None:
        c = self.cfg
        if not c.noise:
            return
        from . import sensors
        # every call yields a sample: the wire decides the rates, the model only adds noise
        self.telemetry = sensors.VehicleTelemetry(sensors.TelemetryConfig(rate_hz=1e6, latency_s=0.0), seed=seed)
        self.pose_sensor = sensors.PoseSensor(sensors.PoseSensorConfig(frame=c.pose_frame, rate_hz=c.pose_hz),
                                              seed=seed)   # as the offline Sensors seeds it

    def _restart_sensing(self, t0: float) -> None:
        """The sensor models afresh from the seed, their clock at 0 at sim time t0 (the release):
        the noise, the drops and the loss bursts then fall at the same mission times in every
        dry run, as in the offline runner, whose sensing starts with its mission. Before, each
        dry run met its own realization: start-up took a different number of draws. Measured
        since: the realized rate-gyro bias over the first 10 s agrees across dry runs (roll
        -0.04 / 0.07 / 0.02, pitch 0.40 / 0.34 / 0.36 deg/s)."""
        self._make_sensors(self.cfg.seed)
        self._sensing_t0 = t0
        self._next_pose = t0            # pose samples at t0 + k / pose_hz

    def _open(self):
        for spec in self.cfg.listen:
            kind, _, rest = spec.partition(":")
            host, _, port = rest.rpartition(":")
            if kind not in ("tcp", "udp", "udpout") or not host or not port.isdigit():
                raise ValueError(f"listen {spec!r}: expected tcp:HOST:PORT, udp:HOST:PORT or udpout:HOST:PORT")
            port = int(port)
            if kind == "tcp":
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((host, port))
                s.listen(4)
                s.setblocking(False)
                self._servers.append(s)
                self.ports.append(s.getsockname()[1])
            elif kind == "udp":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind((host, port))
                s.setblocking(False)
                self._udp_socks[s.fileno()] = (s, None)
                self.ports.append(s.getsockname()[1])
            else:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("0.0.0.0", 0))
                s.setblocking(False)
                self._udp_socks[s.fileno()] = (s, (host, port))
                self.clients.append(_Client(self, s, (host, port), False, spec))
                self.ports.append(s.getsockname()[1])

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> "SimArduSub":
        self._thread = threading.Thread(target=self.run, name="sim-ardusub", daemon=True)
        self._thread.start()
        return self

    def stop_soon(self) -> None:
        """Ask the loop to end (safe from a signal handler)."""
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def stop(self, timeout: float = 3.0) -> None:
        self.stop_soon()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def close(self) -> None:
        self.stop()
        for cl in list(self.clients):
            if cl.stream:
                cl.sock.close()
        self.clients.clear()
        for s in self._servers:
            s.close()
        for s, _ in self._udp_socks.values():
            s.close()
        self._servers, self._udp_socks = [], {}
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        if self._sched is not None:
            self._sched.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # -- time --------------------------------------------------------------------------------------
    def boot_ms(self, now: float | None = None) -> int:
        return int(((self.clock() if now is None else now) - self.t_boot) * 1000.0) & 0xFFFFFFFF

    # -- the loop ----------------------------------------------------------------------------------
    def run(self, duration: float | None = None) -> None:
        c = self.cfg
        period = 1.0 / c.loop_hz
        self.t_boot = t0 = self.clock()
        self._sched = ThreadSchedStat()      # of the thread that runs the loop
        self._wall_minus_mono = time.time() - t0
        self._next_hb = t0
        k = 0
        end = None if duration is None else t0 + duration
        while not self._stop.is_set():
            deadline = t0 + (k + 1) * period
            sched0 = self._sched.sample()
            self._service_io(deadline)
            now = self.clock()
            if end is not None and now >= end:
                break
            if now - deadline > STALL_REPORT_S and self.stall_sink is not None:
                self._report_stall(deadline, now, sched0)
            # catch up on missed deadlines with extra plant steps (the last commands held, as
            # ArduSub holds them): a vehicle keeps moving while this machine stalls. Skipping the
            # time froze the plant while the clock, the object and the daemon's estimator went on:
            # after a 210 ms stall the estimate ran 116 mm ahead of the vehicle and the relative
            # error kicked the surge command to 47 N. Only a longer stop (a debugger, SIGSTOP of
            # seconds) is an overrun: resynchronised, counted. 400 steps cost ~11 ms here.
            k_now = int((now - t0) / period)
            n = k_now - k
            if n > int(CATCH_UP_MAX_S / period):
                self.stats["overruns"] += 1
                k = k_now - 1
                n = 1
            ts = time.perf_counter()
            self._step_wall = now       # when these steps are computed (the truth's lag_us)
            for _ in range(max(n, 1)):
                k += 1
                self._step(k * period, period, t0 + k * period)
            dt_us = (time.perf_counter() - ts) * 1e6
            if dt_us > self.stats["max_step_us"]:
                self.stats["max_step_us"] = dt_us
            self._telemetry(self.clock())
            self._flush()

    def _service_io(self, deadline: float) -> None:
        while True:
            rem = deadline - self.clock()
            if rem <= 0:
                return
            fds = [self._wake_r] + self._servers + [s for s, _ in self._udp_socks.values()] + \
                [cl.sock for cl in self.clients if cl.stream]
            try:
                r, _, _ = select.select(fds, [], [], rem)
            except (OSError, ValueError):
                r = []
                self._prune()
            if not r:
                return
            now = self.clock()
            try:
                self._on_readable(r, now)
            finally:
                self._flush()
            if self._stop.is_set():
                return

    def _flush(self):
        for cl in list(self.clients):
            cl.flush()

    def _on_readable(self, r, now: float):
        for s in r:
            if s is self._wake_r:
                try:
                    os.read(self._wake_r, 64)
                except OSError:
                    pass
            elif s in self._servers:
                self._accept(s)
            elif isinstance(s, socket.socket) and s.fileno() in self._udp_socks and s.type == socket.SOCK_DGRAM:
                self._read_udp(s, now)
            else:
                cl = next((c for c in self.clients if c.sock is s), None)
                if cl is not None:
                    self._read_tcp(cl, now)

    def _prune(self):
        for cl in list(self.clients):
            if cl.stream and cl.sock.fileno() < 0:
                self._drop_client(cl)

    def _accept(self, srv):
        try:
            s, addr = srv.accept()
        except OSError:
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.clients.append(_Client(self, s, addr, True, f"tcp:{addr[0]}:{addr[1]}"))

    def _drop_client(self, cl: _Client):
        cl.closed = True
        try:
            cl.sock.close()
        except OSError:
            pass
        if cl in self.clients:
            self.clients.remove(cl)

    def _read_tcp(self, cl: _Client, now: float):
        try:
            data = cl.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop_client(cl)
            return
        self._parse(cl, data, now)

    def _read_udp(self, s, now: float):
        _, fixed = self._udp_socks[s.fileno()]
        for _ in range(64):
            try:
                data, addr = s.recvfrom(65535)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return
            except OSError:
                return
            cl = next((c for c in self.clients if not c.stream and c.sock is s and
                       (fixed is not None or c.addr == addr)), None)
            if cl is None:
                cl = _Client(self, s, addr, False, f"udp:{addr[0]}:{addr[1]}")
                self.clients.append(cl)
            self._parse(cl, data, now)
            if cl.dec.buf_len():            # one datagram = whole frames: drop a cut one
                self.stats["rx_bad"] += 1
                cl.new_decoder()

    def _parse(self, cl: _Client, data: bytes, now: float):
        try:
            msgs = cl.dec.parse_buffer(data) or []
        except Exception:
            self.stats["rx_bad"] += 1
            cl.new_decoder()
            return
        for m in msgs:
            if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                self.stats["rx_bad"] += 1
                continue
            self.stats["rx_msgs"] += 1
            try:
                self._handle(cl, m, now)
            except Exception as e:     # a bad message never stops the vehicle
                self.stats["rx_bad"] += 1
                self._text(6, f"sim: error handling {m.get_type()}: {e}"[:50])

    # -- messages in -------------------------------------------------------------------------------
    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.cfg.sysid):
            return False
        return target_component is None or target_component in (0, self.cfg.compid)

    @property
    def armed(self) -> bool:
        return self.pilot.armed

    def _handle(self, cl: _Client, m, now: float):
        typ = m.get_type()
        # Pilot input is handed to the chain's queue, stamped with the loop boundary at which
        # the vehicle takes it (ArduSub reads MAVLink in its 400 Hz loop): the chain delivers it
        # at the start of the next loop, before that loop's 50 Hz read, exactly as the offline
        # runner does. (Handing it to the pilot mid-loop would let a read run inside the
        # delivery, whose channel change the chain would then never remix.) The sender rules
        # are sim/pilot.py's; the chain re-checks them with the GCS id it is given.
        if typ == "MANUAL_CONTROL":
            ok = accept_manual_control(self.pilot.params, m.get_srcSystem(), m.target)
            if ok:
                buttons = int(m.buttons) | (int(getattr(m, "buttons2", 0)) << 16)
                self.chain.send_manual_control(self._t_last, m.x, m.y, m.z, m.r, m.s, m.t, buttons)
            self._pilot_input(ok)
        elif typ == "RC_CHANNELS_OVERRIDE":
            ok = accept_rc_override(self.pilot.params, m.get_srcSystem(), m.target_system)
            if ok:
                self.chain.send_rc_override(self._t_last, [getattr(m, f"chan{i}_raw") for i in range(1, 19)])
            self._pilot_input(ok)
        elif typ == "COMMAND_LONG":
            if self._for_us(m.target_system, m.target_component):
                self._command(cl, m, now)
        elif typ == "SET_MODE":
            if self._for_us(m.target_system):
                res = self._set_mode(m.custom_mode) if m.base_mode & 1 else M.MAV_RESULT_UNSUPPORTED
                cl.send(M.MAVLink_command_ack_message(M.MAVLINK_MSG_ID_SET_MODE, res, 0, 0,
                                                      m.get_srcSystem(), m.get_srcComponent()))
        elif typ == "PARAM_REQUEST_READ":
            if self._for_us(m.target_system, m.target_component):
                self._param_read(cl, m.param_id, m.param_index)
        elif typ == "PARAM_REQUEST_LIST":
            if self._for_us(m.target_system, m.target_component):
                for i in range(len(self._params())):
                    self._param_read(cl, "", i)
        elif typ == "REQUEST_DATA_STREAM":
            if self._for_us(m.target_system, m.target_component):
                self._request_stream(cl, m.req_stream_id, m.req_message_rate if m.start_stop else 0)

    def _params(self) -> list:
        """The few parameters a GCS or the daemon checks, under ArduSub 4.7's names (sec. 1:
        SYSID_THISMAV -> MAV_SYSID, SYSID_MYGCS -> MAV_GCS_SYSID), read-only: no PARAM_SET
        (JS_GAIN_DEFAULT would only apply after a reboot anyway, sec. 8)."""
        c = self.cfg
        i16, i8, f32 = M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_REAL32
        return [("MAV_SYSID", c.sysid, i16), ("MAV_GCS_SYSID", c.gcs_sysid, i16),
                ("MAV_GCS_SYSID_HI", c.gcs_sysid_hi, i16),
                ("FRAME_CONFIG", 2 if c.frame == "vectored_6dof" else 1, i8),
                ("JS_GAIN_DEFAULT", c.plant.js_gain_default, f32), ("JS_THR_GAIN", c.js_thr_gain, f32),
                ("FS_PILOT_INPUT", c.fs_pilot_input, i8), ("FS_PILOT_TIMEOUT", c.fs_pilot_timeout_s, f32),
                ("RC_OVERRIDE_TIME", c.rc_override_time_s, f32)]

    def _param_read(self, cl: _Client, name, index: int):
        table = self._params()
        name = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
        name = name.rstrip("\x00")
        for i, (n, v, typ) in enumerate(table):
            if (name and n == name) or (not name and i == index):
                # ArduPilot puts the value itself in the float (not its bytes)
                cl.send(M.MAVLink_param_value_message(n.encode(), float(v), typ, len(table), i))
                return
        # an unknown name gets no answer, as ArduPilot does

    def _unsigned(self, msg_id: int) -> bool:
        """ArduPilot with a signing key (GCS_Signing.cpp, accept_unsigned_callback): of the
        messages without a valid signature only RADIO_STATUS passes."""
        ok = msg_id == mavlink2.MAVLINK_MSG_ID_RADIO_STATUS
        if not ok:
            self.stats["bad_signature"] += 1
        return ok

    def _pilot_input(self, accepted: bool):
        self.stats["pilot_accepted" if accepted else "pilot_ignored"] += 1

    def _command(self, cl: _Client, m, now: float):
        cmd = m.command
        res = M.MAV_RESULT_UNSUPPORTED
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1.0:
                res = self._arm(now)
            elif m.param1 == 0.0:
                res = self._disarm(now)
            else:
                res = M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            res = self._set_mode(int(m.param2)) if int(m.param1) & 1 else M.MAV_RESULT_UNSUPPORTED
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(cl, int(m.param1), m.param2)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(m.param1)
            if mid in SCHEDULABLE or mid in (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT):
                res = M.MAV_RESULT_ACCEPTED
        cl.send(M.MAVLink_command_ack_message(cmd, res, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        if cmd == M.MAV_CMD_REQUEST_MESSAGE and res == M.MAV_RESULT_ACCEPTED:
            self._send_msg(cl, int(m.param1), now)

    def _arm(self, now: float) -> int:
        if not self.armed:          # ArduSub arms in every mode (sec. 5)
            self.pilot.arm(self._t_last)
            self._flush_events()
        return M.MAV_RESULT_ACCEPTED

    def _disarm(self, now: float) -> int:
        self.pilot.disarm(self._t_last)
        self._flush_events()
        return M.MAV_RESULT_ACCEPTED

    def _flush_events(self):
        """The pilot model's STATUSTEXTs ("Arming motors", "Lost manual control", ...)."""
        ev = self.pilot.events
        while ev:
            _, sev, text = ev.pop(0)
            self._text(sev, text)

    def _set_mode(self, mode: int) -> int:
        if mode not in SUB_MODES.values():
            return M.MAV_RESULT_FAILED
        self.custom_mode = mode
        return M.MAV_RESULT_ACCEPTED

    def _set_interval(self, cl: _Client, mid: int, interval_us: float) -> int:
        if mid not in SCHEDULABLE:
            return M.MAV_RESULT_DENIED          # NAMED_VALUE_FLOAT and unknown ids (sec. 8)
        if interval_us == 0:
            cl.interval_s.pop(mid, None)         # back to the stream's rate
        elif interval_us < 0:
            cl.interval_s[mid] = -1.0
        else:
            if interval_us < MIN_INTERVAL_US:
                self._text(4, f"Interval {int(interval_us)} us too fast for msg {mid}", only=cl)
                return M.MAV_RESULT_DENIED
            cl.interval_s[mid] = min(interval_us, MAX_INTERVAL_US) * 1e-6
        return M.MAV_RESULT_ACCEPTED

    def _request_stream(self, cl: _Client, stream_id: int, rate_hz: int):
        ids = list(DEFAULT_STREAM_HZ) if stream_id == 0 else [stream_id]
        for sid in ids:
            if sid in cl.stream_hz or sid in DEFAULT_STREAM_HZ:
                cl.stream_hz[sid] = float(max(0, min(rate_hz, 50)))
                # ArduPilot resets its messages' intervals to the stream's
                for mid, st in STREAM_OF.items():
                    if st == sid:
                        cl.interval_s.pop(mid, None)

    def _text(self, severity: int, text: str, only: _Client | None = None):
        t = self.clock()
        self.statustexts.append((t, severity, text))
        msg = M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)
        for cl in ([only] if only is not None else list(self.clients)):
            cl.send(msg)

    # -- physics -----------------------------------------------------------------------------------
    def _step(self, t: float, h: float, now: float):
        """One ArduSub loop at sim time t (seconds since boot): 50 Hz channel read and failsafe
        check, mixing, thrusters, plant; the object's pose measurement."""
        tau = self.chain.advance(t - h, h)       # the loop that ends at t
        if self.pilot.events:
            self._flush_events()
        self.servo_pwm = self.chain.pwm
        self._t_last = t
        if self._holding():
            if self.pilot.armed and any(p != 1500 for p in self.servo_pwm):
                self._t_release = t - h         # this loop's thrust is the first that acts
                if self.cfg.freeze_until_thrust:
                    self._restart_sensing(self._t_release)
            else:
                self.stats["held_steps"] = self.stats.get("held_steps", 0) + 1
        if not self._holding():
            self.plant.advance([a * x for a, x in zip(self._authority, tau)], h)
        elif self.cfg.hold_until_thrust:
            self._carry(t)
        self.stats["steps"] += 1
        self._object(t, now)
        if self.truth_sink is not None and t >= self._next_truth - 1e-9:
            self._next_truth = max(self._next_truth + 1.0 / TRUTH_HZ, t)
            self._truth(t)

    def _truth(self, t: float):
        """The true state at sim time t for the dry run's error measurement (relsvc.analysis
        TRUTH_SCHEMA): t_ns on the monotonic clock, which every process on the machine shares."""
        pl = self.plant
        om = self.cfg.obj.motion(self._obj_time(t))
        rec = {"t_ns": int(round((self.t_boot + t) * 1e9)), "p_WB": [float(v) for v in pl.x[0:3]],
               "q_WB": [float(v) for v in pl.x[3:7]], "nu": [float(v) for v in pl.x[7:13]],
               "p_WC": [float(v) for v in om.p_WC], "q_WC": [float(v) for v in R_to_quat(om.R_WC)]}
        if self._step_wall is not None:
            rec["lag_us"] = (self._step_wall - (self.t_boot + t)) * 1e6
        self._emit(self.truth_sink, "truth", rec)

    def _report_stall(self, deadline: float, now: float, sched0) -> None:
        """The loop woke at `now`, due at `deadline` (monotonic clock, shared with the daemon),
        with what the kernel says this thread did since just before its wait began: ran on a
        CPU, or waited runnable for one (preempted by another task of this machine). A stall
        with neither is this machine's timer firing late: its host did not run it."""
        rec = {"t_ns": int(deadline * 1e9), "late_us": (now - deadline) * 1e6, "ran_us": None, "waited_us": None}
        sched1 = self._sched.sample()
        if sched0 is not None and sched1 is not None:
            rec["ran_us"], rec["waited_us"] = (sched1[0] - sched0[0]) * 1e-3, (sched1[1] - sched0[1]) * 1e-3
        self._emit(self.stall_sink, "stall", rec)

    def _emit(self, sink, what: str, rec: dict) -> None:
        """A record to a caller's sink: a failing sink is counted and said once, never fatal."""
        try:
            sink(rec)
        except Exception as e:
            key = f"{what}_sink_errors"
            self.stats[key] = self.stats.get(key, 0) + 1
            if self.stats[key] == 1:
                print(f"sim: {what} publisher failed: {e!r}", file=sys.stderr)

    def failsafe(self) -> bool:
        return bool(self.pilot.failsafe_pilot_input) and self.cfg.fs_pilot_input != 0

    # -- what the sensors see ----------------------------------------------------------------------
    def _measure(self, now: float, fresh: bool):
        """Vehicle state as telemetry reports it at `now`: one draw per loop for the messages
        the daemon uses (`fresh`); AHRS2, VFR_HUD, GLOBAL_POSITION_INT reuse the newest draw
        (they are for a GCS display; this halves the noise model's cost)."""
        if self._meas is not None and (self._meas_step == self.stats["steps"] or not fresh):
            return self._meas
        self._meas_step = self.stats["steps"]
        pl = self.plant
        R = pl.R_WB
        nu = pl.nu
        p, v_W, w_B = pl.p_WB, R @ nu[:3], nu[3:]
        if self.telemetry is not None:
            att, pos = self.telemetry.observe(now - self.t_boot - self._sensing_t0, p, R, v_W, w_B)
            q, w_B, p, v_W = att.q_WB, att.w_B, pos.p_W, pos.v_W
            R = quat_to_R(q)
        else:
            q = R_to_quat(R)
        if self.estimate_error_yaw_rad:         # the estimate's world frame turned about down
            Rz = euler_to_R(0.0, 0.0, self.estimate_error_yaw_rad)
            R, v_W = Rz @ R, Rz @ v_W
            q = R_to_quat(R)
        p = np.asarray(p, float) + self.estimate_error_m
        # plain floats: the encoders below run ~500 times a second
        self._meas = (tuple(float(x) for x in q), tuple(float(x) for x in w_B), tuple(float(x) for x in p),
                      tuple(float(x) for x in v_W), tuple(float(x) for x in R_to_euler(R)))
        return self._meas

    def _carry(self, t: float):
        """The vehicle at its initial pose relative to the object, moving rigidly with it."""
        om = self.cfg.obj.motion(t)
        P0, R_CB0 = self._rel0
        r = om.R_WC @ P0
        R_WB = om.R_WC @ R_CB0
        v_W = om.v_WC + np.cross(om.w_WC, r)
        self.plant.set_state(om.p_WC + r, R_WB, np.concatenate((R_WB.T @ v_W, R_WB.T @ om.w_WC)))

    def _holding(self) -> bool:
        return (self.cfg.hold_until_thrust or self.cfg.freeze_until_thrust) and self._t_release is None

    def _obj_time(self, t: float) -> float:
        """The object's clock: sim time, or with freeze_until_thrust the time since the release."""
        if not self.cfg.freeze_until_thrust:
            return t
        return 0.0 if self._t_release is None else t - self._t_release

    def _object(self, t: float, now: float):
        if self.pose_sink is None:
            return
        if t >= self._next_pose - 1e-9:        # float sums of 1/pose_hz: a due step keeps its sample
            self._next_pose = max(self._next_pose + 1.0 / self.cfg.pose_hz, t)
            om = self.cfg.obj.motion(self._obj_time(t))
            pl = self.plant
            if self.pose_sensor is not None:
                t0 = self._sensing_t0
                for s in self.pose_sensor.observe(t - t0, pl.p_WB, pl.R_WB, om.p_WC, om.R_WC):
                    self._pose_queue.append((s.t_rx + t0, s.t + t0, s.frame, s.p, s.q))
            else:
                R = pl.R_WB
                if self.cfg.pose_frame == "body":
                    p, Rc = R.T @ (om.p_WC - pl.p_WB), R.T @ om.R_WC
                else:
                    p, Rc = om.p_WC, om.R_WC
                self._pose_queue.append((t, t, self.cfg.pose_frame, p, R_to_quat(Rc)))
        while self._pose_queue and self._pose_queue[0][0] <= t + 1e-9:
            _, t_meas, frame, p, q = self._pose_queue.pop(0)
            t_ns = int((self.t_boot + t_meas + self._wall_minus_mono) * 1e9)
            try:
                self.pose_sink(t_ns, frame, [float(v) for v in p], [float(v) for v in q])
            except Exception as e:      # a failing publisher must not stop the vehicle
                self.stats["pose_sink_errors"] = self.stats.get("pose_sink_errors", 0) + 1
                if self.stats["pose_sink_errors"] == 1:
                    print(f"sim: pose publisher failed: {e!r}", file=sys.stderr)

    # -- messages out ------------------------------------------------------------------------------
    def _telemetry(self, now: float):
        if now >= self._next_hb:
            hp = 1.0 / self.cfg.heartbeat_hz
            self._next_hb += hp
            if now - self._next_hb > hp:
                self._next_hb = now + hp
            for cl in list(self.clients):
                self._send_msg(cl, M.MAVLINK_MSG_ID_HEARTBEAT, now)
        for cl in list(self.clients):
            # ArduPilot's deferred-message buckets (GCS_Common.cpp set_ap_message_interval,
            # update_send): the messages of one interval (whole ms, as its interval_ms) share a
            # bucket and go out together each time it is due, in one write; a new interval gets
            # a bucket first due one interval after it was set, and an emptied bucket is freed
            buckets: dict = {}
            for mid in SCHEDULED:
                per = cl.period_of(mid)
                if per is not None:
                    buckets.setdefault(max(1, int(per * 1000 + 1e-6)), []).append(mid)
            for ms in [m for m in cl.bucket_due if m not in buckets]:
                del cl.bucket_due[ms]
            for ms, mids in buckets.items():
                per = ms * 1e-3
                due = cl.bucket_due.get(ms)
                if due is None:
                    cl.bucket_due[ms] = now + per
                elif now + 1e-4 >= due:
                    for mid in mids:
                        self._send_msg(cl, mid, now)
                    due += per
                    cl.bucket_due[ms] = due if due > now - per else now + per

    def system_status(self) -> int:
        if self.failsafe():
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY

    def _send_msg(self, cl: _Client, mid: int, now: float):
        bms = self.boot_ms(now)
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = 81 | (8 if self.custom_mode in _GUIDED_FLAG_MODES else 0) | (128 if self.armed else 0)
            cl.send(M.MAVLink_heartbeat_message(MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                self.custom_mode, self.system_status(), 3))
            return
        if mid == M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            for name in NAMED_VALUES:
                val = self.pilot.gain if name == "PilotGain" else 0.0
                cl.send(M.MAVLink_named_value_float_message(bms, name.encode(), val))
            return
        if mid == M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            pw = list(self.servo_pwm) + [0] * (16 - len(self.servo_pwm))
            us = int((now - self.t_boot) * 1e6) & 0xFFFFFFFF
            cl.send(M.MAVLink_servo_output_raw_message(us, 0, *pw))
            return
        if mid == M.MAVLINK_MSG_ID_RC_CHANNELS:
            ch = list(self.pilot.radio_in)[:18]
            n = len(ch)
            ch += [0] * (18 - n)
            cl.send(M.MAVLink_rc_channels_message(bms, n, *ch, 255))
            return
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            cl.send(M.MAVLink_sys_status_message(0, 0, 0, 100, int(self.cfg.plant.battery_voltage_v * 1000), -1, -1,
                                                 0, 0, 0, 0, 0, 0))
            return
        if mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            cl.send(M.MAVLink_system_time_message(int((now + self._wall_minus_mono) * 1e6), bms))
            return
        q, w, p, v, rpy = self._measure(now, mid in _FRESH)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            cl.send(M.MAVLink_attitude_quaternion_message(bms, *q, *w, (0, 0, 0, 0)))
        elif mid in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_AHRS2, M.MAVLINK_MSG_ID_VFR_HUD,
                     M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            lat = HOME[0] + math.degrees(p[0] / EARTH_R)
            lon = HOME[1] + math.degrees(p[1] / (EARTH_R * math.cos(math.radians(HOME[0]))))
            alt = HOME[2] - p[2]
            hdg = math.degrees(rpy[2]) % 360.0
            if mid == M.MAVLINK_MSG_ID_ATTITUDE:
                cl.send(M.MAVLink_attitude_message(bms, *rpy, *w))
            elif mid == M.MAVLINK_MSG_ID_AHRS2:
                cl.send(M.MAVLink_ahrs2_message(*rpy, float(alt), int(lat * 1e7), int(lon * 1e7)))
            elif mid == M.MAVLINK_MSG_ID_VFR_HUD:
                gs = float(math.hypot(v[0], v[1]))
                thr_pct = int(round(50 + 50 * float(self.pilot.motor_inputs()[3]))) if self.armed else 50
                cl.send(M.MAVLink_vfr_hud_message(gs, gs, int(hdg) % 360, thr_pct, float(alt), float(-v[2])))
            else:
                cl.send(M.MAVLink_global_position_int_message(
                    bms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(-p[2] * 1000),
                    int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), int(hdg * 100) % 36000))
        elif mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            cl.send(M.MAVLink_local_position_ned_message(bms, *p, *v))


# -- command line --------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="relsvc sim", description=(
        "A simulated ArduSub vehicle (BlueROV2 / Heavy) on MAVLink, paced in real time, "
        "behaving on the wire like ArduSub SITL; the drifting object is published on zenoh."))
    d = SimConfig()
    ap.add_argument("--listen", action="append", metavar="tcp:HOST:PORT|udp:HOST:PORT|udpout:HOST:PORT",
                    help=f"where to speak MAVLink (repeatable; default {d.listen[0]}, as SITL's SERIAL0)")
    ap.add_argument("--sysid", type=int, default=d.sysid, help="SYSID_THISMAV / MAV_SYSID (default 1)")
    ap.add_argument("--gcs-sysid", type=int, default=d.gcs_sysid,
                    help="SYSID_MYGCS / MAV_GCS_SYSID: the only sender whose pilot input counts (default 255)")
    ap.add_argument("--gcs-sysid-hi", type=int, default=d.gcs_sysid_hi,
                    help="MAV_GCS_SYSID_HI (ArduSub 4.7): accept GCS ids gcs-sysid..this (default 0: off)")
    ap.add_argument("--frame", choices=("vectored", "vectored_6dof"), default=None,
                    help=f"SITL --model (default: the plant's, {d.frame})")
    ap.add_argument("--plant", metavar="FILE", help="the vehicle in the water: a [plant] file "
                    "(config/plants/, docs/plants.md); default the BlueROV2 Heavy")
    ap.add_argument("--plant-draw", metavar="SEED:INDEX",
                    help="with a family file as --plant: its plant INDEX drawn with SEED")
    ap.add_argument("--gain", type=float, default=None,
                    help="JS_GAIN_DEFAULT (PilotGain at boot; default the plant's js_gain_default, 0.5)")
    ap.add_argument("--fs-pilot-input", type=int, choices=(0, 1, 2), default=d.fs_pilot_input)
    ap.add_argument("--fs-pilot-timeout", type=float, default=d.fs_pilot_timeout_s)
    ap.add_argument("--noise", action="store_true", help="telemetry and object pose through sim/sensors.py")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--pose-hz", type=float, default=d.pose_hz)
    ap.add_argument("--pose-frame", choices=("body", "world"), default=d.pose_frame)
    ap.add_argument("--hold-until-thrust", action="store_true",
                    help="carry the vehicle with the object at its starting relative pose until the motors first "
                         "turn (dry runs comparable with the offline runner; not ArduSub behaviour)")
    ap.add_argument("--freeze-until-thrust", action="store_true",
                    help="hold vehicle and object still (object clock at 0) until the motors first turn: the "
                         "offline runner's initial conditions at engage (not ArduSub behaviour)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--loop-hz", type=float, default=d.loop_hz)
    ap.add_argument("--signing-key-file", metavar="FILE",
                    help="require MAVLink 2 signing with this 32-byte key (32 raw bytes or 64 hex digits): "
                         "sign everything sent, ignore unsigned or wrongly signed input, as ArduSub does")
    return ap


def plant_from_args(args) -> PlantSpec:
    """--plant [--plant-draw] and --frame: a --frame alone is the default plant on that frame;
    with a plant it must agree with the plant's."""
    plant = resolve_plant(args.plant, args.plant_draw)
    if args.gain is not None:
        plant = replace(plant, js_gain_default=args.gain)
    if args.frame is None or args.frame == plant.frame:
        return plant
    if args.plant is not None:
        raise ValueError(f"--frame {args.frame} differs from the plant's frame {plant.frame!r} ({args.plant})")
    return replace(plant, frame=args.frame)


def config_from_args(args) -> SimConfig:
    return SimConfig(listen=tuple(args.listen) if args.listen else SimConfig().listen, sysid=args.sysid,
                     gcs_sysid=args.gcs_sysid, gcs_sysid_hi=args.gcs_sysid_hi, plant=plant_from_args(args),
                     fs_pilot_input=args.fs_pilot_input, fs_pilot_timeout_s=args.fs_pilot_timeout,
                     noise=args.noise, seed=args.seed, hold_until_thrust=args.hold_until_thrust,
                     freeze_until_thrust=args.freeze_until_thrust,
                     pose_hz=args.pose_hz, pose_frame=args.pose_frame,
                     loop_hz=args.loop_hz,
                     signing_key=signing.read_key(args.signing_key_file) if args.signing_key_file else None)


def main(argv=None, pose_sink=None, truth_sink=None, stall_sink=None) -> int:
    """`relsvc sim`. pose_sink(t_ns, frame, p, q) publishes the object's pose (the caller builds
    it from relsvc.io.zenoh); without one the object is not published. truth_sink(dict) gets
    the true state at 100 Hz, stall_sink(dict) the loop's late wake-ups (dry runs)."""
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        sim = SimArduSub(cfg, pose_sink=pose_sink, truth_sink=truth_sink, stall_sink=stall_sink)
    except (ValueError, OSError) as e:
        print(f"relsvc sim: {e}", file=sys.stderr)
        return 2
    stop = lambda *_: sim.stop_soon()   # noqa: E731
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"relsvc sim: ArduSub ({cfg.frame}) sysid {cfg.sysid}, GCS sysid {cfg.gcs_sysid}, on "
          f"{', '.join(cfg.listen)}; object pose {'published' if pose_sink else 'not published'}"
          + ("; MAVLink signing required" if cfg.signing_key is not None else "")
          + (f"; plant {args.plant}: {cfg.plant.summary()}" if args.plant else ""),
          file=sys.stderr, flush=True)
    try:
        sim.run(duration=args.duration)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        sim.close()
    st = sim.stats
    print(f"relsvc sim: stopped after {st['steps']} steps, {st['overruns']} overruns, "
          f"pilot input accepted {st['pilot_accepted']} / ignored {st['pilot_ignored']}"
          + (f", {st['bad_signature']} messages without a valid signature ignored"
             if cfg.signing_key is not None else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
