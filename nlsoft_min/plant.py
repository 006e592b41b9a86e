"""The simulated soft actuator (the "twin") standing in for the paper's rig.

Paper, "Experimental Setup": a polyurethane mesh, two Dynamixel RX-64 servos pulling
Kevlar tendons, eleven light-lace channels, motion capture for ground truth. No rig is
attached here, so this lumped model reproduces the effects the controller exists to
handle: slack tendons, hardening stiffness and damping, hysteresis (Bouc-Wen), creep
(Maxwell branches), a load at the end effector and noisy, saturating, drifting sensors
with an electromagnetic-disturbance mode. Every equation, unit and value is written
out in docs/plant.md; the names below match that page.

State per plant of a batch (B plants in parallel, all arrays lead with B):
    theta (B, 2) servo angle [rad]      x (B, 3) end-effector displacement [mm]
    v (B, 3) velocity [mm/s]            z (B, 3) Bouc-Wen hysteretic displacement [mm]
    q (B, 2, 3) creep-branch forces [N] drift (B, 11) sensor drift [fraction of full scale]
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from nlsoft_min.errors import InputError

DT_S = 1.0 / 120.0  # sampling period of the rig [s] (paper: 8.33 ms)
M_SERVOS = 2  # m, number of servos / tendons
N_AXES = 3  # n, end-effector coordinates y0, y1, y2
W_SENSORS = 11  # w, light-lace channels
G_MM_S2 = 9810.0  # gravity [mm/s^2]; it acts along -y2

# --- Mesh mechanics (docs/plant.md, "Mesh") ----------------------------------------
M_EE_KG = 0.08  # effective moving mass of the mesh at the end effector [kg]
K_MESH_N_MM = np.array([0.05, 0.15, 0.05])  # small-strain stiffness per axis [N/mm]
X_HARDEN_MM = 35.0  # |x| at which the mesh's secant stiffness has doubled [mm]
C_MESH_N_S_MM = np.array([2.0e-3, 2.0e-3, 2.0e-3])  # linear damping per axis [N s/mm]
V_DAMP_MM_S = 200.0  # speed at which the (secant) damping has doubled, quadratic drag [mm/s]
K_HYST_N_MM = 0.35  # Bouc-Wen hysteretic stiffness [N/mm]
# Bouc-Wen shape (n = 1) [-, 1/mm, 1/mm]; z saturates at A/(beta+gamma) = 2.86 mm.
BW_A, BW_BETA, BW_GAMMA = 1.0, 0.25, 0.10
K_CREEP_N_MM = np.array([0.03, 0.025])  # Maxwell-branch stiffnesses [N/mm]
TAU_CREEP_S = np.array([2.0, 15.0])  # Maxwell-branch relaxation times [s]

# --- Tendons (docs/plant.md, "Tendons") -------------------------------------------
# Pulley anchors relative to the end effector's unloaded rest point [mm]: above and in
# front of the mesh, one to each side, so the two tendons span y0, y1 and y2.
ANCHOR_MM = np.array([[100.0, 99.0, 90.0], [100.0, -99.0, 90.0]])  # (m, 3)
ANCHOR_LEN_MM = np.sqrt(np.sum(ANCHOR_MM**2, axis=1))  # (m,)
K_TENDON_N_MM = 0.60  # tendon plus local mesh compliance, in tension only [N/mm]
R_SPOOL_MM = 25.0  # servo horn / spool radius [mm]
THETA_SLACK_RAD = np.deg2rad([-95.0, -75.0])  # servo angle at which a tendon just tightens

# --- Servos (docs/plant.md, "Servos"): Dynamixel RX-64 ------------------------------
RX64_RAD_PER_TICK = np.deg2rad(300.0) / 1024  # goal-position resolution [rad]

# --- Light-lace sensors (docs/plant.md, "Sensors") ---------------------------------
ADC_FULL_SCALE = 4095.0  # 12-bit photodiode reading
X_REF_MM = 14.0  # displacement that counts as unit strain
T_REF_N = 2.0  # tension that counts as unit strain
SENSOR_GAIN = 4.0  # logistic slope: how early a channel saturates
SENSOR_BASE, SENSOR_SPAN = 0.15, 0.70  # coupled light, as fractions of ADC full scale
# The fibres are woven evenly around the mesh (azimuth 2 pi j / 11), alternately up and
# down (elevation +/-35 deg); each feels the strain along its own direction.
_PHI = 2.0 * np.pi * np.arange(W_SENSORS) / W_SENSORS
_PSI = np.deg2rad(35.0) * (-1.0) ** np.arange(W_SENSORS)
FIBRE_DIR = np.stack(
    [np.cos(_PSI) * np.cos(_PHI), np.cos(_PSI) * np.sin(_PHI), np.sin(_PSI)], axis=1
)  # (w, 3)
# Channels whose fibres run along tendon j's path feel its tension.
FIBRE_TENSION = 0.8 * np.stack([np.maximum(0.0, np.cos(_PHI)), np.maximum(0.0, np.sin(_PHI))], 1)
FIBRE_TWIST = 0.5 * np.cos(2.0 * _PHI)  # (w,) twisting (y0*y1 shear) sensitivity
FIBRE_HYST = 0.3  # share of the hysteretic internal strain z the fibres see
TAU_DRIFT_S = 120.0  # sensor drift correlation time [s]
EM_CHANNELS = (7, 8, 9, 10)  # the channels nearest the end effector's magnets
EM_FREQ_HZ = (7.3, 23.0)  # interference tones as sampled at 120 Hz
# Calibration poses of the rig: the servos visit every corner and the middle of the
# range; each channel's maximum over them becomes its normalising constant.
CALIBRATION_POSES_DEG = (
    (-100.0, -100.0), (50.0, -100.0), (50.0, 50.0), (-100.0, 50.0),
    (-25.0, -25.0), (50.0, -25.0), (-25.0, 50.0), (-70.0, -50.0),
)
CALIBRATION_HOLD_S = 0.4


# Largest load [g]: about the most the two RX-64s hold at stall, 2 x 6.3 N m (64 kgf cm at
# 18 V) over the 25 mm spools = 500 N = 51 kgf; 365 x the paper's 137 g. The twin stays
# finite with loads drawn up to 100 kg hung on and taken off (data.collect); 200 kg
# diverges.
MAX_LOAD_G = 50_000.0


def check_mass(name: str, value_g) -> None:
    """InputError naming ``name`` unless ``value_g`` is a finite load in [0, MAX_LOAD_G] [g]."""
    if not (np.isfinite(value_g) and 0 <= value_g <= MAX_LOAD_G):
        raise InputError(f"{name} {value_g!r}: must be a finite mass >= 0 and <= "
                         f"{MAX_LOAD_G:g} g (the most the two RX-64 servos hold at stall)")


# Upper limits of the other PlantParams scalars, (largest value, why), each where the value
# stops describing a rig like this one. POSITIVE_PARAMS must be > 0 (a rate, a time, a
# count, the mesh's stiffness); NON_NEGATIVE_PARAMS may be 0 (switched off).
# At 1e8 x the mesh's 0.025-0.35 N/mm become 2.5e6-3.5e7 N/mm; a solid steel bar of its
# 14 x 7 x 3 cm is 200 GPa x 21 cm^2 / 14 cm = 3e6 N/mm.
MAX_MATERIAL_SCALE = 1e8
STEEL = "there the polyurethane mesh is as stiff as a solid steel bar of its size"
# Noise, drift or interference of one full scale leave only noise clipped at 0 and 4095.
FULL_SCALE = "one full scale already drowns the 12-bit reading"
POSITIVE_PARAMS = {
    "stiffness_scale": (MAX_MATERIAL_SCALE, STEEL),
    # 90 x the RX-64's 6.7 rad/s; 300 deg in one sample would be 628 rad/s.
    "servo_speed_rad_s": (600.0, "there the servo crosses its whole 300 deg travel in about "
                                 "one sample"),
    "servo_lag_s": (60.0, "a servo that slow does not follow its goal within a 60 s repeat"),
    # 100 sub-steps (h = 83 us, 1/240 of the 20 ms servo lag) are within 0.015 mm of 1000
    # under random holds, noise-free: a seventh of the motion capture's noise. More only
    # cost time: 2 s of `track` took 16 s at 100 sub-steps, 150 s at 1000.
    "substeps": (100, "finer integration of a 1/120 s sample changes nothing measurable"),
}
NON_NEGATIVE_PARAMS = {
    "hysteresis_scale": (MAX_MATERIAL_SCALE, STEEL),
    "creep_scale": (MAX_MATERIAL_SCALE, STEEL),
    "sensor_noise": (1.0, FULL_SCALE),
    "sensor_drift": (1.0, FULL_SCALE),
    "em_disturbance": (1.0, FULL_SCALE),
    "mocap_noise_mm": (100.0, "noise over twice the workspace's widest axis, 42.8 mm, "
                              "no longer locates the end effector"),
}


def changed_params(params) -> str:
    """The scalar PlantParams that differ from the defaults, as KEY=VALUE text."""
    default = PlantParams()
    changed = [f"{f.name}={getattr(params, f.name)}" for f in fields(PlantParams)
               if not isinstance(getattr(default, f.name), np.ndarray)
               and np.any(getattr(params, f.name) != getattr(default, f.name))]
    return ", ".join(changed) or "the defaults"


def check_param(name: str, key: str, value) -> None:
    """InputError naming ``name`` unless ``value`` is allowed for PlantParams.``key``."""
    if key == "load_g":
        check_mass(name, value)
    elif key in POSITIVE_PARAMS:
        top, why = POSITIVE_PARAMS[key]
        if not 0 < value <= top:
            raise InputError(f"{name}: {key} {value!r} must be > 0 and <= {top:g} ({why})")
    elif key in NON_NEGATIVE_PARAMS:
        top, why = NON_NEGATIVE_PARAMS[key]
        if not 0 <= value <= top:
            raise InputError(f"{name}: {key} {value!r} must be >= 0 (0 switches it off) "
                             f"and <= {top:g} ({why})")


@dataclass
class PlantParams:
    """Parameters a user may change, at any time (each step reads them afresh)."""

    load_g: float = 0.0  # mass hung at the end effector [g], or (B,) one per plant; paper: 137 g
    stiffness_scale: float = 1.0  # multiplies mesh stiffness (ageing, temperature)
    hysteresis_scale: float = 1.0  # multiplies the Bouc-Wen hysteretic force
    creep_scale: float = 1.0  # multiplies the Maxwell creep branches
    sensor_noise: float = 0.01  # white noise std, fraction of ADC full scale
    sensor_drift: float = 0.01  # stationary std of the slow drift, fraction of full scale
    em_disturbance: float = 0.0  # EM interference amplitude, fraction of full scale
    mocap_noise_mm: float = 0.1  # motion-capture noise std per axis [mm]
    u_min_rad: np.ndarray = field(default_factory=lambda: np.deg2rad([-100.0, -100.0]))
    u_max_rad: np.ndarray = field(default_factory=lambda: np.deg2rad([50.0, 50.0]))
    u_start_rad: np.ndarray = field(default_factory=lambda: np.deg2rad([-70.0, -50.0]))
    servo_speed_rad_s: float = 6.7  # RX-64 no-load speed, 64 rpm at 18 V
    servo_lag_s: float = 0.02  # servo position loop time constant [s]
    substeps: int = 10  # integration sub-steps per 1/120 s sample


@dataclass
class Observation:
    """What the rig reports at one sample: the controller may use ``sensors`` only."""

    sensors: np.ndarray  # (11,) or (B, 11) light lace, normalised to [0, 1]
    position_mm: np.ndarray  # (3,) or (B, 3) motion capture, evaluation only
    servo_rad: np.ndarray  # (2,) or (B, 2) present servo position


@dataclass
class MeshState:
    """Mechanical state of B plants (docs/plant.md, "State")."""

    theta: np.ndarray  # (B, 2) servo angles [rad]
    x: np.ndarray  # (B, 3) end-effector displacement from the unloaded rest point [mm]
    v: np.ndarray  # (B, 3) velocity [mm/s]
    z: np.ndarray  # (B, 3) Bouc-Wen hysteretic displacement [mm]
    q: np.ndarray  # (B, 2, 3) creep-branch forces [N]

    @classmethod
    def at_rest(cls, theta):
        b = theta.shape[0]
        zeros = np.zeros((b, 3))
        return cls(theta.copy(), zeros.copy(), zeros.copy(), zeros.copy(), np.zeros((b, 2, 3)))


class SoftActuator:
    """The twin: ``reset()`` then ``step(u_rad)`` once per 1/120 s sample.

    ``u_rad`` is (2,) for one plant or (B, 2) for ``batch=B`` independent plants, which
    share ``params`` and draw their own noise from one generator seeded with ``seed``.
    """

    def __init__(self, params: PlantParams | None = None, seed: int = 0, batch: int | None = None):
        self.params = params if params is not None else PlantParams()
        self.batch = batch
        self.seed = seed
        self._b = 1 if batch is None else int(batch)
        self.calibration_max = self._calibrate()  # (B, 11) raw ADC counts
        self.reset()

    # ------------------------------------------------------------------ public API
    def reset(self) -> Observation:
        """Back to the start pose at rest, with fresh noise from ``seed``; returns y_0, l_0."""
        p = self.params
        self.rng = np.random.default_rng(self.seed)
        self.t_s = 0.0
        self.state = MeshState.at_rest(np.tile(np.asarray(p.u_start_rad, float), (self._b, 1)))
        self.drift = p.sensor_drift * self.rng.standard_normal((self._b, W_SENSORS))
        self._em_phase = 2.0 * np.pi * self.rng.random((self._b, len(EM_FREQ_HZ)))
        self._settle(self.state, self.state.theta, 2.0)  # tendons pre-tensioned at the start pose
        return self._observe()

    def step(self, u_rad) -> Observation:
        """Apply goal positions u_rad for one sample (1/120 s); return the next observation."""
        u = np.asarray(u_rad, dtype=float)
        expected = (2,) if self.batch is None else (self._b, 2)
        if u.shape != expected:
            raise ValueError(f"u_rad has shape {u.shape}, expected {expected}")
        self._advance(self.state, self._servo_goal(u.reshape(self._b, 2)), DT_S)
        self.drift += self._drift_increment()
        self.t_s += DT_S
        return self._observe()

    def static_position_mm(self, u_rad, settle_s: float = 3.0) -> np.ndarray:
        """Settled, noise-free positions (K, 3) [mm] for held commands u_rad (K, 2) [rad].

        Each row starts at rest at x = 0 with the servos already at their (clipped, tick-rounded)
        goal and is integrated for settle_s [s]; servos, mass and damping have settled by then,
        the 15 s creep branch has not fully relaxed. The plant's own state is not touched.
        """
        goal = self._servo_goal(np.asarray(u_rad, float).reshape(-1, 2))
        state = MeshState.at_rest(goal)
        self._settle(state, goal, settle_s)
        return state.x

    # ------------------------------------------------------------------ mechanics
    def _servo_goal(self, u):
        """Goal (B, 2) [rad]: u rounded to RX-64 ticks and kept on the ticks inside the limits.

        Clipping happens in ticks so that rounding cannot carry the goal past a limit that is
        not itself on a tick (50 deg is 170.67 ticks: the goal stops at 170, not 171).
        """
        p = self.params
        tick_min = np.ceil(np.asarray(p.u_min_rad) / RX64_RAD_PER_TICK)  # (2,)
        tick_max = np.floor(np.asarray(p.u_max_rad) / RX64_RAD_PER_TICK)  # (2,)
        ticks = np.clip(np.round(u / RX64_RAD_PER_TICK), tick_min, tick_max)
        return ticks * RX64_RAD_PER_TICK

    def _advance(self, s: MeshState, goal, duration_s):
        """Integrate servos and mesh over duration_s with semi-implicit Euler sub-steps."""
        p = self.params
        n_sub = max(1, int(round(p.substeps * duration_s / DT_S)))
        h = duration_s / n_sub
        load_kg = np.reshape(np.asarray(p.load_g, dtype=float), (-1, 1)) / 1000.0  # (1|B, 1)
        mass_kg = M_EE_KG + load_kg
        k_mesh = K_MESH_N_MM * p.stiffness_scale
        k_hyst = K_HYST_N_MM * p.hysteresis_scale
        k_creep = (K_CREEP_N_MM * p.creep_scale)[None, :, None]  # (1, 2, 1)
        gravity_n = -load_kg * G_MM_S2 / 1000.0 * np.array([0.0, 0.0, 1.0])  # (1|B, 3)
        tau_creep_s = TAU_CREEP_S[None, :, None]  # (1, 2, 1)
        # The loop runs ~90,000 times a minute of data on arrays of a few numbers, so it
        # calls the ufuncs themselves: np.sum and np.clip add more time than they compute.
        add, lo, hi = np.add.reduce, -p.servo_speed_rad_s, p.servo_speed_rad_s
        with np.errstate(over="ignore", invalid="ignore"):  # a divergence is reported below
            for _ in range(n_sub):
                rate = np.minimum(np.maximum((goal - s.theta) / p.servo_lag_s, lo), hi)
                s.theta = s.theta + h * rate
                tension, unit = tendon_tension(s.theta, s.x)
                hardening = 1.0 + add(s.x * s.x, axis=1, keepdims=True) / X_HARDEN_MM**2
                force = (add(tension[:, :, None] * unit, axis=1)  # tendons
                         - k_mesh * hardening * s.x  # hardening elastic mesh
                         - C_MESH_N_S_MM * (1.0 + np.abs(s.v) / V_DAMP_MM_S) * s.v
                         - k_hyst * s.z  # Bouc-Wen
                         - add(s.q, axis=1)  # creep
                         + gravity_n)
                s.v = s.v + h * 1000.0 * force / mass_kg  # N/kg = m/s^2 -> mm/s^2
                s.x = s.x + h * s.v
                s.z = s.z + h * s.v * (BW_A - (BW_BETA * np.sign(s.v * s.z) + BW_GAMMA)
                                       * np.abs(s.z))
                s.q = s.q + h * (k_creep * s.v[:, None, :] - s.q / tau_creep_s)
        if not (np.all(np.isfinite(s.x)) and np.all(np.isfinite(s.v))):
            raise InputError(f"the twin's integration diverged: its parameters "
                             f"({changed_params(p)}) are outside its working range")

    def _settle(self, s: MeshState, goal, duration_s):
        self._advance(s, goal, duration_s)
        s.v[:] = 0.0

    # ------------------------------------------------------------------ sensing
    def _raw_sensors(self, s: MeshState):
        """Noise-free light-lace readings (B, w) in ADC counts, a logistic of local strain."""
        tension, _ = tendon_tension(s.theta, s.x)
        x, z = s.x, s.z
        xn = x / X_REF_MM
        strain = (np.dot(xn + FIBRE_HYST * z / X_REF_MM, FIBRE_DIR.T)
                  + np.dot(tension / T_REF_N, FIBRE_TENSION.T)
                  + FIBRE_TWIST * (xn[:, 0:1] * xn[:, 1:2]))  # (B, w)
        light = SENSOR_BASE + SENSOR_SPAN / (1.0 + np.exp(-SENSOR_GAIN * strain))
        return ADC_FULL_SCALE * light

    def _em_interference(self, t_s):
        """Counts added to the EM_CHANNELS by the magnets (B, w); zero when disabled."""
        out = np.zeros((self._b, W_SENSORS))
        amp = self.params.em_disturbance * ADC_FULL_SCALE
        if amp == 0.0:
            return out
        tones = np.sin(2.0 * np.pi * np.array(EM_FREQ_HZ) * t_s + self._em_phase)  # (B, 2)
        out[:, list(EM_CHANNELS)] = amp * (1.0 + 0.6 * tones[:, :1] + 0.4 * tones[:, 1:2])
        return out

    def _read_adc(self, t_s):
        p = self.params
        raw = self._raw_sensors(self.state)
        white = p.sensor_noise * self.rng.standard_normal(raw.shape)  # (B, w)
        raw = raw + ADC_FULL_SCALE * (self.drift + white)
        raw = raw + self._em_interference(t_s)
        return np.clip(np.round(raw), 0.0, ADC_FULL_SCALE)  # 12-bit quantisation

    def _drift_increment(self):
        """Ornstein-Uhlenbeck step: slow, stationary drift of std sensor_drift."""
        a = DT_S / TAU_DRIFT_S
        noise = self.rng.standard_normal(self.drift.shape)
        return -a * self.drift + self.params.sensor_drift * np.sqrt(2.0 * a) * noise

    def _calibrate(self):
        """The rig's calibration: visit CALIBRATION_POSES_DEG, keep each channel's maximum."""
        b = self._b
        self.rng = np.random.default_rng(self.seed)
        self.state = MeshState.at_rest(np.tile(np.asarray(self.params.u_start_rad, float), (b, 1)))
        self.drift = np.zeros((b, W_SENSORS))
        self._em_phase = np.zeros((b, len(EM_FREQ_HZ)))
        best = np.zeros((b, W_SENSORS))
        for pose in CALIBRATION_POSES_DEG:
            goal = self._servo_goal(np.tile(np.deg2rad(pose), (b, 1)))
            self._advance(self.state, goal, CALIBRATION_HOLD_S)
            best = np.maximum(best, self._read_adc(0.0))
        return np.maximum(best, 1.0)

    def _observe(self) -> Observation:
        sensors = np.minimum(self._read_adc(self.t_s) / self.calibration_max, 1.0)
        x = self.state.x
        position = x + self.params.mocap_noise_mm * self.rng.standard_normal(x.shape)
        servo = self.state.theta.copy()
        if self.batch is None:
            return Observation(sensors[0], position[0], servo[0])
        return Observation(sensors, position, servo)


def tendon_tension(theta, x):
    """Tendon tensions T (B, m) [N] and unit vectors toward the anchors (B, m, 3).

    A tendon's free length shortens by R_SPOOL_MM per radian the servo winds past
    THETA_SLACK_RAD; it pulls with K_TENDON_N_MM per mm of stretch and never pushes.
    """
    d = ANCHOR_MM[None, :, :] - x[:, None, :]  # (B, m, 3)
    length = np.sqrt(np.add.reduce(d * d, axis=2))  # (B, m); np.sum's wrapper costs more
    free_len = ANCHOR_LEN_MM - R_SPOOL_MM * (theta - THETA_SLACK_RAD)  # (B, m)
    tension = K_TENDON_N_MM * np.maximum(0.0, length - free_len)  # slack: no push
    return tension, d / length[:, :, None]
