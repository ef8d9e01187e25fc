//! The attitude cascade's loop shaping: the phase margins of the rate and angle loops through
//! the motors' lag and the loop's delay, and the common factor by which a vehicle's time
//! constants slow to keep a margin ([`crate::AttitudeControl::phase_margin_deg`]).

/// The phase margins (rate loop, angle loop), deg, of the cascade with time constants
/// `tau_rate` and `tau_angle` on a body whose commanded angular acceleration arrives through a
/// first-order motor lag `motor_tau` and a delay `delay`:
/// L_r = e^(−sd)/(τ_r s (τ_m s + 1)), and L_a = L_r/(1 + L_r) · 1/(τ_a s) (the angle is the
/// rate's integral, the estimate taken as the true angle). Each margin is 180° plus the
/// loop's phase at its last crossover of |L| = 1 (the angle loop's gain can peak above 1 where
/// the rate loop rings).
pub fn cascade_margins(tau_rate: f64, tau_angle: f64, motor_tau: f64, delay: f64) -> (f64, f64) {
    let c = Cascade {
        tau_rate,
        tau_angle,
        motor_tau,
        delay,
    };
    (margin(|w| c.rate(w)), margin(|w| c.angle(w)))
}

/// The cascade's loops (written so that a port computes them to the bit: squares as
/// products, no hypot or powi).
struct Cascade {
    tau_rate: f64,
    tau_angle: f64,
    motor_tau: f64,
    delay: f64,
}

impl Cascade {
    /// |L_r| and its phase at ω.
    fn rate(&self, w: f64) -> (f64, f64) {
        let x = w * self.motor_tau;
        let m = 1.0 / (w * self.tau_rate * (1.0 + x * x).sqrt());
        (m, -0.5 * std::f64::consts::PI - x.atan() - w * self.delay)
    }

    /// |L_a| and its phase at ω.
    fn angle(&self, w: f64) -> (f64, f64) {
        let (m, p) = self.rate(w);
        let (re, im) = (1.0 + m * p.cos(), m * p.sin());
        let mag = m / (re * re + im * im).sqrt() / (w * self.tau_angle);
        (mag, p - im.atan2(re) - 0.5 * std::f64::consts::PI)
    }
}

/// The phase margin of a loop given by its (|L|, phase) at ω, deg: at the last point with
/// |L| ≥ 1 on a grid 5 % apart from 0.1 rad/s to 1e4, refined by bisection up to the next.
fn margin(l: impl Fn(f64) -> (f64, f64)) -> f64 {
    let (mut w, mut last) = (0.1, None);
    for _ in 0..237 {
        if l(w).0 >= 1.0 {
            last = Some(w);
        }
        w *= 1.05;
    }
    let Some(lo) = last else { return 180.0 };
    let (mut lo, mut hi) = (lo, lo * 1.05);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if l(mid).0 >= 1.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    180.0 + l(0.5 * (lo + hi)).1 * (180.0 / std::f64::consts::PI)
}

/// The smallest factor f ≥ 1 by which the time constants `tau_rate` and `tau_angle` slow so
/// that the cascade's outer loop keeps `margin_deg` ([`cascade_margins`]: the angle loop, whose
/// margin is the rate loop's too, as it closes through it and peaks where that rings); 1 when
/// it does as given, the margin is 0 or a time constant is not positive.
pub fn cascade_scale(
    tau_rate: f64,
    tau_angle: f64,
    motor_tau: f64,
    delay: f64,
    margin_deg: f64,
) -> f64 {
    let ok = |f: f64| {
        let c = Cascade {
            tau_rate: tau_rate * f,
            tau_angle: tau_angle * f,
            motor_tau,
            delay,
        };
        margin(|w| c.angle(w)) >= margin_deg
    };
    // (a loop flown with a sign flipped on purpose, as experiments do, is flown as given)
    if margin_deg <= 0.0 || tau_rate <= 0.0 || tau_angle <= 0.0 || ok(1.0) {
        return 1.0;
    }
    let mut hi = 2.0;
    while !ok(hi) && hi < 1e3 {
        hi *= 2.0;
    }
    let mut lo = hi / 2.0;
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}
