//! The air of the room: a steady wind, Dryden-type turbulence and discrete 1-cosine gusts. The
//! plant's rotor drag acts on the velocity relative to this air (world frame).
//!
//! * Turbulence: one shaping filter per world axis on white noise, after MIL-F-8785C's
//!   low-altitude Dryden model: the horizontal components (u along x, v along y) with the
//!   first-order longitudinal and the second-order lateral form, the vertical (w) second-order.
//!   Length scales from the height h: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (h in
//!   feet), both bounded below by `turbulence_length_min` and above by the room; intensities
//!   σ_u = σ_v = `turbulence_sigma`, σ_w = σ_u·(0.177 + 0.000823 h)^0.4 (the same model's ratio).
//!   Time scales T = L / V with V = `turbulence_speed`, the speed of the draft past the vehicle
//!   (a hovering vehicle has no airspeed of its own for Taylor's frozen-field argument).
//! * Gusts: Poisson arrivals at `gust_rate_per_min`, each a horizontal 1-cosine pulse
//!   v(t) = V/2·(1 − cos(2π t / T)) of amplitude V and duration T drawn uniformly from the
//!   profile's ranges, in a uniformly drawn direction.
//!
//! Seeded on a random stream of its own, so that the rest of the plant draws the same numbers
//! whether the air moves or not.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Feet per metre (the Dryden model's scale laws are written in feet).
const FT_PER_M: f64 = 3.280_84;
/// The fastest air an indoor profile may ask for (steady + 3σ turbulence + strongest gust), m/s:
/// beyond this it is not a room but a wind tunnel, and the rotor-drag model does not hold.
pub const MAX_INDOOR_AIR_M_S: f64 = 5.0;

/// The `[air]` section of a truth profile. Absent: still air.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AirProfile {
    /// Steady wind, world frame, m/s.
    #[serde(default)]
    pub wind: [f64; 3],
    /// σ of the horizontal turbulence (u, v), m/s; 0 turns turbulence off.
    #[serde(default)]
    pub turbulence_sigma: f64,
    /// Speed of the draft past the vehicle for the time scales T = L / V, m/s.
    #[serde(default = "default_speed")]
    pub turbulence_speed: f64,
    /// Smallest length scale, m (the Dryden laws go to zero at the floor).
    #[serde(default = "default_length_min")]
    pub turbulence_length_min: f64,
    /// Mean number of gusts per minute; 0 turns gusts off.
    #[serde(default)]
    pub gust_rate_per_min: f64,
    /// Gust amplitude range [min, max], m/s.
    #[serde(default)]
    pub gust_speed: [f64; 2],
    /// Gust duration range [min, max], s.
    #[serde(default = "default_gust_duration")]
    pub gust_duration_s: [f64; 2],
}

impl Default for AirProfile {
    /// Still air (the serde defaults of every key).
    fn default() -> Self {
        AirProfile {
            wind: [0.0; 3],
            turbulence_sigma: 0.0,
            turbulence_speed: default_speed(),
            turbulence_length_min: default_length_min(),
            gust_rate_per_min: 0.0,
            gust_speed: [0.0; 2],
            gust_duration_s: default_gust_duration(),
        }
    }
}

fn default_speed() -> f64 {
    0.5
}
fn default_length_min() -> f64 {
    0.3
}
fn default_gust_duration() -> [f64; 2] {
    [1.0, 3.0]
}

impl AirProfile {
    /// Whether any air moves.
    pub fn active(&self) -> bool {
        self.wind.iter().any(|w| *w != 0.0) || self.turbulence_sigma > 0.0 || self.gusts()
    }

    fn gusts(&self) -> bool {
        self.gust_rate_per_min > 0.0 && self.gust_speed[1] > 0.0
    }

    /// Physical sanity; errors name the key.
    pub fn check(&self) -> Result<(), String> {
        let nonneg = [
            ("air.turbulence_sigma", self.turbulence_sigma),
            ("air.gust_rate_per_min", self.gust_rate_per_min),
            ("air.gust_speed[0]", self.gust_speed[0]),
            ("air.gust_speed[1]", self.gust_speed[1]),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("key `{k}` must be a number ≥ 0, got {v}"));
            }
        }
        for (k, v) in [
            ("air.turbulence_speed", self.turbulence_speed),
            ("air.turbulence_length_min", self.turbulence_length_min),
            ("air.gust_duration_s[0]", self.gust_duration_s[0]),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("key `{k}` must be a positive number, got {v}"));
            }
        }
        if self.gust_speed[1] < self.gust_speed[0] {
            return Err("key `air.gust_speed` must be [min, max] with min ≤ max".into());
        }
        if !(self.gust_duration_s[1] >= self.gust_duration_s[0]) {
            return Err("key `air.gust_duration_s` must be [min, max] with min ≤ max".into());
        }
        if self.wind.iter().any(|w| !w.is_finite()) {
            return Err("key `air.wind` must be three finite numbers".into());
        }
        let steady = self.wind.iter().map(|w| w * w).sum::<f64>().sqrt();
        let worst = steady + 3.0 * self.turbulence_sigma + self.gust_speed[1];
        if worst > MAX_INDOOR_AIR_M_S {
            return Err(format!(
                "key `air.wind`: steady {steady:.2} m/s + 3σ turbulence + strongest gust = {worst:.2} m/s \
                 is faster than a room allows ({MAX_INDOOR_AIR_M_S} m/s)"
            ));
        }
        Ok(())
    }
}

/// One gust in progress.
#[derive(Debug, Clone, Copy)]
struct Gust {
    start_s: f64,
    duration_s: f64,
    /// Amplitude times the horizontal unit direction, m/s.
    peak: [f64; 2],
}

/// The air's state: turbulence filter states and the gust schedule.
#[derive(Debug, Clone)]
pub struct Air {
    p: AirProfile,
    rng: ChaCha8Rng,
    /// Longitudinal (x) first-order state, in units of σ.
    u: f64,
    /// Second-order states (x1, x2) of the lateral (y) and vertical (z) filters, unit variance x1.
    v: [f64; 2],
    w: [f64; 2],
    /// Room bound on the length scales, m.
    length_max: f64,
    next_gust_s: f64,
    gust: Option<Gust>,
    /// The air velocity of the current tick, world frame, m/s.
    now: [f64; 3],
}

/// Output scale of the second-order Dryden form y = √3·x1 + (1 − √3)·x2 (the filter
/// (1 + √3 T s)/(1 + T s)²) realised as x1' = a·x1 + √(1 − a²)·n, x2' = a·x2 + (1 − a)·x1:
/// the stationary σ of y for unit-variance x1, from the discrete Lyapunov equation
/// (P12 = a/(1 + a), P22 = (1 + a²)/(1 + a)²).
fn second_order_sigma(a: f64) -> f64 {
    let (c1, c2) = (3f64.sqrt(), 1.0 - 3f64.sqrt());
    let p12 = a / (1.0 + a);
    let p22 = (1.0 + a * a) / ((1.0 + a) * (1.0 + a));
    (c1 * c1 + 2.0 * c1 * c2 * p12 + c2 * c2 * p22).sqrt()
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

impl Air {
    /// The air of a profile, seeded on its own stream of `seed`. `room_min` bounds the length
    /// scales (the smallest horizontal size of the room, m).
    pub fn new(p: &AirProfile, seed: u64, room_min: f64) -> Air {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(crate::streams::AIR);
        let mut a = Air {
            p: p.clone(),
            rng,
            u: 0.0,
            v: [0.0; 2],
            w: [0.0; 2],
            length_max: room_min.max(p.turbulence_length_min),
            next_gust_s: f64::INFINITY,
            gust: None,
            now: p.wind,
        };
        if p.turbulence_sigma > 0.0 {
            // start in the stationary distribution
            a.u = gauss(&mut a.rng);
            for s in [&mut a.v, &mut a.w] {
                s[0] = gauss(&mut a.rng);
                s[1] = s[0];
            }
        }
        if p.gusts() {
            a.next_gust_s = a.arrival(0.0);
        }
        a
    }

    fn arrival(&mut self, after_s: f64) -> f64 {
        let rate = self.p.gust_rate_per_min / 60.0;
        let u: f64 = self.rng.random::<f64>();
        after_s - (1.0 - u).ln() / rate
    }

    /// Turbulence length scales (L_u = L_v, L_w) at height `h`, m.
    pub fn length_scales(&self, h: f64) -> (f64, f64) {
        let h_ft = (h.max(0.0) * FT_PER_M).max(1e-3);
        let lw = h.clamp(self.p.turbulence_length_min, self.length_max);
        let lu = (h_ft / (0.177 + 0.000823 * h_ft).powf(1.2) / FT_PER_M)
            .clamp(self.p.turbulence_length_min, self.length_max);
        (lu, lw)
    }

    /// σ of the vertical turbulence at height `h` (MIL-F-8785C's ratio to the horizontal).
    pub fn sigma_w(&self, h: f64) -> f64 {
        let h_ft = (h.max(0.0) * FT_PER_M).max(1e-3);
        self.p.turbulence_sigma * (0.177 + 0.000823 * h_ft).powf(0.4)
    }

    /// Advances the air by `dt` to time `t_s` at the vehicle's height `h`; returns the air
    /// velocity (world frame) for the next `dt`.
    pub fn step(&mut self, t_s: f64, dt: f64, h: f64) -> [f64; 3] {
        let mut out = self.p.wind;
        if self.p.turbulence_sigma > 0.0 {
            let (lu, lw) = self.length_scales(h);
            let speed = self.p.turbulence_speed;
            let (au, aw) = ((-dt * speed / lu).exp(), (-dt * speed / lw).exp());
            self.u = au * self.u + (1.0 - au * au).sqrt() * gauss(&mut self.rng);
            for (s, a) in [(&mut self.v, au), (&mut self.w, aw)] {
                let x1 = s[0];
                s[0] = a * x1 + (1.0 - a * a).sqrt() * gauss(&mut self.rng);
                s[1] = a * s[1] + (1.0 - a) * x1;
            }
            let y = |s: &[f64; 2], a: f64| {
                (3f64.sqrt() * s[0] + (1.0 - 3f64.sqrt()) * s[1]) / second_order_sigma(a)
            };
            let sig = self.p.turbulence_sigma;
            out[0] += sig * self.u;
            out[1] += sig * y(&self.v, au);
            out[2] += self.sigma_w(h) * y(&self.w, aw);
        }
        if self.gust.is_none() && t_s >= self.next_gust_s {
            let (vmin, vmax) = (self.p.gust_speed[0], self.p.gust_speed[1]);
            let (dmin, dmax) = (self.p.gust_duration_s[0], self.p.gust_duration_s[1]);
            let amp = vmin + (vmax - vmin) * self.rng.random::<f64>();
            let dur = dmin + (dmax - dmin) * self.rng.random::<f64>();
            let dir = std::f64::consts::TAU * self.rng.random::<f64>();
            self.gust = Some(Gust {
                start_s: self.next_gust_s,
                duration_s: dur,
                peak: [amp * dir.cos(), amp * dir.sin()],
            });
        }
        if let Some(g) = self.gust {
            let tau = (t_s - g.start_s) / g.duration_s;
            if tau >= 1.0 {
                self.gust = None;
                self.next_gust_s = self.arrival(g.start_s + g.duration_s);
            } else {
                let s = 0.5 * (1.0 - (std::f64::consts::TAU * tau).cos());
                out[0] += g.peak[0] * s;
                out[1] += g.peak[1] * s;
            }
        }
        self.now = out;
        out
    }

    /// The air velocity of the current tick, world frame, m/s.
    pub fn velocity(&self) -> [f64; 3] {
        self.now
    }

    /// The gust in progress: (start s, duration s, peak amplitude m/s).
    pub fn gust(&self) -> Option<(f64, f64, f64)> {
        self.gust
            .map(|g| (g.start_s, g.duration_s, g.peak[0].hypot(g.peak[1])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn turbulent() -> AirProfile {
        AirProfile {
            turbulence_sigma: 0.3,
            turbulence_speed: 0.5,
            turbulence_length_min: 0.3,
            ..Default::default()
        }
    }

    fn series(p: &AirProfile, h: f64, n: usize) -> Vec<[f64; 3]> {
        let mut a = Air::new(p, 11, 3.0);
        let dt = 0.002;
        (0..n).map(|k| a.step(k as f64 * dt, dt, h)).collect()
    }

    fn sigma(x: &[f64]) -> f64 {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt()
    }

    /// Autocorrelation of `x` at `lag` samples.
    fn autocorr(x: &[f64], lag: usize) -> f64 {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        let var: f64 = x.iter().map(|v| (v - m).powi(2)).sum();
        let c: f64 = (0..x.len() - lag)
            .map(|i| (x[i] - m) * (x[i + lag] - m))
            .sum();
        c / var
    }

    #[test]
    fn turbulence_has_the_profiles_sigma_and_the_dryden_correlation_time() {
        let p = turbulent();
        let h = 0.5;
        // 4000 s at 500 Hz: ~500 correlation times of the slowest (u) component
        let s = series(&p, h, 2_000_000);
        let air = Air::new(&p, 11, 3.0);
        let (lu, lw) = air.length_scales(h);
        let u: Vec<f64> = s.iter().map(|x| x[0]).collect();
        let v: Vec<f64> = s.iter().map(|x| x[1]).collect();
        let w: Vec<f64> = s.iter().map(|x| x[2]).collect();
        for (name, x, want) in [
            ("u", &u, p.turbulence_sigma),
            ("v", &v, p.turbulence_sigma),
            ("w", &w, air.sigma_w(h)),
        ] {
            let got = sigma(x);
            assert!((got / want - 1.0).abs() < 0.08, "σ_{name} {got} vs {want}");
        }
        // first-order u: correlation e^{-1} at one time scale T = L/V
        let tu = lu / p.turbulence_speed;
        let r = autocorr(&u, (tu / 0.002) as usize);
        assert!((r - (-1f64).exp()).abs() < 0.08, "u at T: {r}");
        // the second-order w: (1 + √3 T s)/(1 + T s)² has R(τ) = e^{-τ/T}(1 − τ/(2T))
        let tw = lw / p.turbulence_speed;
        let r = autocorr(&w, (tw / 0.002) as usize);
        let want = (-1f64).exp() * 0.5;
        assert!((r - want).abs() < 0.06, "w at T: {r} vs {want}");
        // vertical weaker than horizontal near the floor (MIL-F-8785C ratio)
        assert!(air.sigma_w(h) < p.turbulence_sigma);
        assert!(lu > lw, "{lu} {lw}");
    }

    #[test]
    fn length_scales_follow_height_within_the_room() {
        let a = Air::new(&turbulent(), 1, 3.0);
        let (lu1, lw1) = a.length_scales(0.5);
        let (lu2, lw2) = a.length_scales(1.5);
        assert!(
            lw2 > lw1 && (lw1 - 0.5).abs() < 1e-12,
            "L_w = h: {lw1} {lw2}"
        );
        assert!(lu2 >= lu1 && lu2 <= 3.0, "{lu1} {lu2}");
        assert_eq!(a.length_scales(0.0).1, 0.3, "bounded below at the floor");
    }

    #[test]
    fn gusts_are_one_minus_cosine_pulses_at_the_profiles_rate() {
        let p = AirProfile {
            gust_rate_per_min: 6.0,
            gust_speed: [1.0, 1.0],
            gust_duration_s: [2.0, 2.0],
            ..Default::default()
        };
        let mut a = Air::new(&p, 5, 3.0);
        let dt = 0.002;
        let (mut starts, mut peak, mut prev_in) = (0, 0.0f64, false);
        let n = (3600.0 / dt) as usize;
        for k in 0..n {
            let v = a.step(k as f64 * dt, dt, 0.5);
            let s = v[0].hypot(v[1]);
            peak = peak.max(s);
            let inside = a.gust().is_some();
            if inside && !prev_in {
                starts += 1;
            }
            prev_in = inside;
            assert!(v[2] == 0.0 && s <= 1.0 + 1e-12);
        }
        // one hour at 6 per minute (while no gust is in progress): ~ 3600 / (10 + 2) = 300
        assert!((250..350).contains(&starts), "{starts} gusts");
        assert!((peak - 1.0).abs() < 1e-3, "peak {peak}");
    }

    #[test]
    fn a_gust_rises_and_falls_as_one_minus_cosine() {
        let p = AirProfile {
            gust_rate_per_min: 60.0,
            gust_speed: [2.0, 2.0],
            gust_duration_s: [1.0, 1.0],
            ..Default::default()
        };
        let mut a = Air::new(&p, 9, 3.0);
        let dt = 0.002;
        let mut k = 0;
        while a.gust().is_none() {
            a.step(k as f64 * dt, dt, 0.5);
            k += 1;
        }
        let (start, dur, amp) = a.gust().unwrap();
        assert_eq!((dur, amp), (1.0, 2.0));
        loop {
            let t = k as f64 * dt;
            let v = a.step(t, dt, 0.5);
            if a.gust().is_none() {
                break;
            }
            let want = amp * 0.5 * (1.0 - (std::f64::consts::TAU * (t - start) / dur).cos());
            assert!((v[0].hypot(v[1]) - want).abs() < 1e-9);
            k += 1;
        }
    }

    #[test]
    fn still_air_is_the_steady_wind_and_draws_nothing() {
        let p = AirProfile {
            wind: [0.2, -0.1, 0.0],
            ..Default::default()
        };
        let mut a = Air::new(&p, 3, 3.0);
        for k in 0..1000 {
            assert_eq!(a.step(k as f64 * 0.002, 0.002, 0.5), [0.2, -0.1, 0.0]);
        }
        assert!(!AirProfile::default().active());
    }

    #[test]
    fn bad_air_is_refused_naming_the_key() {
        let mut p = turbulent();
        p.turbulence_sigma = -0.1;
        assert!(p.check().unwrap_err().contains("air.turbulence_sigma"));
        let p = AirProfile {
            wind: [4.0, 3.5, 0.0],
            ..Default::default()
        };
        let e = p.check().unwrap_err();
        assert!(
            e.contains("air.wind") && e.contains("faster than a room"),
            "{e}"
        );
    }
}
