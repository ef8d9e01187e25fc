//! The plant: 6-DOF rigid body, motors, aerodynamics, contact, room and sensors.
//!
//! Deterministic: the same profile, options and PWM sequence give bit-identical output.

use crate::air::Air;
use crate::battery::Battery;
use crate::feet::Feet;
use crate::floor::Floor;
use crate::profile::{Profile, GRAVITY};
use crate::spread::Imperfections;
use ipc_types::*;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// RK4 substeps per base tick: 2 kHz integration, as the reference asks ("fixed-step RK4 at
/// 2 kHz or more"). Measured against 16× finer steps
/// (`tests::integration_error_of_the_default_substeps`): over 1.5 s of an open-loop manoeuvre at
/// up to 1.8 rad/s with the rotors lagging their commands, position within 2e-12 m and attitude
/// within 5e-12 rad (2 substeps, 1 kHz: 3e-11 m, 9e-11 rad).
pub const SUBSTEPS: usize = 4;
/// IMU samples per base tick (1 kHz), taken at the end of every `substeps / IMU_PER_TICK` substeps.
pub const IMU_PER_TICK: usize = 2;

/// What holds the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Rig {
    /// Free flight in the room.
    #[default]
    Free,
    /// Clamped on a motor stand; a tachometer reads each rotor's speed.
    Stand,
    /// Hinged about body x, hanging sideways (body y up): thrust tilts it against gravity.
    Pendulum,
}

impl std::str::FromStr for Rig {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "free" => Ok(Rig::Free),
            "stand" => Ok(Rig::Stand),
            "pendulum" => Ok(Rig::Pendulum),
            _ => Err(format!("unknown rig `{s}` (free, stand, pendulum)")),
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct PlantOptions {
    pub seed: u64,
    /// Off: the ideal world on the vehicle's own physics. No random process (sensor noise,
    /// rotor jitter, gyro bias), no air, no imperfection of the vehicle (offsets, spread,
    /// imbalance, misalignment) and no sensor fault; the rigid body, the motors and the battery
    /// stay.
    pub noise: bool,
    pub rig: Rig,
}

impl Default for PlantOptions {
    fn default() -> Self {
        PlantOptions {
            seed: 1,
            noise: true,
            rig: Rig::Free,
        }
    }
}

/// Everything the plant emits for one tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct Frame {
    pub imu: RawImu,
    pub range: Option<Range>,
    pub flow: Option<Flow>,
    pub truth: Truth,
    pub tacho: Option<Tachometer>,
    pub battery: Option<BatteryMsg>,
}

/// The battery voltage message (named apart from the plant's [`Battery`] model).
pub type BatteryMsg = ipc_types::Battery;

#[derive(Debug, Clone, Copy)]
pub(crate) struct Body {
    pub(crate) p: Vector3<f64>,
    pub(crate) v: Vector3<f64>,
    pub(crate) q: UnitQuaternion<f64>,
    pub(crate) w: Vector3<f64>,
}

/// Rotor thrusts and the body torque they make.
#[derive(Debug, Clone, Copy)]
struct Rotors {
    t: [f64; 4],
    torque: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Deriv {
    dp: Vector3<f64>,
    dv: Vector3<f64>,
    dq: Quaternion<f64>,
    dw: Vector3<f64>,
}

/// The simulated world.
pub struct Plant {
    pub profile: Profile,
    /// RK4 substeps per tick (a multiple of [`IMU_PER_TICK`]).
    substeps: usize,
    /// exp(−t/τ) of each rotor's lag for t = half and whole substep, τ = (up, down): constants
    /// of the vehicle, computed once (not 8 `exp` calls per substep).
    lag: [[[f64; 2]; 2]; 4],
    /// κ per rotor, N/(rad/s)².
    kappa: [f64; 4],
    /// Whether any rotor's lag has a quadratic term (`motor.lag_quadratic`).
    lag_quad: bool,
    /// This tick's rotor-speed commands, rad/s, and each rotor's lag rates for the direction it
    /// moves in this tick: (1/τ, b) of dΩ/dt = (c − Ω)/τ + b·(c² − Ω²).
    cmd: [f64; 4],
    lag_rates: [(f64, f64); 4],
    /// The exact quadratic lag's factors for half and whole a substep this tick, per rotor:
    /// (λ, expm1(λt)/λ) with λ = 1/τ + 2bc ([`Plant::omega_at`]).
    quad_tick: [[(f64, f64); 2]; 4],
    /// The rotors' positions (hubs) in body axes, m.
    hubs: [Vector3<f64>; 4],
    /// Torque per newton of total thrust from the centre-of-mass offset (None: no offset).
    com_torque: Option<Vector3<f64>>,
    /// The feet on the floor (None: the rigid floor, or a rig).
    feet: Option<Feet>,
    /// The vehicle's imperfections as drawn (fixed for the run).
    pub(crate) imp: Imperfections,
    /// The room's air (None: still) and its velocity over the current tick, world frame.
    air: Option<Air>,
    pub(crate) wind: Vector3<f64>,
    pub(crate) battery: Battery,
    pub(crate) floor: Option<Floor>,
    /// Random streams of the sensor faults and the battery sensor ([`crate::streams`]).
    pub(crate) flow_rng: ChaCha8Rng,
    pub(crate) range_rng: ChaCha8Rng,
    pub(crate) battery_rng: ChaCha8Rng,
    /// Each rotor's angle (for the propeller-imbalance tones), rad.
    pub(crate) rotor_angle: [f64; 4],
    /// Whether a propeller is imbalanced (its rotor's angle is then followed).
    pub(crate) imbalanced: bool,
    /// exp(−dt/τ) of the gyro-bias Gauss–Markov walk per IMU sample.
    pub(crate) gyro_decay: f64,
    /// Constants of the IMU noise, computed once: per axis, the variance of one sample's white
    /// noise is `a + b·s̄²` (s̄ the mean of (Ω_r/Ω_hover)²), for the gyro and the accelerometer;
    /// and the σ of the gyro walk's step.
    pub(crate) gyro_var: [(f64, f64); 3],
    pub(crate) accel_var: [(f64, f64); 3],
    pub(crate) walk_sigma: f64,
    pub(crate) opts: PlantOptions,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) tick: u64,
    pub(crate) body: Body,
    /// The derivative taken for the IMU at the end of a substep, with the rotor thrusts: valid
    /// for the current state (`body`, `omega`), cleared whenever either changes. The next
    /// substep's first RK4 stage and the frame's rotor thrusts are at that state and reuse it
    /// (2 of the 18 derivatives a tick). (It was keyed by the state's 17 values, compared 7
    /// times a tick: 2.6 % of the harness's instructions.)
    last_deriv: Option<([f64; 4], Deriv)>,
    /// Tests: take every derivative afresh (the cache must not change a bit of the flight).
    #[cfg(test)]
    pub(crate) no_deriv_cache: bool,
    /// Pendulum deflection β and rate (pendulum rig only).
    beta: f64,
    beta_dot: f64,
    pub(crate) omega: [f64; 4],
    pub(crate) mean_rotor_angle: f64,
    pub(crate) on_ground: bool,
    ended: bool,
    pub(crate) events: u64,
    pub(crate) impact_speed: f64,
    /// Turn-on offset of the gyro (constant for the run).
    pub(crate) gyro_bias: Vector3<f64>,
    /// Slow Gauss–Markov walk on top of it (starts at zero).
    pub(crate) gyro_walk: Vector3<f64>,
    pub(crate) flow_acc: [f64; 2],
    pub(crate) flow_frac: [f64; 2],
    pub(crate) flow_ticks: u64,
    pub(crate) imu_acc: ([f64; 3], [f64; 3], usize),
    jinv: Matrix3<f64>,
    j: Matrix3<f64>,
    /// (J, J⁻¹) as diagonals when the inertia has no products of inertia.
    j_diag: Option<(Vector3<f64>, Vector3<f64>)>,
    /// (K_xy, K_z − K_xy) when the rotor drag K is the same along body x and y (every profile
    /// here, and the reference's): the derivative's shortcut for the drag in world axes.
    drag_axisym: Option<(f64, f64)>,
    pub(crate) tone_amp: [f64; 3],
    omega_mid: f64,
    /// 1 / (omega_max − omega_mid), for the high-throttle thrust loss.
    inv_span: f64,
    /// 1 / mass.
    inv_mass: f64,
    pub(crate) last_frame: Frame,
    pub clamped_pwm: u64,
}

/// The rotation (body → world) of a quaternion of any non-zero length, `q/|q|`, without the
/// square root: R = I + s·[…] with s = 2/|q|² (for a unit quaternion, nalgebra's formula).
pub(crate) fn rotation_of(q: &Quaternion<f64>) -> Matrix3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    let s = 2.0 / (w * w + x * x + y * y + z * z);
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let (xy, xz, yz) = (x * y, x * z, y * z);
    let (wx, wy, wz) = (w * x, w * y, w * z);
    Matrix3::new(
        1.0 - s * (yy + zz),
        s * (xy - wz),
        s * (xz + wy),
        s * (xy + wz),
        1.0 - s * (xx + zz),
        s * (yz - wx),
        s * (xz - wy),
        s * (yz + wx),
        1.0 - s * (xx + yy),
    )
}

/// `q / |q|`. A substep's result is off unit length by rounding only (RK4's own drift of the
/// norm is O((h·ω)⁶)), and for |q|² = 1 + e with |e| < 1e-6, 1/|q| = 1 − e/2 + 3e²/8 − 5e³/16 …
/// is exact to rounding without the cubic term (< 4e-19): no square root and division, which
/// the attitude's chain waited on every substep (~8 % of the plant's time). Otherwise (a state
/// set from outside) the exact formula.
pub(crate) fn normalized(q: Quaternion<f64>) -> UnitQuaternion<f64> {
    let e = q.norm_squared() - 1.0;
    let r = if e.abs() < 1e-6 {
        1.0 - e * (0.5 - 0.375 * e)
    } else {
        1.0 / (1.0 + e).sqrt()
    };
    UnitQuaternion::new_unchecked(q * r)
}

/// The world z component of the body z axis (cosine of the tilt): R₃₃ = 1 − 2(x² + y²).
pub(crate) fn up_z(q: &UnitQuaternion<f64>) -> f64 {
    1.0 - 2.0 * (q.i * q.i + q.j * q.j)
}

pub(crate) fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

pub(crate) fn m3(a: [[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_row_slice(&[
        a[0][0], a[0][1], a[0][2], a[1][0], a[1][1], a[1][2], a[2][0], a[2][1], a[2][2],
    ])
}

/// ZYX Euler angles (roll, pitch, yaw) of a body→world rotation: nalgebra's
/// `euler_angles` (same branches, same angles to rounding), from the quaternion's entries of
/// the rotation matrix without building it, and without its `cos(pitch)` and four divisions
/// (they scale both arguments of each `atan2` by the same positive number). Every tick's truth
/// carries them: 2.5 % of the harness's instructions went here.
pub fn euler_of(q: &UnitQuaternion<f64>) -> [f64; 3] {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    let r20 = 2.0 * (x * z - w * y);
    if r20.abs() < 1.0 {
        let roll = (2.0 * (y * z + w * x)).atan2(1.0 - 2.0 * (x * x + y * y));
        let yaw = (2.0 * (x * y + w * z)).atan2(1.0 - 2.0 * (y * y + z * z));
        [roll, -r20.asin(), yaw]
    } else {
        // gimbal lock: pitch ±90°, the roll takes the whole heading (nalgebra's convention)
        let (r01, r02) = (2.0 * (x * y - w * z), 2.0 * (x * z + w * y));
        if r20 <= -1.0 {
            [r01.atan2(r02), std::f64::consts::FRAC_PI_2, 0.0]
        } else {
            [-r01.atan2(-r02), -std::f64::consts::FRAC_PI_2, 0.0]
        }
    }
}

impl Plant {
    pub fn new(profile: Profile, opts: PlantOptions) -> Plant {
        Plant::with_substeps(profile, opts, SUBSTEPS)
    }

    /// A plant whose vehicle is the one of seed `vehicle` (its unit-to-unit spread) while its
    /// noise follows `opts.seed`: the rigs of an identification measure one vehicle over many
    /// fresh power-ups. [`Plant::new`] flies the vehicle of `opts.seed`.
    pub fn for_vehicle(profile: Profile, opts: PlantOptions, vehicle: u64) -> Plant {
        Plant::build(profile, opts, SUBSTEPS, vehicle)
    }

    /// A plant integrating with `substeps` RK4 steps per tick (a multiple of [`IMU_PER_TICK`]);
    /// [`Plant::new`] uses [`SUBSTEPS`]. For measuring the integration error.
    pub fn with_substeps(profile: Profile, opts: PlantOptions, substeps: usize) -> Plant {
        Plant::build(profile, opts, substeps, opts.seed)
    }

    fn build(profile: Profile, opts: PlantOptions, substeps: usize, vehicle: u64) -> Plant {
        assert!(
            substeps >= IMU_PER_TICK && substeps % IMU_PER_TICK == 0,
            "substeps must be a multiple of {IMU_PER_TICK}"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        let j = m3(profile.body.inertia);
        let inv_mass = 1.0 / profile.body.mass;
        let j_diag = (0..3)
            .all(|r| (0..3).all(|c| r == c || j[(r, c)] == 0.0))
            .then(|| {
                let d = j.diagonal();
                (d, d.map(|x| 1.0 / x))
            });
        let jinv = j.try_inverse().expect("inertia is invertible");
        let k = profile.aero.drag;
        let drag_axisym = (k[0] == k[1]).then_some((k[0], k[2] - k[0]));
        let imp = if opts.noise && opts.rig == Rig::Free {
            Imperfections::draw(&profile, vehicle)
        } else if opts.noise {
            // on a rig: the vehicle's spread of κ and τ is what the rig measures
            Imperfections {
                com: Vector3::zeros(),
                ..Imperfections::draw(&profile, vehicle)
            }
        } else {
            Imperfections::ideal(&profile)
        };
        let stream = |k: u64| {
            let mut r = ChaCha8Rng::seed_from_u64(opts.seed);
            r.set_stream(k);
            r
        };
        let room_min = profile.room.size[0].min(profile.room.size[1]);
        let air = (opts.noise && opts.rig == Rig::Free && profile.air.active())
            .then(|| Air::new(&profile.air, opts.seed, room_min));
        let floor = match (&profile.flow.floor, opts.noise) {
            (Some(f), true) => Some(Floor::parse(f).expect("the profile's floor was checked")),
            _ => None,
        };
        // a rig runs on the bench supply: the battery's nominal voltage, no drain
        let battery = if opts.rig == Rig::Free {
            Battery::new(&profile.battery)
        } else {
            Battery::new(&crate::battery::BatteryProfile {
                capacity_mah: 0.0,
                ..profile.battery.clone()
            })
        };
        let gyro_bias = if opts.noise {
            Vector3::from_fn(|_, _| gauss(&mut rng) * profile.imu.gyro_bias_sigma)
        } else {
            Vector3::zeros()
        };
        // Tonal vibration amplitude per axis so that, at hover, the tone carries
        // `vibration_tonal_share` of the vibration variance seen after the 2-sample mean.
        let imu = &profile.imu;
        // gyro vibration variance per axis at hover (motors on minus off)
        let gyro_vib2: [f64; 3] = std::array::from_fn(|i| {
            (imu.gyro_sigma_hover[i].powi(2) - imu.gyro_sigma_off.powi(2)).max(0.0)
        });
        let delta = ipc_types::TICK_S / IMU_PER_TICK as f64;
        let c2 = (imu.hover_rotor_speed * delta / 2.0).cos().powi(2);
        let tone_amp =
            gyro_vib2.map(|vib| (imu.vibration_tonal_share * vib / (2.0 * c2.max(0.05))).sqrt());
        let omega_mid = profile.omega_from_pwm(127.5);
        let omega_max = profile.omega_from_pwm(255.0);
        let r = &profile.room;
        let mut body = Body {
            p: v3(r.start),
            v: Vector3::zeros(),
            q: UnitQuaternion::from_euler_angles(0.0, 0.0, r.start_yaw),
            w: Vector3::zeros(),
        };
        if opts.rig != Rig::Free {
            body.p = Vector3::new(0.0, 0.0, 1.0);
        }
        let h = ipc_types::TICK_S / substeps as f64;
        let lag = imp
            .tau
            .map(|taus| taus.map(|tau| [(-(h / 2.0) / tau).exp(), (-h / tau).exp()]));
        let imbalanced = imp
            .imbalance_accel
            .iter()
            .chain(&imp.imbalance_gyro)
            .any(|a| *a > 0.0);
        let com_torque =
            (imp.com.x != 0.0 || imp.com.y != 0.0).then(|| imp.com_torque_per_newton());
        let gyro_decay =
            (-(ipc_types::TICK_S / IMU_PER_TICK as f64) / profile.imu.gyro_bias_tau).exp();
        // white noise per sample: √2·(σ_off·n₁ + σ_vib·s̄·n₂) with n₁, n₂ independent standard
        // normals, i.e. variance 2·(σ_off² + σ_vib²·s̄²), drawn as one normal (the √2: the
        // stack sees the mean of 2 samples); the gyro's σ_vib is the broadband share only
        let imu = &profile.imu;
        let gyro_var = gyro_vib2.map(|vib2| {
            (
                2.0 * imu.gyro_sigma_off.powi(2),
                2.0 * (1.0 - imu.vibration_tonal_share) * vib2,
            )
        });
        let accel_var = std::array::from_fn(|i| {
            let vib2 = (imu.accel_sigma_hover[i].powi(2) - imu.accel_sigma_off.powi(2)).max(0.0);
            (2.0 * imu.accel_sigma_off.powi(2), 2.0 * vib2)
        });
        let walk_sigma = imu.gyro_bias_walk * (ipc_types::TICK_S / IMU_PER_TICK as f64).sqrt();
        let l = profile.body.arm_length;
        let hubs = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
            .map(|(x, y)| Vector3::new(x * l, y * l, 0.0));
        let lag_quad = imp.lag_quadratic.iter().flatten().any(|b| *b > 0.0);
        let feet = match (&profile.contact.feet, opts.rig) {
            (Some(f), Rig::Free) => Some(Feet::new(f, profile.body.mass, l, imp.com)),
            _ => None,
        };
        let mut plant = Plant {
            profile,
            substeps,
            lag,
            kappa: imp.kappa,
            lag_quad,
            cmd: [0.0; 4],
            lag_rates: [(0.0, 0.0); 4],
            quad_tick: [[(0.0, 0.0); 2]; 4],
            hubs,
            com_torque,
            feet,
            imp,
            air,
            wind: Vector3::zeros(),
            battery,
            floor,
            flow_rng: stream(crate::streams::FLOW_FAULTS),
            range_rng: stream(crate::streams::RANGE_FAULTS),
            battery_rng: stream(crate::streams::BATTERY_SENSOR),
            rotor_angle: [0.0; 4],
            imbalanced,
            gyro_decay,
            gyro_var,
            accel_var,
            walk_sigma,
            opts,
            rng,
            tick: 0,
            body,
            last_deriv: None,
            #[cfg(test)]
            no_deriv_cache: false,
            beta: 0.0,
            beta_dot: 0.0,
            omega: [0.0; 4],
            mean_rotor_angle: 0.0,
            on_ground: opts.rig == Rig::Free,
            ended: false,
            events: 0,
            impact_speed: 0.0,
            gyro_bias,
            gyro_walk: Vector3::zeros(),
            flow_acc: [0.0; 2],
            flow_frac: [0.0; 2],
            flow_ticks: 0,
            imu_acc: ([0.0; 3], [0.0; 3], 0),
            jinv,
            j,
            j_diag,
            drag_axisym,
            tone_amp,
            omega_mid,
            inv_span: 1.0 / (omega_max - omega_mid),
            inv_mass,
            last_frame: Frame::default(),
            clamped_pwm: 0,
        };
        if opts.rig == Rig::Pendulum {
            plant.body.q = plant.pendulum_attitude();
        }
        plant.sample_imu();
        plant.make_frame();
        plant
    }

    /// Tests: the general 3×3 inertia path even for a diagonal inertia.
    #[cfg(test)]
    pub(crate) fn use_general_inertia(&mut self) {
        self.j_diag = None;
        self.last_deriv = None;
    }

    /// Tests: the body's acceleration and angular acceleration at the current state, rotor
    /// speeds and this tick's command (`cmd`, rad/s per rotor).
    #[cfg(test)]
    pub(crate) fn accelerations(
        &mut self,
        w: [f64; 3],
        cmd: [f64; 4],
    ) -> (Vector3<f64>, Vector3<f64>) {
        self.body.w = v3(w);
        self.last_deriv = None;
        self.set_command(&cmd);
        let d = self.deriv(&self.body, &self.omega);
        (d.dv, d.dw)
    }

    /// Tests: the general drag path even for a drag that is the same along body x and y.
    #[cfg(test)]
    pub(crate) fn use_general_drag(&mut self) {
        self.drag_axisym = None;
        self.last_deriv = None;
    }

    pub fn tick(&self) -> u64 {
        self.tick
    }
    pub fn ended(&self) -> bool {
        self.ended
    }
    /// The frame of the current tick.
    pub fn frame(&self) -> &Frame {
        &self.last_frame
    }
    pub fn options(&self) -> PlantOptions {
        self.opts
    }

    /// Puts the vehicle in flight at a given state (tests and scripted experiments).
    pub fn place(
        &mut self,
        position: [f64; 3],
        velocity: [f64; 3],
        euler: [f64; 3],
        omega: [f64; 4],
    ) {
        self.body = Body {
            p: v3(position),
            v: v3(velocity),
            q: UnitQuaternion::from_euler_angles(euler[0], euler[1], euler[2]),
            w: Vector3::zeros(),
        };
        self.omega = omega;
        self.last_deriv = None;
        self.on_ground = self.opts.rig == Rig::Free && position[2] <= 0.0;
        self.make_frame();
    }

    /// Rotor speed that holds the weight with all four rotors equal (out of ground effect).
    pub fn hover_omega(&self) -> f64 {
        (self.profile.body.mass * GRAVITY / (4.0 * self.profile.motor.kappa)).sqrt()
    }

    /// The PWM that commands rotor speed `omega` (true map; for tests, never for the stack).
    pub fn true_pwm_for(&self, omega: f64) -> f64 {
        self.profile.motor.pwm_offset + self.profile.motor.pwm_slope * omega
    }

    fn pendulum_attitude(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2 - self.beta, 0.0, 0.0)
    }

    /// The battery's terminal voltage now, V.
    pub fn battery_volts(&self) -> f64 {
        self.battery.volts()
    }
    /// The battery's state of charge (below 0 once flat).
    pub fn battery_soc(&self) -> f64 {
        self.battery.soc()
    }
    /// The air velocity of the current tick (world frame), m/s.
    pub fn wind(&self) -> [f64; 3] {
        self.wind.into()
    }
    /// A steady wind in place of the still air of a plant without its air model (noise off, or
    /// a profile without `[air]`), world frame, m/s: scripted experiments and the peer test.
    /// A plant with its air model overwrites it every tick.
    pub fn set_steady_wind(&mut self, wind: [f64; 3]) {
        self.wind = v3(wind);
        self.last_deriv = None;
    }
    /// The vehicle's imperfections as drawn for this run.
    pub fn imperfections(&self) -> &Imperfections {
        &self.imp
    }

    /// Ground-effect thrust gain at a height (the same for every rotor).
    fn ground_effect(&self, height: f64) -> f64 {
        let a = &self.profile.aero;
        let h = (height + a.rotor_height).max(a.rotor_radius);
        if h < a.ground_effect_height {
            let f = |h: f64| (a.rotor_radius / (4.0 * h)).powi(2);
            (a.ground_effect_coeff * (f(h) - f(a.ground_effect_height))).min(a.ground_effect_max)
        } else {
            0.0
        }
    }

    fn rotor_thrust(&self, i: usize, omega: f64, ge: f64) -> f64 {
        let m = &self.profile.motor;
        let s = ((omega - self.omega_mid) * self.inv_span).clamp(0.0, 1.0);
        let loss = 1.0 - m.high_throttle_thrust_loss * s;
        self.kappa[i] * omega * omega * loss * (1.0 + ge)
    }

    /// Rotor thrusts, body force and body torque for a state and rotor speeds.
    fn forces(&self, b: &Body, om: &[f64; 4]) -> ([f64; 4], Vector3<f64>, Vector3<f64>) {
        let r = self.rotor_forces(om, self.ge_at(b));
        self.forces_body(&b.q.inverse_transform_vector(&(b.v - self.wind)), om, &r)
    }

    /// The ground-effect gain at a state.
    fn ge_at(&self, b: &Body) -> f64 {
        let h = if self.opts.rig == Rig::Free {
            b.p.z
        } else {
            10.0
        };
        self.ground_effect(h)
    }

    /// Rotor thrusts and the body torque they make, at rotor speeds `om` and ground-effect gain
    /// `ge` (RK4's 2nd and 3rd stages share them when `ge` is the same, e.g. 0 out of ground
    /// effect).
    #[inline(always)]
    fn rotor_forces(&self, om: &[f64; 4], ge: f64) -> Rotors {
        let t: [f64; 4] = std::array::from_fn(|i| self.rotor_thrust(i, om[i], ge));
        let l = self.profile.body.arm_length;
        let k = self.profile.body.yaw_torque_ratio;
        let mut torque = Vector3::new(
            l * (t[0] - t[1] - t[2] + t[3]),
            l * (-t[0] - t[1] + t[2] + t[3]),
            k * (t[0] - t[1] + t[2] - t[3]),
        );
        if self.profile.aero.yaw_torque_from_speed {
            // a rotor's drag torque follows its speed, not its thrust's ground-effect gain
            let q: [f64; 4] = std::array::from_fn(|i| self.kappa[i] * om[i] * om[i]);
            torque.z = k * (q[0] - q[1] + q[2] - q[3]);
        }
        if let Some(c) = &self.com_torque {
            torque += c * t.iter().sum::<f64>();
        }
        Rotors { t, torque }
    }

    /// Rotor thrusts, body force and body torque for the velocity in the body frame, the rotor
    /// speeds and their rotor forces.
    fn forces_body(
        &self,
        v_body: &Vector3<f64>,
        om: &[f64; 4],
        r: &Rotors,
    ) -> ([f64; 4], Vector3<f64>, Vector3<f64>) {
        let (t, torque) = (r.t, r.torque);
        let sum_om: f64 = om.iter().sum();
        let drag = -v3(self.profile.aero.drag).component_mul(&v_body) * sum_om;
        let force = Vector3::new(0.0, 0.0, t.iter().sum()) + drag;
        (t, force, torque)
    }

    fn deriv(&self, b: &Body, om: &[f64; 4]) -> Deriv {
        self.deriv_thrust(b, om).1
    }

    /// The derivative at the current state and rotor speeds, kept for the next use at the same
    /// state ([`Plant::last_deriv`]); with the rotor thrusts.
    fn deriv_here(&mut self) -> ([f64; 4], Deriv) {
        if let Some(hit) = self.cached_deriv() {
            return hit;
        }
        let (t, d) = self.deriv_thrust(&self.body, &self.omega);
        self.last_deriv = Some((t, d));
        (t, d)
    }

    /// The rotor thrusts at the current state (the cached derivative's, when there is one).
    pub(crate) fn thrusts_now(&self) -> [f64; 4] {
        match self.cached_deriv() {
            Some((t, _)) => t,
            None => self.forces(&self.body, &self.omega).0,
        }
    }

    /// The rotor thrusts and derivative at the current state, if taken since it last changed.
    fn cached_deriv(&self) -> Option<([f64; 4], Deriv)> {
        #[cfg(test)]
        if self.no_deriv_cache {
            return None;
        }
        self.last_deriv
    }

    #[inline(always)]
    fn deriv_thrust(&self, b: &Body, om: &[f64; 4]) -> ([f64; 4], Deriv) {
        self.deriv_rotors(b, om, &self.rotor_forces(om, self.ge_at(b)))
    }

    #[inline(always)]
    fn deriv_rotors(&self, b: &Body, om: &[f64; 4], r: &Rotors) -> ([f64; 4], Deriv) {
        // one rotation matrix for both rotations (body → world force, world → body velocity);
        // exact for the RK4 stages' quaternions too, which are not normalised ([`Plant::stage`])
        let rot = rotation_of(b.q.quaternion());
        let (t, mut tau) = (r.t, r.torque);
        let gravity = Vector3::new(0.0, 0.0, GRAVITY);
        let m = &self.profile.motor;
        if m.rotor_inertia > 0.0 {
            tau += self.rotor_inertia_torque(&b.w, om);
        }
        let mut dv = if self.profile.aero.hub_drag {
            let v_body = rot.tr_mul(&(b.v - self.wind));
            let (f_hub, tau_hub) = self.hub_drag(&v_body, &b.w, om);
            tau += tau_hub;
            let f_body = Vector3::new(0.0, 0.0, t.iter().sum()) + f_hub;
            (rot * f_body) * self.inv_mass - gravity
        } else {
            self.dv_centre_drag(b, &rot, om, r, &gravity)
        };
        if let Some(feet) = &self.feet {
            if let Some((f, t)) = feet.force(&b.p, &b.v, &rot, &b.w) {
                dv += f * self.inv_mass;
                tau += t;
            }
        }
        let dw = match &self.j_diag {
            // a diagonal inertia (the course vehicle): 6 products instead of two 3×3 ones
            Some((j, jinv)) => jinv.component_mul(&(tau - b.w.cross(&j.component_mul(&b.w)))),
            None => self.jinv * (tau - b.w.cross(&(self.j * b.w))),
        };
        let dq = b.q.into_inner() * Quaternion::new(0.0, b.w.x, b.w.y, b.w.z) * 0.5;
        (
            t,
            Deriv {
                dp: b.v,
                dv,
                dq,
                dw,
            },
        )
    }

    /// Rotor drag at each hub (rotorpy's H force): H_i = −Ω_i·K·(v + ω × r_i) at hub r_i, its
    /// sum and moment about the centre of mass, body axes.
    fn hub_drag(
        &self,
        v_body: &Vector3<f64>,
        w: &Vector3<f64>,
        om: &[f64; 4],
    ) -> (Vector3<f64>, Vector3<f64>) {
        let k = v3(self.profile.aero.drag);
        let (mut f, mut tau) = (Vector3::zeros(), Vector3::zeros());
        for (r, o) in self.hubs.iter().zip(om) {
            let u = v_body + w.cross(r);
            let h = -k.component_mul(&u) * *o;
            f += h;
            tau += r.cross(&h);
        }
        (f, tau)
    }

    /// Rate of change of each rotor's speed at speeds `om` under this tick's command.
    fn rotor_accel(&self, om: &[f64; 4]) -> [f64; 4] {
        std::array::from_fn(|i| {
            let (inv_tau, b) = self.lag_rates[i];
            let (c, o) = (self.cmd[i], om[i]);
            let lin = if inv_tau > 0.0 {
                (c - o) * inv_tau
            } else {
                0.0
            };
            lin + b * (c * c - o * o)
        })
    }

    /// Torque of the rotors' inertia J_r on the body: the reaction to their acceleration about
    /// body z, J_r·Σ s_i·Ω̇_i, and the gyroscopic torque −ω × ΣH_i of their angular momentum
    /// H_i = −s_i·J_r·Ω_i·e_z (s = +1, −1, +1, −1: rotor 1's drag torque on the body is +z, so
    /// it spins about −z).
    fn rotor_inertia_torque(&self, w: &Vector3<f64>, om: &[f64; 4]) -> Vector3<f64> {
        let jr = self.profile.motor.rotor_inertia;
        let acc = self.rotor_accel(om);
        let h = om[0] - om[1] + om[2] - om[3];
        let dh = acc[0] - acc[1] + acc[2] - acc[3];
        Vector3::new(jr * h * w.y, -jr * h * w.x, jr * dh)
    }

    /// The body's acceleration with the drag at the centre of mass from its velocity alone.
    #[inline(always)]
    fn dv_centre_drag(
        &self,
        b: &Body,
        rot: &Matrix3<f64>,
        om: &[f64; 4],
        r: &Rotors,
        gravity: &Vector3<f64>,
    ) -> Vector3<f64> {
        let t = r.t;
        let gravity = *gravity;
        match self.drag_axisym {
            // K = diag(a, a, c): the drag R·(−K·Rᵀv)·ΣΩ in world axes is −ΣΩ·(a·v + (c − a)·z·(z·v)),
            // z = R·e_z the body's z axis (R·Rᵀ = I). The velocity's own chain through a stage is
            // then one dot product; it was Rᵀv, the drag and R·f one after another, 16 stages a
            // tick: the plant's critical path (the terms of the attitude alone are ready early).
            Some((a, c_minus_a)) => {
                // the drag acts on the velocity relative to the air
                let v_air = b.v - self.wind;
                let z = Vector3::new(rot[(0, 2)], rot[(1, 2)], rot[(2, 2)]);
                let k = -om.iter().sum::<f64>() * self.inv_mass;
                let thrust = z * (t.iter().sum::<f64>() * self.inv_mass) - gravity;
                let along_z = z * (k * c_minus_a);
                thrust + v_air * (k * a) + along_z * z.dot(&v_air)
            }
            None => {
                let (_, f_body, _) = self.forces_body(&rot.tr_mul(&(b.v - self.wind)), om, r);
                (rot * f_body) * self.inv_mass - gravity
            }
        }
    }

    /// An RK4 stage's state, `b + h·d`. Its quaternion is left as it is, off unit length by
    /// O((h·ω)²) (the quaternion ODE is linear in q; [`rotation_of`] is exact for any length):
    /// only the substep's result is renormalised. (Normalising each of the 12 stages a tick
    /// would put a square root and a division on the chain of every stage's derivative: ~5 % of
    /// the harness.)
    fn stage(b: &Body, d: &Deriv, h: f64) -> Body {
        Body {
            p: b.p + d.dp * h,
            v: b.v + d.dv * h,
            q: UnitQuaternion::new_unchecked(b.q.into_inner() + d.dq * h),
            w: b.w + d.dw * h,
        }
    }

    /// Rotor speeds half (`at = 0`) or a whole (`at = 1`) substep in (exact first-order lag
    /// towards `cmd`).
    fn omega_at(&self, start: &[f64; 4], cmd: &[f64; 4], at: usize) -> [f64; 4] {
        if self.lag_quad {
            // e = c − Ω obeys e' = −λe + b·e² (λ = 1/τ + 2bc): e(t) = e₀ / (E − b·e₀·g) with
            // g = expm1(λt)/λ, E = 1 + λg (a logistic decay; the denominator stays positive,
            // so e keeps its sign and the direction of a tick holds through it)
            return std::array::from_fn(|i| {
                let (_, b) = self.lag_rates[i];
                let (lam, g) = self.quad_tick[i][at];
                let e0 = cmd[i] - start[i];
                cmd[i] - e0 / (1.0 + lam * g - b * e0 * g)
            });
        }
        std::array::from_fn(|i| {
            let lag = if cmd[i] >= start[i] {
                self.lag[i][0][at]
            } else {
                self.lag[i][1][at]
            };
            cmd[i] + (start[i] - cmd[i]) * lag
        })
    }

    /// Integrates one base tick with `pwm` held, and returns the frame of the next tick.
    pub fn step(&mut self, pwm: &[f64; 4]) -> &Frame {
        if self.ended {
            return &self.last_frame;
        }
        self.events = 0;
        let cmd: [f64; 4] = std::array::from_fn(|i| {
            let p = pwm[i];
            if !(0.0..=255.0).contains(&p) || !p.is_finite() {
                self.clamped_pwm += 1;
            }
            let p = if p.is_finite() {
                p.clamp(0.0, 255.0)
            } else {
                0.0
            };
            // the motor sees the duty times the battery's voltage
            self.profile.omega_from_pwm(self.battery.equivalent_pwm(p))
        });
        let cmd = if self.opts.noise {
            // rotor-speed jitter (ESC and motor variation): the world itself is seeded
            let sn = self.profile.motor.speed_noise;
            cmd.map(|c| c * (1.0 + sn * gauss(&mut self.rng)))
        } else {
            cmd
        };
        self.set_command(&cmd);
        if let Some(air) = self.air.as_mut() {
            let t = self.tick as f64 * ipc_types::TICK_S;
            self.wind = Vector3::from(air.step(t, ipc_types::TICK_S, self.body.p.z));
            self.last_deriv = None;
        }
        let h = ipc_types::TICK_S / self.substeps as f64;
        for sub in 0..self.substeps {
            let om0 = self.omega;
            let om_mid = self.omega_at(&om0, &cmd, 0);
            let om1 = self.omega_at(&om0, &cmd, 1);
            match self.opts.rig {
                Rig::Free => self.substep_free(&om0, &om_mid, &om1, h),
                Rig::Stand => {}
                Rig::Pendulum => self.substep_pendulum(&om0, &om_mid, &om1, h),
            }
            let mean_speed = (0..4).map(|i| 0.5 * (om0[i] + om1[i])).sum::<f64>() / 4.0;
            // wrap to [0, 2π): for x in [2π, 4π), x − 2π is exact (Sterbenz), as fmod is
            let mut angle = self.mean_rotor_angle + mean_speed * h;
            while angle >= std::f64::consts::TAU {
                angle -= std::f64::consts::TAU;
            }
            self.mean_rotor_angle = angle;
            // the state moved (the body above, the rotors here): the cached derivative is stale
            if self.imbalanced {
                for i in 0..4 {
                    let a = self.rotor_angle[i] + 0.5 * (om0[i] + om1[i]) * h;
                    self.rotor_angle[i] = a.rem_euclid(std::f64::consts::TAU);
                }
            }
            self.omega = om1;
            self.last_deriv = None;
            self.integrate_flow(h);
            if (sub + 1) % (self.substeps / IMU_PER_TICK) == 0 {
                self.sample_imu();
            }
            if self.ended {
                break;
            }
        }
        self.battery.step(&self.omega, ipc_types::TICK_S);
        self.tick += 1;
        self.make_frame();
        &self.last_frame
    }

    /// This tick's rotor commands: each rotor's lag rates for the direction it moves in, and the
    /// exact quadratic lag's factors.
    fn set_command(&mut self, cmd: &[f64; 4]) {
        self.cmd = *cmd;
        let h = ipc_types::TICK_S / self.substeps as f64;
        for i in 0..4 {
            let dir = usize::from(cmd[i] < self.omega[i]);
            let b = self.imp.lag_quadratic[i][dir];
            let inv_tau = 1.0 / self.imp.tau[i][dir];
            self.lag_rates[i] = (inv_tau, b);
            if self.lag_quad {
                let lam = inv_tau + 2.0 * b * cmd[i];
                self.quad_tick[i] = [h / 2.0, h].map(|t| {
                    let g = if lam > 0.0 {
                        (lam * t).exp_m1() / lam
                    } else {
                        t
                    };
                    (lam, g)
                });
            }
        }
        if self.profile.motor.rotor_inertia > 0.0 {
            // the rotors' acceleration (their reaction torque) follows the new command
            self.last_deriv = None;
        }
    }

    fn substep_free(&mut self, om0: &[f64; 4], om_mid: &[f64; 4], om1: &[f64; 4], h: f64) {
        let weight = self.profile.body.mass * GRAVITY;
        // (on feet the floor is a force like any other: the body is always integrated)
        if self.on_ground && self.feet.is_none() {
            let (t, _, _) = self.forces(&self.body, om1);
            let lift: f64 = t.iter().sum::<f64>() * up_z(&self.body.q);
            if lift <= weight {
                return;
            }
            self.on_ground = false;
            self.events |= truth_events::LIFTOFF;
        }
        let b = self.body;
        // (`b`, `om0`) is the current state: the IMU's derivative at it, when it took one
        let k1 = match self.cached_deriv() {
            Some((_, d)) => d,
            None => self.deriv(&b, om0),
        };
        let b2 = Self::stage(&b, &k1, h / 2.0);
        let ge2 = self.ge_at(&b2);
        let r2 = self.rotor_forces(om_mid, ge2);
        let k2 = self.deriv_rotors(&b2, om_mid, &r2).1;
        let b3 = Self::stage(&b, &k2, h / 2.0);
        let ge3 = self.ge_at(&b3);
        // the same rotor speeds: the same thrusts unless the ground effect differs
        let r3 = if ge3.to_bits() == ge2.to_bits() {
            r2
        } else {
            self.rotor_forces(om_mid, ge3)
        };
        let k3 = self.deriv_rotors(&b3, om_mid, &r3).1;
        let k4 = self.deriv(&Self::stage(&b, &k3, h), om1);
        let comb = |a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>, d: Vector3<f64>| {
            (a + b * 2.0 + c * 2.0 + d) * (h / 6.0)
        };
        let dq = (k1.dq + k2.dq * 2.0 + k3.dq * 2.0 + k4.dq) * (h / 6.0);
        self.body = Body {
            p: b.p + comb(k1.dp, k2.dp, k3.dp, k4.dp),
            v: b.v + comb(k1.dv, k2.dv, k3.dv, k4.dv),
            q: normalized(b.q.into_inner() + dq),
            w: b.w + comb(k1.dw, k2.dw, k3.dw, k4.dw),
        };
        self.contact();
    }

    /// Floor, walls and ceiling.
    fn contact(&mut self) {
        let room = &self.profile.room;
        let r = self.profile.body.collision_radius;
        let p = self.body.p;
        let v = self.body.v;
        for i in 0..2 {
            if p[i].abs() > room.size[i] / 2.0 - r {
                self.impact_speed = v[i].abs();
                self.events |= truth_events::COLLISION | truth_events::END;
                self.ended = true;
            }
        }
        if p.z > room.size[2] - r {
            self.impact_speed = v.z.abs();
            self.events |= truth_events::COLLISION | truth_events::END;
            self.ended = true;
        }
        if let Some(feet) = &self.feet {
            let touching = feet.touching(&p, &rotation_of(self.body.q.quaternion()));
            let tilt = up_z(&self.body.q).clamp(-1.0, 1.0).acos().to_degrees();
            let tipped = tilt > self.profile.contact.tip_over_deg;
            if touching && !self.on_ground {
                self.impact_speed = -v.z;
                self.events |= truth_events::TOUCHDOWN;
                if -v.z > self.profile.contact.crash_speed || tipped {
                    self.events |= truth_events::CRASH | truth_events::END;
                    self.ended = true;
                }
            } else if touching && tipped {
                // tipped over on its feet
                self.events |= truth_events::CRASH | truth_events::END;
                self.ended = true;
            } else if !touching && self.on_ground {
                self.events |= truth_events::LIFTOFF;
            }
            self.on_ground = touching;
        } else if p.z < 0.0 {
            let speed = -v.z;
            let up = up_z(&self.body.q);
            let tilt = up.clamp(-1.0, 1.0).acos().to_degrees();
            self.impact_speed = speed;
            self.events |= truth_events::TOUCHDOWN;
            if speed > self.profile.contact.crash_speed || tilt > self.profile.contact.tip_over_deg
            {
                self.events |= truth_events::CRASH | truth_events::END;
                self.ended = true;
            }
            // rest level on the floor, keeping the heading
            let (_, _, yaw) = self.body.q.euler_angles();
            self.body = Body {
                p: Vector3::new(p.x, p.y, 0.0),
                v: Vector3::zeros(),
                q: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
                w: Vector3::zeros(),
            };
            self.on_ground = true;
        }
    }

    fn pendulum_inertia(&self) -> f64 {
        let l = self.profile.rig.pendulum_arm;
        self.profile.body.mass * l * l + self.j[(0, 0)]
    }

    fn pendulum_accel(&self, beta: f64, beta_dot: f64, om: &[f64; 4]) -> f64 {
        let b = Body {
            q: UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2 - beta, 0.0, 0.0),
            ..self.body
        };
        let (t, _, tau) = self.forces(&b, om);
        let l = self.profile.rig.pendulum_arm;
        let m = self.profile.body.mass;
        let total: f64 = t.iter().sum();
        (l * total
            - m * GRAVITY * l * beta.sin()
            - tau.x
            - self.profile.rig.pendulum_damping * beta_dot)
            / self.pendulum_inertia()
    }

    fn substep_pendulum(&mut self, om0: &[f64; 4], om_mid: &[f64; 4], om1: &[f64; 4], h: f64) {
        let (b0, d0) = (self.beta, self.beta_dot);
        let a1 = self.pendulum_accel(b0, d0, om0);
        let (b2, d2) = (b0 + d0 * h / 2.0, d0 + a1 * h / 2.0);
        let a2 = self.pendulum_accel(b2, d2, om_mid);
        let (b3, d3) = (b0 + d2 * h / 2.0, d0 + a2 * h / 2.0);
        let a3 = self.pendulum_accel(b3, d3, om_mid);
        let (b4, d4) = (b0 + d3 * h, d0 + a3 * h);
        let a4 = self.pendulum_accel(b4, d4, om1);
        self.beta = b0 + (d0 + 2.0 * d2 + 2.0 * d3 + d4) * h / 6.0;
        self.beta_dot = d0 + (a1 + 2.0 * a2 + 2.0 * a3 + a4) * h / 6.0;
        // hard stops at ±90°
        if self.beta.abs() > std::f64::consts::FRAC_PI_2 {
            self.beta = self
                .beta
                .clamp(-std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2);
            self.beta_dot = 0.0;
        }
        self.body.q = self.pendulum_attitude();
        self.body.w = Vector3::new(-self.beta_dot, 0.0, 0.0);
    }

    /// True specific force in body axes (what an ideal accelerometer reads).
    pub(crate) fn specific_force(&mut self) -> Vector3<f64> {
        let up = Vector3::new(0.0, 0.0, GRAVITY);
        let a_world = match self.opts.rig {
            Rig::Free if self.feet.is_some() || !self.on_ground => self.deriv_here().1.dv,
            Rig::Pendulum => {
                let l = self.profile.rig.pendulum_arm;
                let (b, bd) = (self.beta, self.beta_dot);
                let bdd = self.pendulum_accel(b, bd, &self.omega);
                // bob at pivot − l·(0, sin β, cos β)
                -l * Vector3::new(
                    0.0,
                    b.cos() * bdd - b.sin() * bd * bd,
                    -b.sin() * bdd - b.cos() * bd * bd,
                )
            }
            _ => Vector3::zeros(),
        };
        self.body.q.inverse_transform_vector(&(a_world + up))
    }
}
