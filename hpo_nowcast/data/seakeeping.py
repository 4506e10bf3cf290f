"""Physics-based surrogate of the 5415M sea-state-7 CFD data set (the package's default data).

The CFD runs of D'Agostino, Serani, Stern and Diez (5415M, Fr 0.33, JONSWAP Hs 7 m, Tp 9.2 s,
heading 300 deg, 8 runs, 3323 s, 129.2 Hz) are not public, so this module integrates a
low-order seakeeping + manoeuvring model in the time domain that reproduces their character:
roll near resonance with the encounter peak, a busy rate-limited autopilot, a lateral wave
probe that leads the motions and intermittently wetted immersion probes.

Axes: ship-fixed, x forward, y to port, z up, origin at the CG; roll > 0 lifts the port side,
pitch > 0 lowers the bow, yaw > 0 turns the bow to port. A point (x, y) of the hull sits at
``z = heave + y*roll - x*pitch``. Wave relative direction mu = 300 deg (0 following,
180 head): waves travel forward and to starboard, i.e. they arrive from the port quarter.

Waves. Long-crested JONSWAP (gamma 3.3, sigma 0.07/0.09, DNV-RP-C205 form), ``n_components``
frequencies, one per equal bin of [omega_min, omega_max], jittered uniformly inside its bin
(so the sum never repeats within a run), random phases; amplitudes sqrt(2 S domega) rescaled so
that 4 sqrt(m0) is exactly Hs. At a ship-fixed point the phase is
``k (x cos mu + y sin mu) - omega_e t + phi`` with the signed encounter frequency
``omega_e = omega - k U cos mu``: it peaks at g / (4 U cos mu) = 0.40 rad/s (15.8 s), where the
encounter spectrum piles up, and is negative for the short waves the ship overtakes. All wave
loads are ``Re(E @ C)`` with ``E = exp(i (phi - omega_e t))`` and a complex (N, 10) coefficient
matrix, evaluated in chunks. Wave kinematics use the mean heading (small-yaw linearisation).

Loads (X = k L cos mu / 2 is the length-averaging argument; Smith factors exp(-k z)):
  surge  F1 = -i rho g V k cos mu exp(-kT/2) sinc(X) * c_surge       (FK on a box, fine ends)
  sway   F2 = -i rho g V k sin mu exp(-kT/2) sinc(X) * (1 + A22/m)   (FK + long-wave diffraction)
  heave  F3 = rho g Awp exp(-kT) sinc(X)
  roll   K4 = i C44 k sin mu exp(-kT/2) sinc(X) * r_eff               (effective slope)
  pitch  M5 = -i C55 k cos mu exp(-kT) 3 (sin X - X cos X) / X^3       (equivalent slope)
  yaw    N6 = i F2(X=0) (L X / 6) 3 (sin X - X cos X) / X^3 * c_yaw   (x-moment of F2's density)
each times the component amplitude; v_w = omega sin mu exp(-kT/2) sinc(X) (orbital sway speed).

Equations (semi-implicit Euler, dt = 1 / rate_hz; angles in rad internally):
  heave, pitch: (M + A) x'' + 2 zeta sqrt(C (M + A)) x' + C x = F, uncoupled;
        C33 = rho g Awp, Awp = cwp L B; C55 = rho g cil B L^3 / 12; I55 = m (0.25 L)^2.
  roll: (Ixx + A44) p' + b1 p + b2 I44 p|p| + C44 phi (1 - s phi^2) = K4 + K_R + K_H,
        C44 = rho g V GM, Ixx = m (kxx B)^2, b1 = 2 zeta44 sqrt(C44 I44); a lateral force F at
        height z above the CG gives K = -z F (CG at KG - T above the waterline).
  sway-yaw: (m - Yvd) v' - Yrd r' = Yv vr + (Yr - m U) r + Y_R + F2,
           -Nvd v' + (Iz - Nrd) r' = Nv vr + Nr r + N_phi phi + x_R Y_R + N6,
        Iz = m (kzz L)^2, vr = v - v_w where v_w is the length-averaged orbital sway velocity
        at half draft (a hull that sways with the water makes no lift), linear derivatives from
        Clarke, Gedling & Hine (1982, publ. Trans. RINA 1983), each over pi (T/L)^2:
        -Y'v = 1 + 0.40 CB B/T        -Y'r = -0.5 + 2.2 B/L - 0.080 B/T
        -N'v = 0.5 + 2.4 T/L          -N'r = 0.25 + 0.039 B/T - 0.56 B/L
        -Y'vd = 1 + 0.16 CB B/T - 5.1 (B/L)^2   -Y'rd = 0.67 B/L - 0.0033 (B/T)^2
        -N'vd = 1.1 B/L - 0.041 B/T             -N'rd = 1/12 + 0.017 CB B/T - 0.33 B/L
        (forces on 0.5 rho L^2 U^2, moments on 0.5 rho L^3 U^2, v' = v/U, r' = r L/U).
        The hull force Yv vr + Yr r acts at half draft (K_H), the rudder force
        Y_R = -0.5 rho (U_R)^2 (2 A_R) CLa (1 + a_H) delta at x_R = -L/2, rudder_depth below the
        waterline (K_R); delta > 0 = trailing edge to port, turns the bow to port.
  surge: (m + A11) u' = -(2 R / U) u + F1 (resistance ~ U^2 linearised; thrust at fixed rpm).
  outputs: surge ~ x_E - U t and sway ~ y_E, integrals of u and U psi + v (small angles) in a
        frame that follows the mean track with a first-order washout (track_washout_s): a PD
        autopilot has no integral action, so quasi-steady yaw moments from waves with
        omega_e ~ 0 would otherwise make the track drift by tens of metres per run.
Autopilot: PD ``delta_cmd = -kp (psi - psi0) - kd r`` clipped to +-35 deg, then a first-order
servo (servo_time_s) whose rate is clipped to +-9 deg/s; psi0 = 0, so yaw is the deviation.
Immersion probes: ``max(0, eta(x_p, y_p, t) - z_p(t))`` with z_p from heave, roll, pitch, no
swell-up; IP3 port side forward (x = +0.35 L, y = B/2, 1.7 m above the calm waterline), IP5
starboard side aft (x = -0.45 L, y = -B/2, 2.0 m): each is wet 5-25 % of every default run.

Parameters: the dataclasses below hold every one, each with its source in its comment
(H: the 5415M particulars, /work/shared/data/5415M.md; P: the seed paper; A: assumed or tuned
here); :func:`parameter_table` lists them, and the docs' table is generated from it.
Each run draws its own frequencies and phases from SeedSequence([seed, run_index]).

Other seas (``hpo_nowcast.data.conditions``): a short-crested sea gives each component a
direction of its own from a cos-2s spreading function (drawn from [seed, run_index, 1]); the
loads, the probes' phases and the encounter frequency follow it. Sensor noise (white plus a
slow drift, from [seed, run_index, 2]) is added to what is recorded, so it reaches the inputs
and the scored targets alike. Neither stream touches the long-crested draws.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hpo_nowcast.errors import ConfigError
from hpo_nowcast.paths import replace_atomically

if TYPE_CHECKING:
    import pandas

_logger = logging.getLogger(__name__)

VARIABLES: tuple[str, ...] = (
    "wave",
    "surge",
    "sway",
    "heave",
    "roll",
    "pitch",
    "yaw",
    "rudder",
    "ip3",
    "ip5",
)
UNITS: dict[str, str] = {
    "wave": "m",
    "surge": "m",
    "sway": "m",
    "heave": "m",
    "roll": "deg",
    "pitch": "deg",
    "yaw": "deg",
    "rudder": "deg",
    "ip3": "m",
    "ip5": "m",
}
GENERATOR_RATE_HZ = 129.2
SURROGATE_VERSION = "1"
GRAVITY = 9.81
_CHUNK = 8192  # rows of E per chunk: keeps the complex work array near 26 MB


@dataclass(frozen=True)
class SeaState:
    """JONSWAP sea and the lateral wave probe (P unless noted): long-crested, or short-crested
    where ``spreading_s`` is set (every component then comes from a direction of its own)."""

    hs_m: float = 7.0  # significant wave height (P, sea state 7)
    tp_s: float = 9.2  # peak period (P)
    gamma: float = 3.3  # JONSWAP peak enhancement (P/A: standard value)
    heading_deg: float = 300.0  # relative direction, 0 following, 180 head (P)
    n_components: int = 200  # jittered frequency components (A)
    spreading_s: float | None = None  # cos-2s spreading exponent; None: long-crested (P)
    omega_min: float = 0.30  # rad/s, below it the spectrum is < 1e-6 of its peak (A)
    omega_max: float = 3.00  # rad/s, 4.4 omega_p: tail beyond holds < 0.1 % of m0 (A)
    probe_x_m: float = 0.0  # wave probe abeam of the CG (A; P: lateral, outside the wake)
    probe_y_m: float = 60.0  # 60 m to port = weather side, so the probe leads (A)


@dataclass(frozen=True)
class Hull:
    """5415M at full scale plus the model's coefficients (H/P/A as marked)."""

    lpp_m: float = 142.0  # H
    beam_m: float = 19.06  # H
    draft_m: float = 6.15  # H
    volume_m3: float = 8424.0  # H
    cb: float = 0.507  # H
    gm_m: float = 1.95  # H
    kxx_over_b: float = 0.37  # H
    kzz_over_lpp: float = 0.25  # H
    rudder_area_m2: float = 30.8  # each of two (H)
    n_rudders: int = 2  # H
    froude: float = 0.33  # P
    rho: float = 1025.0  # kg/m3, sea water (A)
    kg_m: float = 7.55  # CG above keel (A, typical for the DTMB 5415 loading)
    cwp: float = 0.78  # waterplane area coefficient (A)
    cil: float = 0.60  # I_L = cil * B L^3 / 12, longitudinal waterplane inertia (A)
    heave_added_mass_ratio: float = 1.0  # A33 / m (A, strip theory order of magnitude)
    pitch_added_inertia_ratio: float = 1.0  # A55 / I55, kyy = 0.25 L (A)
    heave_zeta: float = 0.15  # A
    pitch_zeta: float = 0.15  # A
    roll_added_inertia_ratio: float = 0.65  # A44 / Ixx, gives T_roll = 13.0 s (A, H: 11-13 s)
    roll_zeta: float = 0.10  # linear roll damping, bilge keels + fixed fins (H) at 24 kn (A)
    roll_quadratic: float = 2.0  # b2 / I44 in 1/rad (A: +0.12 equivalent zeta at 8 deg)
    gz_softening: float = 0.35  # GZ = GM phi (1 - s phi^2): -10 % at 30 deg (A)
    roll_slope_factor: float = 0.60  # effective-slope reduction r_eff (A, tuned)
    surge_added_mass_ratio: float = 0.05  # A11 / m (A)
    resistance_n: float = 1.0e6  # calm-water resistance at 24 kn, CT ~ 4.5e-3 (A)
    surge_force_factor: float = 0.5  # fine ends reduce the box FK force (A)
    yaw_moment_factor: float = 0.45  # FK box yaw moment overstates a slender hull's (A, tuned)
    rudder_lift_slope: float = 2.2  # per rad, Fujii 6.13 L/(L + 2.25) at aspect L ~1.3 (A)
    rudder_inflow_ratio: float = 0.8  # U_R / U, hull wake at the rudders (A)
    rudder_hull_interaction: float = 0.2  # a_H, hull share of the rudder force (A)
    rudder_x_over_lpp: float = -0.5  # A
    rudder_depth_m: float = 3.0  # rudder centre of pressure below calm waterline (A)
    roll_yaw_coupling: float = -5.0e-4  # N'_phi on 0.5 rho L^3 U^2 (A, order of magnitude)
    ip3_xyz_m: tuple[float, float, float] = (49.7, 9.53, 1.7)  # 0.35 L fwd, port side (A)
    ip5_xyz_m: tuple[float, float, float] = (-63.9, -9.53, 2.0)  # 0.45 L aft, starboard (A)

    @property
    def mass_kg(self) -> float:
        """Displacement mass rho V in kg."""
        return self.rho * self.volume_m3

    @property
    def speed_m_s(self) -> float:
        """U = Fr sqrt(g L) in m/s."""
        return self.froude * math.sqrt(GRAVITY * self.lpp_m)

    @property
    def roll_stiffness(self) -> float:
        """C44 = rho g V GM in N m/rad."""
        return self.rho * GRAVITY * self.volume_m3 * self.gm_m

    @property
    def roll_inertia(self) -> float:
        """Ixx + A44 in kg m^2."""
        return (
            self.mass_kg
            * (self.kxx_over_b * self.beam_m) ** 2
            * (1.0 + self.roll_added_inertia_ratio)
        )

    def clarke(self) -> dict[str, float]:
        """Dimensional linear manoeuvring derivatives (Clarke et al. regressions, see module)."""
        t_l, b_l = self.draft_m / self.lpp_m, self.beam_m / self.lpp_m
        b_t = self.beam_m / self.draft_m
        s = math.pi * t_l**2
        primed = {
            "Yv": -s * (1 + 0.40 * self.cb * b_t),
            "Yr": -s * (-0.5 + 2.2 * b_l - 0.080 * b_t),
            "Nv": -s * (0.5 + 2.4 * t_l),
            "Nr": -s * (0.25 + 0.039 * b_t - 0.56 * b_l),
            "Yvd": -s * (1 + 0.16 * self.cb * b_t - 5.1 * b_l**2),
            "Yrd": -s * (0.67 * b_l - 0.0033 * b_t**2),
            "Nvd": -s * (1.1 * b_l - 0.041 * b_t),
            "Nrd": -s * (1 / 12 + 0.017 * self.cb * b_t - 0.33 * b_l),
        }
        q, u, lpp = 0.5 * self.rho, self.speed_m_s, self.lpp_m
        # (power of L, power of U) of each derivative's dimensional scale
        scale = {
            "Yv": (2, 1),
            "Yr": (3, 1),
            "Nv": (3, 1),
            "Nr": (4, 1),
            "Yvd": (3, 0),
            "Yrd": (4, 0),
            "Nvd": (4, 0),
            "Nrd": (5, 0),
        }
        out = {k: v * q * lpp ** scale[k][0] * u ** scale[k][1] for k, v in primed.items()}
        out["Nphi"] = self.roll_yaw_coupling * q * lpp**3 * u**2
        return out


@dataclass(frozen=True)
class Autopilot:
    """PD course keeping with a saturated, rate-limited rudder servo."""

    kp: float = 4.0  # deg rudder per deg heading error (A, tuned)
    kd: float = 20.0  # deg rudder per deg/s yaw rate, i.e. s (A, tuned)
    max_angle_deg: float = 35.0  # A (standard rudder stop)
    max_rate_deg_s: float = 9.0  # H
    servo_time_s: float = 0.5  # first-order servo time constant below the rate limit (A)
    track_washout_s: float = 120.0  # surge/sway frame follows the mean track (A, see module)


@dataclass(frozen=True)
class SensorNoise:
    """What one channel's sensor adds to the true signal, in the channel's unit, per sample
    at the generator's rate (the down-sampling to the model's rate averages the white part)."""

    variable: str
    white: float = 0.0  # standard deviation of independent noise per sample
    drift: float = 0.0  # standard deviation of a slow Ornstein-Uhlenbeck offset
    drift_time_s: float = 120.0  # the drift's correlation time

    def __post_init__(self) -> None:
        if self.variable not in VARIABLES:
            raise ConfigError(f"noise: unknown channel {self.variable!r} (channels: {VARIABLES})")
        if self.white < 0 or self.drift < 0 or self.drift_time_s <= 0:
            raise ConfigError(f"noise.{self.variable}: white, drift >= 0 and drift_time_s > 0")


@dataclass(frozen=True)
class SurrogateConfig:
    """Everything that defines the generated data; its hash names the cache file."""

    sea: SeaState = field(default_factory=SeaState)
    hull: Hull = field(default_factory=Hull)
    autopilot: Autopilot = field(default_factory=Autopilot)
    n_runs: int = 8  # P
    total_duration_s: float = 3323.0  # P, all runs together
    rate_hz: float = GENERATOR_RATE_HZ  # P
    seed: int = 5415  # A
    noise: tuple[SensorNoise, ...] = ()  # sensors' noise per channel; none in the paper's (A)

    @property
    def samples_per_run(self) -> int:
        """Samples in each run: round(total_duration_s / n_runs * rate_hz)."""
        return int(round(self.total_duration_s / self.n_runs * self.rate_hz))


def natural_roll_period_s(hull: Hull) -> float:
    """Undamped roll period 2 pi sqrt((Ixx + A44) / (rho g V GM)) in seconds."""
    return 2.0 * math.pi * math.sqrt(hull.roll_inertia / hull.roll_stiffness)


def encounter_frequency(
    omega: np.ndarray, speed_m_s: float, heading_deg: float | np.ndarray
) -> np.ndarray:
    """Signed deep-water encounter frequency omega - k U cos(mu), rad/s.

    Args:
        omega: Absolute wave frequencies in rad/s.
        speed_m_s: Ship speed.
        heading_deg: Relative wave direction, 0 following, 180 head seas: one for all, or
            one per frequency (a short-crested sea's components).

    Returns:
        Encounter frequencies, negative for waves the ship overtakes.
    """
    omega = np.asarray(omega, dtype=float)
    if np.ndim(heading_deg) == 0:
        cos_mu = math.cos(math.radians(float(heading_deg)))
    else:
        cos_mu = np.cos(np.radians(heading_deg))
    return omega - omega**2 / GRAVITY * speed_m_s * cos_mu


def _jonswap(omega: np.ndarray, sea: SeaState) -> np.ndarray:
    wp = 2.0 * math.pi / sea.tp_s
    sigma = np.where(omega <= wp, 0.07, 0.09)
    peak = sea.gamma ** np.exp(-((omega - wp) ** 2) / (2.0 * sigma**2 * wp**2))
    return (
        (1 - 0.287 * math.log(sea.gamma))
        * 5
        / 16
        * sea.hs_m**2
        * wp**4
        * omega**-5.0
        * np.exp(-1.25 * (wp / omega) ** 4)
        * peak
    )


def _sinc(x: np.ndarray) -> np.ndarray:
    return np.sinc(x / math.pi)


def _slope_avg(x: np.ndarray) -> np.ndarray:
    """3 (sin x - x cos x) / x^3, the length-averaged slope of a box (-> 1 for x -> 0)."""
    xs = np.where(np.abs(x) < 1e-3, 1.0, x)
    return np.where(
        np.abs(x) < 1e-3, 1.0 - x**2 / 10.0, 3.0 * (np.sin(xs) - xs * np.cos(xs)) / xs**3
    )


@dataclass(frozen=True)
class WaveComponents:
    """The sea of one run: each component's frequency (rad/s), amplitude (m), phase (rad) and
    relative direction (deg; one for all in a long-crested sea)."""

    omega: np.ndarray
    amplitude: np.ndarray
    phase: np.ndarray
    heading_deg: float | np.ndarray


def spreading_offsets(s: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` directions (rad, about the mean) drawn from the cos-2s spreading function
    D(theta) ~ cos^(2s)(theta / 2), |theta| < pi: one per equal-probability stratum, jittered
    inside it, in random order (so every run covers the spread, and no frequency band gets
    one side of it). Its mean cosine is s / (s + 1)."""
    width = min(math.pi, 12.0 * math.sqrt(2.0 / s))  # beyond it the density is < 1e-30
    theta = np.linspace(-width, width, 8193)
    log_density = 2.0 * s * np.log(np.maximum(np.cos(theta / 2.0), 1e-300))
    density = np.exp(log_density - log_density.max())
    cdf = np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2.0)])
    quantiles = (rng.permutation(n) + rng.uniform(0.0, 1.0, n)) / n
    return np.interp(quantiles * cdf[-1], cdf, theta)


def wave_components(config: SurrogateConfig, run_index: int) -> WaveComponents:
    """The components of run ``run_index``: frequencies and phases from
    SeedSequence([seed, run_index]), and in a short-crested sea the directions from a stream of
    their own, [seed, run_index, 1], so that a long-crested run's draws never move."""
    sea = config.sea
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, run_index]))
    edges = np.linspace(sea.omega_min, sea.omega_max, sea.n_components + 1)
    d_omega = np.diff(edges)
    omega = edges[:-1] + rng.uniform(0.0, 1.0, sea.n_components) * d_omega
    phase = rng.uniform(0.0, 2.0 * math.pi, sea.n_components)
    amp = np.sqrt(2.0 * _jonswap(omega, sea) * d_omega)
    amp *= sea.hs_m / (4.0 * math.sqrt(0.5 * np.sum(amp**2)))  # exact Hs for this sample
    heading: float | np.ndarray = sea.heading_deg
    if sea.spreading_s is not None:
        directions = np.random.default_rng(np.random.SeedSequence([config.seed, run_index, 1]))
        offsets = spreading_offsets(sea.spreading_s, sea.n_components, directions)
        heading = sea.heading_deg + np.degrees(offsets)
    return WaveComponents(omega, amp, phase, heading)


def _wave_loads(config: SurrogateConfig, waves: WaveComponents, t: np.ndarray) -> np.ndarray:
    """Wave probe, 6 wave loads, 2 probe elevations, orbital sway velocity: (n_steps, 10).
    In a short-crested sea each component's loads, phases at the probes and encounter
    frequency follow its own direction."""
    sea, hull = config.sea, config.hull
    omega, amp, phase = waves.omega, waves.amplitude, waves.phase
    k = omega**2 / GRAVITY
    if np.ndim(waves.heading_deg) == 0:
        mu = math.radians(float(waves.heading_deg))
        cmu, smu = math.cos(mu), math.sin(mu)
    else:
        cmu, smu = np.cos(np.radians(waves.heading_deg)), np.sin(np.radians(waves.heading_deg))
    omega_e = encounter_frequency(omega, hull.speed_m_s, waves.heading_deg)
    x = k * hull.lpp_m * cmu / 2.0
    rgv = hull.rho * GRAVITY * hull.volume_m3
    draft, m = hull.draft_m, hull.mass_kg
    a22 = -hull.clarke()["Yvd"]
    area = hull.cwp * hull.lpp_m * hull.beam_m
    c55 = hull.rho * GRAVITY * hull.cil * hull.beam_m * hull.lpp_m**3 / 12.0
    sway0 = -1j * rgv * k * smu * np.exp(-k * draft / 2) * (1.0 + a22 / m)

    def at(px: float, py: float) -> np.ndarray:
        return np.exp(1j * k * (px * cmu + py * smu))

    coef = (
        np.stack(
            [
                at(sea.probe_x_m, sea.probe_y_m),
                -1j * rgv * k * cmu * np.exp(-k * draft / 2) * _sinc(x) * hull.surge_force_factor,
                sway0 * _sinc(x),
                hull.rho * GRAVITY * area * np.exp(-k * draft) * _sinc(x),
                1j
                * hull.roll_stiffness
                * k
                * smu
                * np.exp(-k * draft / 2)
                * _sinc(x)
                * hull.roll_slope_factor,
                -1j * c55 * k * cmu * np.exp(-k * draft) * _slope_avg(x),
                1j * sway0 * hull.lpp_m * x / 6.0 * _slope_avg(x) * hull.yaw_moment_factor,
                at(hull.ip3_xyz_m[0], hull.ip3_xyz_m[1]),
                at(hull.ip5_xyz_m[0], hull.ip5_xyz_m[1]),
                omega * smu * np.exp(-k * draft / 2) * _sinc(x),
            ],
            axis=1,
        )
        * amp[:, None]
    )
    out = np.empty((t.size, coef.shape[1]))
    for start in range(0, t.size, _CHUNK):
        tc = t[start : start + _CHUNK, None]
        out[start : start + _CHUNK] = (np.exp(1j * (phase - omega_e * tc)) @ coef).real
    return out


def simulate_run(config: SurrogateConfig, run_index: int) -> np.ndarray:
    """Integrate one run.

    Args:
        config: Surrogate definition.
        run_index: Which run; with ``config.seed`` it fixes the random wave phases.

    Returns:
        ``(samples_per_run, 10)`` float64 in the order of ``VARIABLES`` at ``config.rate_hz``.

    One long function on purpose: the time loop is the numerical kernel, and its state
    (velocities, angles, the servo and the autopilot) stays in local variables, which is what
    makes the pure-Python loop fast enough; split into helpers it would pass a dozen of them.
    """
    hull, ap = config.hull, config.autopilot
    n, dt = config.samples_per_run, 1.0 / config.rate_hz
    t = np.arange(n) * dt
    loads = _wave_loads(config, wave_components(config, run_index), t)
    m, u0, lpp, g = hull.mass_kg, hull.speed_m_s, hull.lpp_m, GRAVITY
    d = hull.clarke()
    # per-unit-inertia coefficients keep the hot loop to one multiply per term
    area = hull.cwp * lpp * hull.beam_m
    i33 = m * (1 + hull.heave_added_mass_ratio)
    w3sq = hull.rho * g * area / i33
    c3 = 2 * hull.heave_zeta * math.sqrt(w3sq)
    i55 = m * (0.25 * lpp) ** 2 * (1 + hull.pitch_added_inertia_ratio)
    w5sq = hull.rho * g * hull.cil * hull.beam_m * lpp**3 / 12.0 / i55
    c5 = 2 * hull.pitch_zeta * math.sqrt(w5sq)
    i44, c44 = hull.roll_inertia, hull.roll_stiffness
    b1 = 2 * hull.roll_zeta * math.sqrt(c44 * i44) / i44
    b2, w4sq, soft = hull.roll_quadratic, c44 / i44, hull.gz_softening
    # invert the sway-yaw mass matrix once so the loop needs no solve
    iz = m * (hull.kzz_over_lpp * lpp) ** 2
    m11, m12, m21, m22 = m - d["Yvd"], -d["Yrd"], -d["Nvd"], iz - d["Nrd"]
    det = m11 * m22 - m12 * m21
    inv = (m22 / det, -m12 / det, -m21 / det, m11 / det)
    y_delta = (
        0.5
        * hull.rho
        * (hull.rudder_inflow_ratio * u0) ** 2
        * hull.n_rudders
        * hull.rudder_area_m2
        * hull.rudder_lift_slope
        * (1 + hull.rudder_hull_interaction)
    )
    x_r = hull.rudder_x_over_lpp * lpp
    z_cg = hull.kg_m - hull.draft_m  # CG height above the waterline
    z_r, z_h = -(z_cg + hull.rudder_depth_m), -(z_cg + hull.draft_m / 2)
    yv, yr, nv, nr, nphi, mu0 = d["Yv"], d["Yr"], d["Nv"], d["Nr"], d["Nphi"], m * u0
    i11 = m * (1 + hull.surge_added_mass_ratio)
    xu = -2.0 * hull.resistance_n / u0
    deg = math.pi / 180.0
    wash = 1.0 / ap.track_washout_s if ap.track_washout_s > 0 else 0.0
    kp, kd = ap.kp, ap.kd  # deg/deg == rad/rad
    dmax, rmax, tsv = ap.max_angle_deg * deg, ap.max_rate_deg_s * deg, ap.servo_time_s
    f1, f2, f3, f4, f5, f6 = (loads[:, j].tolist() for j in range(1, 7))
    vw = loads[:, 9].tolist()
    xs, ys, zs, phs, ths, pss, dls = ([0.0] * n for _ in range(7))
    x = u = y = v = z = w = ph = p = th = q = ps = r = dl = 0.0
    # scalar loop on Python floats: ~20x faster than numpy scalars for 7 coupled DOFs
    for i in range(n):
        xs[i], ys[i], zs[i], phs[i], ths[i], pss[i], dls[i] = x, y, z, ph, th, ps, dl
        cmd = min(dmax, max(-dmax, -kp * ps - kd * r))
        dl += dt * min(rmax, max(-rmax, (cmd - dl) / tsv))
        yr_force = -y_delta * dl
        # drift derivatives see the velocity relative to the orbital flow: a ship that sways
        # with the water generates no lift (and no spurious roll moment from it)
        vr = v - vw[i]
        hull_y = yv * vr + yr * r  # acts at half draft
        fy = hull_y - mu0 * r + yr_force + f2[i]
        fn = nv * vr + nr * r + nphi * ph + x_r * yr_force + f6[i]
        v += dt * (inv[0] * fy + inv[1] * fn)
        r += dt * (inv[2] * fy + inv[3] * fn)
        k4 = f4[i] - z_r * yr_force - z_h * hull_y
        p += dt * (k4 / i44 - b1 * p - b2 * p * abs(p) - w4sq * ph * (1 - soft * ph * ph))
        w += dt * (f3[i] / i33 - c3 * w - w3sq * z)
        q += dt * (f5[i] / i55 - c5 * q - w5sq * th)
        u += dt * (f1[i] + xu * u) / i11
        ph += dt * p
        z += dt * w
        th += dt * q
        ps += dt * r
        x += dt * (u - x * wash)
        y += dt * (u0 * ps + v - y * wash)
    out = np.empty((n, len(VARIABLES)))
    out[:, 0] = loads[:, 0]
    out[:, 1], out[:, 2], out[:, 3] = xs, ys, zs
    out[:, 4], out[:, 5], out[:, 6], out[:, 7] = phs, ths, pss, dls
    out[:, 4:8] /= deg
    for col, (px, py, pz), ch in ((8, hull.ip3_xyz_m, 7), (9, hull.ip5_xyz_m, 8)):
        zp = pz + out[:, 3] + py * out[:, 4] * deg - px * out[:, 5] * deg
        out[:, col] = np.maximum(0.0, loads[:, ch] - zp)
    return add_sensor_noise(out, config, run_index) if config.noise else out


def add_sensor_noise(true: np.ndarray, config: SurrogateConfig, run_index: int) -> np.ndarray:
    """What the sensors record: the true signals plus each channel's white noise and slow
    drift, drawn from a stream of their own ([seed, run_index, 2]). An immersion probe reads
    zero while it is dry and never below zero."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(np.random.SeedSequence([config.seed, run_index, 2]))
    recorded = true.copy()
    for sensor in config.noise:
        j = VARIABLES.index(sensor.variable)
        noise = sensor.white * rng.standard_normal(len(true))
        if sensor.drift > 0:
            a = math.exp(-1.0 / (config.rate_hz * sensor.drift_time_s))
            shocks = sensor.drift * math.sqrt(1 - a * a) * rng.standard_normal(len(true))
            shocks[0] = sensor.drift * rng.standard_normal()  # start in the stationary state
            noise += lfilter([1.0], [1.0, -a], shocks)
        if sensor.variable in ("ip3", "ip5"):
            wet = true[:, j] > 0
            recorded[:, j] = np.where(wet, np.maximum(true[:, j] + noise, 0.0), 0.0)
        else:
            recorded[:, j] += noise
    return recorded


#: Where generated seas are cached unless :func:`use_cache_folder` says otherwise (the CLI
#: does, from ``$HPO_NOWCAST_CACHE``; the library reads no environment variable).
DEFAULT_CACHE = Path.home() / ".cache" / "hpo-nowcast"
_cache_folder: Path | None = None


def use_cache_folder(folder: Path | str | None) -> None:
    """Cache generated seas in ``folder`` from now on in this process (None: the default);
    spawned workers inherit it (:mod:`hpo_nowcast.study.processes`)."""
    global _cache_folder
    _cache_folder = None if folder is None else Path(folder)


def cache_folder() -> Path:
    """The folder generated seas are cached in."""
    return DEFAULT_CACHE if _cache_folder is None else _cache_folder


def config_hash(config: SurrogateConfig) -> str:
    """sha256 of the config (as JSON) and SURROGATE_VERSION, hex."""
    fields = dataclasses.asdict(config)
    if not fields["noise"]:
        del fields["noise"]  # fields added at their defaults keep the cache's name
    if fields["sea"]["spreading_s"] is None:
        del fields["sea"]["spreading_s"]
    blob = json.dumps({"config": fields, "version": SURROGATE_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def generate(
    config: SurrogateConfig = SurrogateConfig(),  # noqa: B008 - frozen, immutable
    cache_dir: Path | None = None,
) -> list[np.ndarray]:
    """All runs of the surrogate, served from / written to an ``.npz`` cache.

    Args:
        config: Surrogate definition.
        cache_dir: Cache folder; default :func:`cache_folder`.

    Returns:
        ``config.n_runs`` arrays of shape ``(samples_per_run, 10)``.
    """
    folder = Path(cache_dir) if cache_dir is not None else cache_folder()
    path = folder / f"surrogate_v{SURROGATE_VERSION}_{config_hash(config)[:16]}.npz"
    if path.exists():
        try:
            with np.load(path) as data:
                runs = [data[f"run_{i}"] for i in range(config.n_runs)]
            _logger.info("surrogate cache hit: %s", path)
            return runs
        except (OSError, KeyError, ValueError) as exc:  # corrupt or foreign: regenerate
            _logger.warning("ignoring unreadable surrogate cache %s: %s", path, exc)
    _logger.info("generating %d surrogate runs -> %s", config.n_runs, path)
    runs = [simulate_run(config, i) for i in range(config.n_runs)]

    def write(temporary: Path) -> None:
        with temporary.open("wb") as file:  # a file object: np.savez adds no suffix
            np.savez(file, **{f"run_{i}": run for i, run in enumerate(runs)})

    replace_atomically(path, write)
    return runs


def statistics_table(runs: list[np.ndarray], rate_hz: float) -> pandas.DataFrame:
    """Per-variable statistics over all runs.

    Args:
        runs: Arrays ``(n, 10)`` in ``VARIABLES`` order.
        rate_hz: Sample rate of ``runs``.

    Returns:
        DataFrame indexed by variable: unit, mean, std, min, max, dominant_period_s (peak of the
        run-averaged Welch spectrum, linear detrend), wet_fraction (ip3/ip5), and for the rudder
        rate_limited_fraction and saturated_fraction (within 1 % of the limits).
    """
    import pandas as pd
    from scipy.signal import welch

    allv = np.concatenate(runs)
    nper = min(min(len(r_) for r_ in runs), 1 << int(math.log2(max(rate_hz, 1.0) * 250.0)))
    rows = []
    for j, name in enumerate(VARIABLES):
        f, pxx = welch(
            np.stack([r_[:, j] for r_ in runs]), fs=rate_hz, nperseg=nper, detrend="linear", axis=-1
        )
        psd = pxx.mean(axis=0)
        peak = int(np.argmax(psd[1:])) + 1
        col = allv[:, j]
        row = {
            "variable": name,
            "unit": UNITS[name],
            "mean": col.mean(),
            "std": col.std(),
            "min": col.min(),
            "max": col.max(),
            "dominant_period_s": 1.0 / f[peak],
            "wet_fraction": float(np.mean(col > 0)) if name in ("ip3", "ip5") else np.nan,
            "rate_limited_fraction": np.nan,
            "saturated_fraction": np.nan,
        }
        if name == "rudder":
            rate = np.concatenate([np.abs(np.diff(r_[:, j])) * rate_hz for r_ in runs])
            rows_sat = np.abs(col) >= 0.99 * Autopilot().max_angle_deg
            row["rate_limited_fraction"] = float(np.mean(rate >= 0.99 * Autopilot().max_rate_deg_s))
            row["saturated_fraction"] = float(np.mean(rows_sat))
        rows.append(row)
    return pd.DataFrame(rows).set_index("variable")


def parameter_table() -> pandas.DataFrame:
    """Every parameter of the default surrogate: its group, name, value and the note its
    definition carries (H: the 5415M particulars, P: the seed paper, A: assumed or tuned
    here). Read from the dataclasses' own source, so the docs' table is the code's."""
    import inspect
    import io
    import tokenize

    import pandas as pd

    rows = []
    default = SurrogateConfig()
    groups = {
        "sea": (SeaState, default.sea),
        "hull": (Hull, default.hull),
        "autopilot": (Autopilot, default.autopilot),
        "run": (SurrogateConfig, default),
    }
    for group, (cls, instance) in groups.items():
        notes: dict[str, str] = {}
        source = inspect.getsource(cls)
        line_names = {}
        for number, line in enumerate(source.splitlines(), start=1):
            name = line.strip().split(":", 1)[0]
            if line.startswith("    ") and not line.startswith("     ") and name.isidentifier():
                line_names[number] = name
        for token in tokenize.generate_tokens(io.StringIO(source).readline):
            if token.type == tokenize.COMMENT and token.start[0] in line_names:
                notes[line_names[token.start[0]]] = token.string.lstrip("# ").strip()
        for item in dataclasses.fields(cls):
            value = getattr(instance, item.name)
            if dataclasses.is_dataclass(value):
                continue  # a group of its own
            rows.append(
                {
                    "group": group,
                    "parameter": item.name,
                    "value": value,
                    "note": notes.get(item.name, ""),
                }
            )
    return pd.DataFrame(rows)
