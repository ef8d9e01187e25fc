//! A family of Crazyflie-class vehicles: vehicle `N` of a seeded generator over the published and
//! measured ranges of the class, each in a world of its own drawn from `indoor`'s air, with
//! `indoor`'s sensors, spreads and faults.
//!
//! Ranges (`/work/shared/reference`: vehicle-and-sensors.md, writeup-framework.md,
//! world-and-faults.md):
//!
//! - mass 27–45 g (gym-pybullet-drones `cf2x` 27 g … a Crazyflie with decks and a larger cell);
//! - arm (per body axis) 30–46 mm (rotorpy 30.4 mm, drone-models 32.5 mm, `cf2x` 39.7 mm, a
//!   Crazyflie Brushless-size frame at the top);
//! - inertia consistent with both: the course vehicle's diag(16, 16, 29)e-6 scaled by
//!   m·l² (a body whose mass moves out with its arms), times a shape factor 0.8–1.2, yaw over
//!   roll 1.7–2.0 (1.81 on the course vehicle, 2.0 on rotorpy's, 1.77 on drone-models'), and
//!   products of inertia up to 5 % of the roll inertia (Förster's 0.83/16.57 ≈ 5 %);
//! - κ 1.6–5.5e-8 N/(rad/s)² (students of the course framework, log-uniform);
//! - the PWM map PWM = a + b·Ω: a from −80 to −55 (the course map's −69.3), b such that full
//!   PWM gives a thrust-to-weight ratio of 1.9–2.6 (the course vehicle's 2.5; the bench table's
//!   58 g at 93.75 % PWM on a 27 g vehicle is ≈ 2.1);
//! - motor lag spinning up 20–140 ms (log-uniform: sim_cf2's 12.5/25 ms … drone-models' 136 ms),
//!   spinning down 0.75–2.0 times that (drone-models 108/136, `mismatch` 60/50, sim_cf2 25/12.5),
//!   within the same 20–140 ms;
//! - yaw torque / thrust 0.006–0.034 m (Förster 0.006 … rotorpy 0.0339);
//! - thrust lost at full throttle 0–20 % (`mismatch`'s bench thrust 20 % weaker).
//!
//! The rest follows the vehicle: the rotor radius and the collision radius scale with the arm,
//! the vibration sigmas hold at the vehicle's own hover speed, the rotors' power at hover follows
//! momentum theory from the course vehicle's 7.6 W (thrust^1.5 over the rotor radius). The air
//! is drawn per vehicle: a draft of 0–0.25 m/s in any direction, turbulence σ 0.05–0.2 m/s and
//! 0.5–2 gusts a minute (`indoor`: 0.1 m/s, 0.1 m/s, 1 a minute; nothing published for a room).
//! The unit-to-unit spread of `indoor`'s `[spread]` section (CoM offset, κ and lag per motor, the
//! IMU's mounting) is drawn per seed on top, as on `indoor`.
//!
//! A family vehicle is a TOML text: `indoor`'s profile with these keys replaced
//! ([`profile_text`]); `flightctl family N` prints it, and the plant parses it like any
//! profile, so that every vehicle of the family can be written out and flown as a file.

use crate::profile::{Profile, GRAVITY, INDOOR};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The prefix of a family vehicle's name: `family:N`.
pub const PREFIX: &str = "family:";

/// The random stream of the family's generator (apart from the plant's own streams).
const STREAM: u64 = 0xfa11;

/// The drawn properties of one vehicle of the family.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Member {
    pub index: u64,
    /// kg.
    pub mass: f64,
    /// m, rotor distance from each body axis.
    pub arm_length: f64,
    /// Diagonal inertia, kg·m².
    pub inertia: [f64; 3],
    /// Products of inertia (xy, xz, yz), kg·m².
    pub products: [f64; 3],
    pub yaw_torque_ratio: f64,
    pub kappa: f64,
    pub pwm_offset: f64,
    pub pwm_slope: f64,
    /// Thrust over weight at full PWM (before the high-throttle loss).
    pub thrust_to_weight: f64,
    pub tau_up: f64,
    pub tau_down: f64,
    pub high_throttle_thrust_loss: f64,
    pub rotor_radius: f64,
    pub collision_radius: f64,
    /// Rotor speed at hover, rad/s.
    pub hover_omega: f64,
    /// W/(rad/s)³ per motor.
    pub power_coeff: f64,
    /// Draft, m/s (world x, y).
    pub wind: [f64; 2],
    pub turbulence_sigma: f64,
    pub gust_rate_per_min: f64,
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn log_uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    (lo.ln() + (hi.ln() - lo.ln()) * rng.random::<f64>()).exp()
}

impl Member {
    /// Vehicle `index` of the family (the same index, the same vehicle).
    pub fn draw(index: u64) -> Member {
        let mut rng = ChaCha8Rng::seed_from_u64(index);
        rng.set_stream(STREAM);
        let r = &mut rng;
        // every variate is drawn in this fixed order
        let mass = uniform(r, 0.027, 0.045);
        let arm_length = uniform(r, 0.030, 0.046);
        let shape = uniform(r, 0.8, 1.2);
        let yaw_over_roll = uniform(r, 1.7, 2.0);
        let pitch_over_roll = uniform(r, 0.97, 1.03);
        let prod: [f64; 3] = std::array::from_fn(|_| uniform(r, -0.05, 0.05));
        let yaw_torque_ratio = uniform(r, 0.006, 0.034);
        let kappa = log_uniform(r, 1.6e-8, 5.5e-8);
        let pwm_offset = uniform(r, -80.0, -55.0);
        let thrust_to_weight = uniform(r, 1.9, 2.6);
        let tau_up = log_uniform(r, 0.020, 0.140);
        let asym = uniform(r, 0.75, 2.0);
        let high_throttle_thrust_loss = uniform(r, 0.0, 0.2);
        let wind_speed = uniform(r, 0.0, 0.25);
        let wind_dir = uniform(r, 0.0, std::f64::consts::TAU);
        let turbulence_sigma = uniform(r, 0.05, 0.2);
        let gust_rate_per_min = uniform(r, 0.5, 2.0);

        let ixx = 16.0e-6 * (mass / 0.032) * (arm_length / 0.033).powi(2) * shape;
        let inertia = [ixx, ixx * pitch_over_roll, ixx * yaw_over_roll];
        let products = prod.map(|p| p * ixx);
        let weight = mass * GRAVITY;
        let omega_max = (thrust_to_weight * weight / (4.0 * kappa)).sqrt();
        let pwm_slope = (255.0 - pwm_offset) / omega_max;
        let hover_omega = (weight / (4.0 * kappa)).sqrt();
        let rotor_radius = 0.0231 * arm_length / 0.033;
        // momentum theory: P ∝ T^1.5 / r, the course vehicle's 7.6 W at 32 g, r 23.1 mm
        let hover_power = 7.6 * (mass / 0.032).powf(1.5) * (0.0231 / rotor_radius);
        Member {
            index,
            mass,
            arm_length,
            inertia,
            products,
            yaw_torque_ratio,
            kappa,
            pwm_offset,
            pwm_slope,
            thrust_to_weight,
            tau_up,
            tau_down: (tau_up * asym).clamp(0.020, 0.140),
            high_throttle_thrust_loss,
            rotor_radius,
            collision_radius: 0.05 * arm_length / 0.033,
            hover_omega,
            power_coeff: hover_power / (4.0 * hover_omega.powi(3)),
            wind: [wind_speed * wind_dir.cos(), wind_speed * wind_dir.sin()],
            turbulence_sigma,
            gust_rate_per_min,
        }
    }

    /// The keys of `indoor`'s profile this vehicle replaces: (section, key, value).
    fn keys(&self) -> Vec<(&'static str, &'static str, String)> {
        let [ixx, iyy, izz] = self.inertia;
        let [pxy, pxz, pyz] = self.products;
        vec![
            ("body", "mass", format!("{:.5}", self.mass)),
            (
                "body",
                "inertia",
                format!(
                    "[[{ixx:.4e}, {pxy:.4e}, {pxz:.4e}], [{pxy:.4e}, {iyy:.4e}, {pyz:.4e}], \
                     [{pxz:.4e}, {pyz:.4e}, {izz:.4e}]]"
                ),
            ),
            ("body", "arm_length", format!("{:.5}", self.arm_length)),
            (
                "body",
                "yaw_torque_ratio",
                format!("{:.5}", self.yaw_torque_ratio),
            ),
            (
                "body",
                "collision_radius",
                format!("{:.4}", self.collision_radius),
            ),
            ("motor", "pwm_offset", format!("{:.4}", self.pwm_offset)),
            ("motor", "pwm_slope", format!("{:.6}", self.pwm_slope)),
            ("motor", "kappa", format!("{:.5e}", self.kappa)),
            ("motor", "tau_up", format!("{:.4}", self.tau_up)),
            ("motor", "tau_down", format!("{:.4}", self.tau_down)),
            (
                "motor",
                "high_throttle_thrust_loss",
                format!("{:.3}", self.high_throttle_thrust_loss),
            ),
            ("aero", "rotor_radius", format!("{:.5}", self.rotor_radius)),
            (
                "imu",
                "hover_rotor_speed",
                format!("{:.1}", self.hover_omega),
            ),
            (
                "battery",
                "power_coeff",
                format!("{:.4e}", self.power_coeff),
            ),
            (
                "air",
                "wind",
                format!("[{:.3}, {:.3}, 0.0]", self.wind[0], self.wind[1]),
            ),
            (
                "air",
                "turbulence_sigma",
                format!("{:.3}", self.turbulence_sigma),
            ),
            (
                "air",
                "gust_rate_per_min",
                format!("{:.2}", self.gust_rate_per_min),
            ),
        ]
    }
}

/// Replaces `key = value` lines of the given `[section]`s of a TOML text, keeping comments and
/// every other line; a key that is not there is an error.
pub fn set_section_keys(text: &str, values: &[(&str, &str, String)]) -> Result<String, String> {
    let mut out = String::with_capacity(text.len());
    let mut seen = vec![false; values.len()];
    let mut section = String::new();
    for line in text.split_inclusive('\n') {
        let t = line.trim_start();
        if let Some(s) = t.strip_prefix('[').filter(|_| !t.starts_with("[[")) {
            section = s.split(']').next().unwrap_or("").trim().to_string();
        }
        let found = values.iter().position(|(s, k, _)| {
            *s == section
                && t.strip_prefix(k)
                    .is_some_and(|r| r.trim_start().starts_with('='))
        });
        match found {
            Some(i) => {
                let (_, k, v) = &values[i];
                let comment = t.find(" #").map(|c| t[c..].trim_end()).unwrap_or("");
                let head = format!("{k} = {v}");
                if comment.is_empty() {
                    out.push_str(&format!("{head}\n"));
                } else {
                    out.push_str(&format!("{head:<28}{comment}\n"));
                }
                seen[i] = true;
            }
            None => out.push_str(line),
        }
    }
    if let Some(i) = seen.iter().position(|s| !s) {
        return Err(format!(
            "the profile has no key `{}.{}`",
            values[i].0, values[i].1
        ));
    }
    Ok(out)
}

/// Vehicle `index`'s truth profile as TOML text (`indoor`'s with the vehicle's keys).
pub fn profile_text(index: u64) -> Result<String, String> {
    let m = Member::draw(index);
    let mut keys = m.keys();
    // the family's motors are first-order lags, up and down (indoor's may carry a quadratic term)
    if INDOOR.contains("\nlag_quadratic") {
        keys.push(("motor", "lag_quadratic", "[0.0, 0.0]".into()));
    }
    let body = set_section_keys(INDOOR, &keys)?;
    let head = format!(
        "# Plant truth profile `family:{index}`: vehicle {index} of the Crazyflie-class family \
         (plant/src/family.rs),\n# in `indoor`'s room, sensors, spreads and faults, with air of its own.\n\
         # mass {:.1} g, arm {:.1} mm, kappa {:.3e}, motor lag {:.0}/{:.0} ms, yaw ratio {:.4} m, \
         thrust/weight {:.2}\n",
        m.mass * 1e3,
        m.arm_length * 1e3,
        m.kappa,
        m.tau_up * 1e3,
        m.tau_down * 1e3,
        m.yaw_torque_ratio,
        m.thrust_to_weight
    );
    // drop indoor's own header (its first comment lines)
    let rest: String = body
        .split_inclusive('\n')
        .skip_while(|l| l.starts_with('#'))
        .collect();
    Ok(head + &rest)
}

/// Vehicle `index`'s truth profile.
pub fn profile(index: u64) -> anyhow::Result<Profile> {
    let text = profile_text(index).map_err(|e| anyhow::anyhow!("family:{index}: {e}"))?;
    let p: Profile = crate::profile::parse_toml(&text, &format!("family:{index}"))?;
    p.check()
        .map_err(|e| anyhow::anyhow!("family:{index}: {e}"))?;
    Ok(p)
}

/// The index of a `family:N` name, if it is one (an error if N is not a number).
pub fn index_of(name: &str) -> Option<anyhow::Result<u64>> {
    name.strip_prefix(PREFIX).map(|n| {
        n.parse::<u64>().map_err(|_| {
            anyhow::anyhow!("`{name}`: a family vehicle is `family:N` with N a whole number")
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_vehicle_parses_and_lies_in_the_class() {
        for i in 0..200 {
            let m = Member::draw(i);
            let p = profile(i).unwrap_or_else(|e| panic!("{e:#}"));
            assert!((0.027..=0.045).contains(&p.body.mass));
            assert!((0.030..=0.046).contains(&p.body.arm_length));
            assert!((1.6e-8..=5.5e-8).contains(&p.motor.kappa));
            assert!((0.006..=0.034).contains(&p.body.yaw_torque_ratio));
            for t in [p.motor.tau_up, p.motor.tau_down] {
                assert!((0.020..=0.140).contains(&t), "lag {t}");
            }
            // the TOML carries the drawn numbers (to their printed digits)
            assert!((p.motor.kappa / m.kappa - 1.0).abs() < 1e-4);
            assert!((p.body.inertia[2][2] / m.inertia[2] - 1.0).abs() < 1e-3);
            // full PWM lifts 1.9–2.6 times the weight
            let om = p.omega_from_pwm(255.0);
            let tw = 4.0 * p.motor.kappa * om * om / (p.body.mass * GRAVITY);
            assert!((1.89..=2.61).contains(&tw), "T/W {tw}");
            // inertia follows m·l²: within the shape factor of the course vehicle's
            let ref_i = 16e-6 * (p.body.mass / 0.032) * (p.body.arm_length / 0.033).powi(2);
            assert!((0.79..=1.21).contains(&(p.body.inertia[0][0] / ref_i)));
            // indoor's sensors, spreads and faults
            let indoor = Profile::named("indoor").unwrap();
            assert_eq!(p.spread, indoor.spread);
            assert_eq!(p.range.outlier_rate, indoor.range.outlier_rate);
            assert!(p.air.turbulence_sigma >= 0.05 && p.air.turbulence_sigma <= 0.2);
        }
    }

    #[test]
    fn the_family_spans_its_ranges_and_a_vehicle_is_its_index() {
        assert_eq!(Member::draw(7), Member::draw(7));
        assert_ne!(Member::draw(7), Member::draw(8));
        let ms: Vec<Member> = (0..100).map(Member::draw).collect();
        let span = |f: fn(&Member) -> f64| {
            let v: Vec<f64> = ms.iter().map(f).collect();
            (
                v.iter().cloned().fold(f64::INFINITY, f64::min),
                v.iter().cloned().fold(0.0, f64::max),
            )
        };
        let (lo, hi) = span(|m| m.mass);
        assert!(lo < 0.029 && hi > 0.043, "mass {lo}..{hi}");
        let (lo, hi) = span(|m| m.tau_up);
        assert!(lo < 0.025 && hi > 0.115, "lag {lo}..{hi}");
        let (lo, hi) = span(|m| m.kappa);
        assert!(lo < 2.0e-8 && hi > 4.5e-8, "κ {lo}..{hi}");
    }

    #[test]
    fn family_names_parse_and_a_bad_index_is_an_error() {
        assert_eq!(index_of("family:12").unwrap().unwrap(), 12);
        assert!(index_of("indoor").is_none());
        assert!(index_of("family:x").unwrap().is_err());
        let e = set_section_keys("[a]\nx = 1\n", &[("a", "y", "2".into())]).unwrap_err();
        assert!(e.contains("a.y"), "{e}");
        // a key of another section is not replaced
        let t = set_section_keys("[a]\nx = 1\n[b]\nx = 1\n", &[("b", "x", "2".into())]).unwrap();
        assert_eq!(t, "[a]\nx = 1\n[b]\nx = 2\n");
    }
}
