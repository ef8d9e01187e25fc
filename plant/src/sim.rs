//! The plant: 6-DOF rigid body, motors, aerodynamics, contact, room and sensors.
//!
//! Deterministic: the same profile, options and PWM sequence give bit-identical output.

use crate::profile::{Profile, GRAVITY};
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
}

#[derive(Debug, Clone, Copy)]
struct Body {
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: UnitQuaternion<f64>,
    w: Vector3<f64>,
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
    /// exp(−t/τ) of the rotor lag for t = half and whole substep, τ = (up, down): constants of
    /// the profile, computed once (they were 8 `exp` calls per substep).
    lag: [[f64; 2]; 2],
    /// exp(−dt/τ) of the gyro-bias Gauss–Markov walk per IMU sample.
    gyro_decay: f64,
    /// Constants of the IMU noise, computed once: per axis, the variance of one sample's white
    /// noise is `a + b·s̄²` (s̄ the mean of (Ω_r/Ω_hover)²), for the gyro and the accelerometer;
    /// and the σ of the gyro walk's step.
    gyro_var: [(f64, f64); 3],
    accel_var: [(f64, f64); 3],
    walk_sigma: f64,
    opts: PlantOptions,
    rng: ChaCha8Rng,
    tick: u64,
    body: Body,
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
    omega: [f64; 4],
    mean_rotor_angle: f64,
    on_ground: bool,
    ended: bool,
    events: u64,
    impact_speed: f64,
    /// Seconds of motor-on time (battery drain).
    motor_time: f64,
    /// Turn-on offset of the gyro (constant for the run).
    gyro_bias: Vector3<f64>,
    /// Slow Gauss–Markov walk on top of it (starts at zero).
    gyro_walk: Vector3<f64>,
    flow_acc: [f64; 2],
    flow_frac: [f64; 2],
    flow_ticks: u64,
    imu_acc: ([f64; 3], [f64; 3], usize),
    jinv: Matrix3<f64>,
    j: Matrix3<f64>,
    /// (J, J⁻¹) as diagonals when the inertia has no products of inertia.
    j_diag: Option<(Vector3<f64>, Vector3<f64>)>,
    /// (K_xy, K_z − K_xy) when the rotor drag K is the same along body x and y (every profile
    /// here, and the reference's): the derivative's shortcut for the drag in world axes.
    drag_axisym: Option<(f64, f64)>,
    imu_rot: Matrix3<f64>,
    tone_amp: [f64; 3],
    omega_mid: f64,
    /// 1 / (omega_max − omega_mid), for the high-throttle thrust loss.
    inv_span: f64,
    /// 1 / mass.
    inv_mass: f64,
    last_frame: Frame,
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
fn up_z(q: &UnitQuaternion<f64>) -> f64 {
    1.0 - 2.0 * (q.i * q.i + q.j * q.j)
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

fn m3(a: [[f64; 3]; 3]) -> Matrix3<f64> {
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

    /// A plant integrating with `substeps` RK4 steps per tick (a multiple of [`IMU_PER_TICK`]);
    /// [`Plant::new`] uses [`SUBSTEPS`]. For measuring the integration error.
    pub fn with_substeps(profile: Profile, opts: PlantOptions, substeps: usize) -> Plant {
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
        let imu_rot = m3(profile.imu.rotation);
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
        let m = &profile.motor;
        let lag = [m.tau_up, m.tau_down].map(|tau| [(-(h / 2.0) / tau).exp(), (-h / tau).exp()]);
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
        let mut plant = Plant {
            profile,
            substeps,
            lag,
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
            motor_time: 0.0,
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
            imu_rot,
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

    /// Battery voltage ratio (1 when full).
    fn battery_ratio(&self) -> f64 {
        let m = &self.profile.motor;
        let frac = (self.motor_time / m.battery_drain_s).min(1.0);
        (m.battery_full_v + (m.battery_empty_v - m.battery_full_v) * frac) / m.battery_full_v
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

    fn rotor_thrust(&self, omega: f64, ge: f64) -> f64 {
        let m = &self.profile.motor;
        let s = ((omega - self.omega_mid) * self.inv_span).clamp(0.0, 1.0);
        let loss = 1.0 - m.high_throttle_thrust_loss * s;
        m.kappa * omega * omega * loss * (1.0 + ge)
    }

    /// Rotor thrusts, body force and body torque for a state and rotor speeds.
    fn forces(&self, b: &Body, om: &[f64; 4]) -> ([f64; 4], Vector3<f64>, Vector3<f64>) {
        let r = self.rotor_forces(om, self.ge_at(b));
        self.forces_body(&b.q.inverse_transform_vector(&b.v), om, &r)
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
        let t: [f64; 4] = std::array::from_fn(|i| self.rotor_thrust(om[i], ge));
        let l = self.profile.body.arm_length;
        let k = self.profile.body.yaw_torque_ratio;
        let torque = Vector3::new(
            l * (t[0] - t[1] - t[2] + t[3]),
            l * (-t[0] - t[1] + t[2] + t[3]),
            k * (t[0] - t[1] + t[2] - t[3]),
        );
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
        let (t, tau) = (r.t, r.torque);
        let gravity = Vector3::new(0.0, 0.0, GRAVITY);
        let dv = match self.drag_axisym {
            // K = diag(a, a, c): the drag R·(−K·Rᵀv)·ΣΩ in world axes is −ΣΩ·(a·v + (c − a)·z·(z·v)),
            // z = R·e_z the body's z axis (R·Rᵀ = I). The velocity's own chain through a stage is
            // then one dot product; it was Rᵀv, the drag and R·f one after another, 16 stages a
            // tick: the plant's critical path (the terms of the attitude alone are ready early).
            Some((a, c_minus_a)) => {
                let z = Vector3::new(rot[(0, 2)], rot[(1, 2)], rot[(2, 2)]);
                let k = -om.iter().sum::<f64>() * self.inv_mass;
                let thrust = z * (t.iter().sum::<f64>() * self.inv_mass) - gravity;
                let along_z = z * (k * c_minus_a);
                thrust + b.v * (k * a) + along_z * z.dot(&b.v)
            }
            None => {
                let (_, f_body, _) = self.forces_body(&rot.tr_mul(&b.v), om, r);
                (rot * f_body) * self.inv_mass - gravity
            }
        };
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

    /// An RK4 stage's state, `b + h·d`. Its quaternion is left as it is, off unit length by
    /// O((h·ω)²) (the quaternion ODE is linear in q; [`rotation_of`] is exact for any length):
    /// only the substep's result is renormalised. (Normalising each of the 12 stages a tick put
    /// a square root and a division on the chain of every stage's derivative: 5 % of the
    /// harness, session 9.)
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
        std::array::from_fn(|i| {
            let lag = if cmd[i] >= start[i] {
                self.lag[0][at]
            } else {
                self.lag[1][at]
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
        let sag = self.battery_ratio();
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
            self.profile.omega_from_pwm(p) * sag
        });
        let cmd = if self.opts.noise {
            // rotor-speed jitter (ESC and motor variation): the world itself is seeded
            let sn = self.profile.motor.speed_noise;
            cmd.map(|c| c * (1.0 + sn * gauss(&mut self.rng)))
        } else {
            cmd
        };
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
            self.omega = om1;
            self.last_deriv = None;
            if om1.iter().any(|o| *o > 0.0) {
                self.motor_time += h;
            }
            self.integrate_flow(h);
            if (sub + 1) % (self.substeps / IMU_PER_TICK) == 0 {
                self.sample_imu();
            }
            if self.ended {
                break;
            }
        }
        self.tick += 1;
        self.make_frame();
        &self.last_frame
    }

    fn substep_free(&mut self, om0: &[f64; 4], om_mid: &[f64; 4], om1: &[f64; 4], h: f64) {
        let weight = self.profile.body.mass * GRAVITY;
        if self.on_ground {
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
        if p.z < 0.0 {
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
    fn specific_force(&mut self) -> Vector3<f64> {
        let up = Vector3::new(0.0, 0.0, GRAVITY);
        let a_world = match self.opts.rig {
            Rig::Free if !self.on_ground => self.deriv_here().1.dv,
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

    /// One 1 kHz IMU sample, accumulated into the tick's mean.
    fn sample_imu(&mut self) {
        let mut acc = self.specific_force();
        let imu = &self.profile.imu;
        let mut gyro = self.body.w;
        if self.opts.noise {
            // Gauss–Markov walk on top of the constant turn-on offset
            let decay = self.gyro_decay;
            for i in 0..3 {
                self.gyro_walk[i] =
                    self.gyro_walk[i] * decay + self.walk_sigma * gauss(&mut self.rng);
            }
            let s: [f64; 4] =
                std::array::from_fn(|i| (self.omega[i] / imu.hover_rotor_speed).powi(2));
            let s_mean = s.iter().sum::<f64>() / 4.0;
            let s_mean2 = s_mean * s_mean;
            // the rotors' tones at the mean rotor angle θ with phase offsets 0, π/2, π/2, π
            // (and +i rad per axis i): Σ s_r sin(θ + φ_r + i) = (s₀ − s₃) sin(θ + i) +
            // (s₁ + s₂) cos(θ + i), with sin/cos(θ + i) by the angle-sum formulas: one sin_cos
            // per sample instead of twelve sin
            let (sin_a, cos_a) = (s[0] - s[3], s[1] + s[2]);
            let (sin_t, cos_t) = self.mean_rotor_angle.sin_cos();
            const SIN_I: [f64; 3] = [0.0, 0.8414709848078965, 0.9092974268256817];
            const COS_I: [f64; 3] = [1.0, 0.5403023058681398, -0.4161468365471424];
            for i in 0..3 {
                // one tone per rotor, amplitude ∝ Ω_r², at the rotors' mean angle with fixed
                // phase offsets: the tonal variance is then the same in every run (independent
                // rotor phases would make it depend on how the rotors happened to align)
                let sn = sin_t * COS_I[i] + cos_t * SIN_I[i];
                let cs = cos_t * COS_I[i] - sin_t * SIN_I[i];
                let tone = (sin_a * sn + cos_a * cs) * self.tone_amp[i];
                let (a, b) = self.gyro_var[i];
                gyro[i] += self.gyro_bias[i]
                    + self.gyro_walk[i]
                    + (a + b * s_mean2).sqrt() * gauss(&mut self.rng)
                    + tone;
                let (a, b) = self.accel_var[i];
                acc[i] += imu.accel_bias[i] + (a + b * s_mean2).sqrt() * gauss(&mut self.rng);
            }
        }
        let g = self.imu_rot * gyro;
        let a = self.imu_rot * acc;
        let (sg, sa, n) = &mut self.imu_acc;
        for i in 0..3 {
            sg[i] += g[i];
            sa[i] += a[i];
        }
        *n += 1;
    }

    /// Integrates the true optical flow over a substep (in counts).
    fn integrate_flow(&mut self, h: f64) {
        let (sig, _) = self.true_flow();
        let counts_per_rad = h / self.profile.flow.rad_per_count;
        for i in 0..2 {
            self.flow_acc[i] += sig[i] * counts_per_rad;
        }
    }

    /// True flow (σ1, σ2) in rad/s and whether the sensor tracks.
    #[inline]
    fn true_flow(&self) -> ([f64; 2], bool) {
        let up = up_z(&self.body.q);
        let fl = &self.profile.flow;
        let height = if self.opts.rig == Rig::Free {
            self.body.p.z
        } else {
            1.0
        };
        if height < fl.min_height || up < 0.3 {
            return ([0.0; 2], false);
        }
        // 1 / δ, δ = height / cos(tilt) the distance along the body axis (one division)
        let inv_delta = up / height;
        let vb = self.body.q.inverse_transform_vector(&self.body.v);
        let w = self.body.w;
        let s1 = (w.y - vb.x * inv_delta).clamp(-fl.saturation, fl.saturation);
        let s2 = (-w.x - vb.y * inv_delta).clamp(-fl.saturation, fl.saturation);
        ([s1, s2], true)
    }

    /// Makes the frame of the current tick in `last_frame` (in place: returning it cost a copy
    /// of its 544 bytes a tick).
    fn make_frame(&mut self) {
        let tick = self.tick;
        let hdr = Header::at(tick);
        let (sg, sa, n) = self.imu_acc;
        let nn = n.max(1) as f64;
        let imu = RawImu {
            header: hdr,
            gyro_dps: std::array::from_fn(|i| (sg[i] / nn).to_degrees()),
            accel_g: std::array::from_fn(|i| sa[i] / nn / G0),
        };
        self.imu_acc = ([0.0; 3], [0.0; 3], 0);
        let range = RANGE.due(tick).then(|| self.range_sample(hdr));
        let flow = FLOW.due(tick).then(|| self.flow_sample(hdr));
        let t = match self.cached_deriv() {
            Some((t, _)) => t,
            None => self.forces(&self.body, &self.omega).0,
        };
        let q = self.body.q;
        let truth = Truth {
            header: hdr,
            position: self.body.p.into(),
            velocity: self.body.v.into(),
            quaternion: [q.w, q.i, q.j, q.k],
            euler: euler_of(&q),
            body_rates: self.body.w.into(),
            rotor_speed: self.omega,
            rotor_thrust: t,
            impact_speed: self.impact_speed,
            on_ground: self.on_ground as u64,
            events: self.events,
        };
        let tacho = (self.opts.rig == Rig::Stand).then(|| Tachometer {
            header: hdr,
            rotor_speed: std::array::from_fn(|i| {
                let n = if self.opts.noise {
                    self.profile.rig.tacho_sigma * gauss(&mut self.rng)
                } else {
                    0.0
                };
                self.omega[i] + n
            }),
        });
        self.last_frame = Frame {
            imu,
            range,
            flow,
            truth,
            tacho,
        };
    }

    fn range_sample(&mut self, header: Header) -> Range {
        let rs = self.profile.range.clone();
        let up = up_z(&self.body.q);
        let height = if self.opts.rig == Rig::Free {
            self.body.p.z
        } else {
            1.0
        };
        let d = if up > 0.1 { height / up } else { f64::INFINITY };
        let sigma = if d <= rs.near_m {
            rs.sigma_near
        } else {
            rs.sigma_near
                + (rs.sigma_far - rs.sigma_near)
                    * ((d - rs.near_m) / (rs.max_m - rs.near_m)).min(1.0)
        };
        let noise = if self.opts.noise {
            sigma * gauss(&mut self.rng)
        } else {
            0.0
        };
        let (distance_m, status) = if d < rs.min_m {
            (rs.min_m, range_status::TOO_LOW)
        } else if d > rs.max_m {
            (rs.max_m, range_status::OUT_OF_RANGE)
        } else {
            (d + noise, range_status::VALID)
        };
        Range {
            header,
            distance_m,
            status,
        }
    }

    fn flow_sample(&mut self, header: Header) -> Flow {
        let (_, valid) = self.true_flow();
        let window = ipc_types::TICK_S * FLOW.divider as f64;
        let mut counts = [0i64; 2];
        if valid {
            for i in 0..2 {
                let ideal = self.flow_frac[i] + self.flow_acc[i];
                let q = ideal.round();
                self.flow_frac[i] = ideal - q;
                let n = if self.opts.noise {
                    (self.profile.flow.noise_counts * gauss(&mut self.rng)).round()
                } else {
                    0.0
                };
                counts[i] = (q + n) as i64;
            }
        } else {
            self.flow_frac = [0.0; 2];
        }
        self.flow_acc = [0.0; 2];
        self.flow_ticks += 1;
        let c = self.profile.flow.rad_per_count;
        Flow {
            header,
            flow_rad_s: [counts[0] as f64 * c / window, counts[1] as f64 * c / window],
            window_s: window,
            counts,
            valid: valid as u64,
        }
    }
}
