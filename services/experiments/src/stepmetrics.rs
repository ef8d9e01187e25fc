//! Step-response metrics (0→90 % rise time, overshoot, settling time), the doubling time of an
//! exponentially growing signal, and the linearized attitude loop's predictions.

/// Metrics of a step from `y0` to `target` starting at `t0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepMetrics {
    /// Time from the step until the response first reaches 90 % of the step, s.
    pub rise_s: Option<f64>,
    /// Largest excursion beyond the target, % of the step.
    pub overshoot_pct: f64,
    /// Time from the step after which the response stays within `band` (fraction of the step)
    /// of the target, s; `None` if it never settles within the samples.
    pub settling_s: Option<f64>,
}

/// Metrics of `points` (t, y), ordered by t, for a step at `t0` from `y0` to `target`.
/// Samples before `t0` are ignored. The rise time is interpolated between samples.
pub fn step_metrics(
    points: &[(f64, f64)],
    t0: f64,
    y0: f64,
    target: f64,
    band: f64,
) -> StepMetrics {
    let amp = target - y0;
    let frac = |y: f64| (y - y0) / amp;
    let pts: Vec<(f64, f64)> = points.iter().copied().filter(|p| p.0 >= t0).collect();
    let mut rise = None;
    for w in pts.windows(2) {
        let (a, b) = (frac(w[0].1), frac(w[1].1));
        if a >= 0.9 {
            rise = Some(w[0].0 - t0);
            break;
        }
        if b >= 0.9 {
            let t = w[0].0 + (0.9 - a) / (b - a) * (w[1].0 - w[0].0);
            rise = Some(t - t0);
            break;
        }
    }
    let peak = pts
        .iter()
        .map(|p| frac(p.1))
        .fold(f64::NEG_INFINITY, f64::max);
    let overshoot_pct = ((peak - 1.0) * 100.0).max(0.0);
    let settling_s = match pts.iter().rposition(|p| (frac(p.1) - 1.0).abs() > band) {
        None => pts.first().map(|_| 0.0),
        Some(i) if i + 1 < pts.len() => Some(pts[i + 1].0 - t0),
        Some(_) => None,
    };
    StepMetrics {
        rise_s: rise,
        overshoot_pct,
        settling_s,
    }
}

/// Doubling time of a growing signal: least-squares fit of ln|y| against t over the first
/// stretch where |y| climbs from `lo` to `hi`. Returns (doubling time s, growth rate 1/s, R²).
pub fn doubling_time(points: &[(f64, f64)], lo: f64, hi: f64) -> Option<(f64, f64, f64)> {
    let start = points.iter().position(|p| p.1.abs() >= lo)?;
    let end = start + points[start..].iter().position(|p| p.1.abs() >= hi)?;
    let seg: Vec<(f64, f64)> = points[start..=end]
        .iter()
        .filter(|p| p.1.abs() > 0.0)
        .map(|p| (p.0, p.1.abs().ln()))
        .collect();
    if seg.len() < 3 {
        return None;
    }
    let n = seg.len() as f64;
    let (mx, my) = (
        seg.iter().map(|p| p.0).sum::<f64>() / n,
        seg.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = seg.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = seg.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let syy: f64 = seg.iter().map(|p| (p.1 - my).powi(2)).sum();
    let slope = sxy / sxx;
    if !(slope > 0.0) {
        return None;
    }
    let r2 = if syy > 0.0 {
        sxy * sxy / (sxx * syy)
    } else {
        1.0
    };
    Some((std::f64::consts::LN_2 / slope, slope, r2))
}

/// Roots of a real polynomial c[0]·sⁿ + … + c[n] (Durand–Kerner), as (re, im).
pub fn poly_roots(c: &[f64]) -> Vec<(f64, f64)> {
    use num_complex_lite::C;
    let n = c.len() - 1;
    let lead = c[0];
    let c: Vec<f64> = c.iter().map(|x| x / lead).collect();
    let mut z: Vec<C> = (0..n).map(|k| C(0.4, 0.9).powi(k as i32)).collect();
    let scale = c.iter().skip(1).map(|x| x.abs()).fold(1.0, f64::max);
    for zi in z.iter_mut() {
        *zi = zi.scale(scale);
    }
    for _ in 0..5000 {
        let mut delta: f64 = 0.0;
        for i in 0..n {
            let mut p = C(1.0, 0.0);
            for &ck in c.iter().skip(1) {
                p = p.mul(z[i]).add(C(ck, 0.0));
            }
            let mut d = C(1.0, 0.0);
            for j in 0..n {
                if j != i {
                    d = d.mul(z[i].sub(z[j]));
                }
            }
            let step = p.div(d);
            z[i] = z[i].sub(step);
            delta = delta.max(step.abs() / (1.0 + z[i].abs()));
        }
        if delta < 1e-14 {
            break;
        }
    }
    z.into_iter().map(|c| (c.0, c.1)).collect()
}

/// Characteristic polynomial of one tilt axis of the cascaded loop: rigid body J·θ̈ = M, moment
/// through a first-order motor lag `tau_m`, α = ((θd − θ)/τa − ω)/τr, and a loop delay `delay`
/// (two first-order Padé sections). `tau_rate` may be negative (a destabilizing rate gain).
pub fn attitude_loop_poly(tau_m: f64, tau_rate: f64, tau_angle: f64, delay: f64) -> Vec<f64> {
    let mut a = vec![tau_m, 1.0, 0.0, 0.0];
    let mut b = vec![1.0 / tau_rate, 1.0 / (tau_angle * tau_rate)];
    for _ in 0..2 {
        a = pmul(&a, &[delay / 4.0, 1.0]);
        b = pmul(&b, &[-delay / 4.0, 1.0]);
    }
    padd(&a, &b)
}

/// The root with the largest real part of the loop above (re, im): re > 0 is unstable.
pub fn dominant_root(tau_m: f64, tau_rate: f64, tau_angle: f64, delay: f64) -> (f64, f64) {
    poly_roots(&attitude_loop_poly(tau_m, tau_rate, tau_angle, delay))
        .into_iter()
        .map(|(r, i)| (r, i.abs()))
        .fold(
            (f64::NEG_INFINITY, 0.0),
            |a, b| if b.0 > a.0 { b } else { a },
        )
}

fn pmul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut r = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            r[i + j] += x * y;
        }
    }
    r
}

fn padd(a: &[f64], b: &[f64]) -> Vec<f64> {
    let n = a.len().max(b.len());
    let mut r = vec![0.0; n];
    for (i, x) in a.iter().enumerate() {
        r[n - a.len() + i] += x;
    }
    for (i, x) in b.iter().enumerate() {
        r[n - b.len() + i] += x;
    }
    r
}

/// Just enough complex arithmetic for the root finder.
mod num_complex_lite {
    #[derive(Debug, Clone, Copy)]
    pub struct C(pub f64, pub f64);
    impl C {
        pub fn add(self, o: C) -> C {
            C(self.0 + o.0, self.1 + o.1)
        }
        pub fn sub(self, o: C) -> C {
            C(self.0 - o.0, self.1 - o.1)
        }
        pub fn mul(self, o: C) -> C {
            C(self.0 * o.0 - self.1 * o.1, self.0 * o.1 + self.1 * o.0)
        }
        pub fn div(self, o: C) -> C {
            let d = o.0 * o.0 + o.1 * o.1;
            C(
                (self.0 * o.0 + self.1 * o.1) / d,
                (self.1 * o.0 - self.0 * o.1) / d,
            )
        }
        pub fn abs(self) -> f64 {
            self.0.hypot(self.1)
        }
        pub fn scale(self, s: f64) -> C {
            C(self.0 * s, self.1 * s)
        }
        pub fn powi(self, k: i32) -> C {
            (0..k).fold(C(1.0, 0.0), |a, _| a.mul(self))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_metrics_of_a_known_second_order_response() {
        // y = 1 − e^{−ζωt}(cos ωd t + ζ/√(1−ζ²) sin ωd t): overshoot e^{−πζ/√(1−ζ²)}
        let (zeta, wn) = (0.5f64, 10.0f64);
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let t0 = 1.0;
        let pts: Vec<(f64, f64)> = (0..4000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let tau = t - t0;
                let y = if tau < 0.0 {
                    0.0
                } else {
                    1.0 - (-zeta * wn * tau).exp()
                        * ((wd * tau).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * tau).sin())
                };
                (t, 30.0 * y)
            })
            .collect();
        let m = step_metrics(&pts, t0, 0.0, 30.0, 0.02);
        let os = 100.0 * (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
        assert!((m.overshoot_pct - os).abs() < 0.05, "{m:?} vs {os}");
        // 90 % of the step is first reached at the root of y(t) = 0.9 (bisection here)
        let y = |tau: f64| {
            1.0 - (-zeta * wn * tau).exp()
                * ((wd * tau).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * tau).sin())
        };
        let (mut lo, mut hi) = (0.0, std::f64::consts::PI / wd);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if y(mid) < 0.9 {
                lo = mid
            } else {
                hi = mid
            }
        }
        assert!((m.rise_s.unwrap() - lo).abs() < 1e-4, "{m:?} vs {lo}");
        // 2 % settling of the envelope ≈ ln(0.02·√(1−ζ²))/(−ζωn)
        let ts = m.settling_s.unwrap();
        assert!(ts > 0.5 && ts < 0.9, "{m:?}");
    }

    #[test]
    fn first_order_step_rises_in_ln10_tau_without_overshoot() {
        let tau = 0.1;
        let pts: Vec<(f64, f64)> = (0..3000)
            .map(|k| {
                let t = k as f64 * 5e-4;
                (t, 5.0 + 10.0 * (1.0 - (-t / tau).exp()))
            })
            .collect();
        let m = step_metrics(&pts, 0.0, 5.0, 15.0, 0.02);
        assert!((m.rise_s.unwrap() - tau * 10f64.ln()).abs() < 1e-4, "{m:?}");
        assert_eq!(m.overshoot_pct, 0.0);
        assert!(
            (m.settling_s.unwrap() - tau * 50f64.ln()).abs() < 1e-3,
            "{m:?}"
        );
        // a response that never reaches 90 % has no rise time and does not settle
        let slow: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, 5.0 + (p.1 - 5.0) * 0.5)).collect();
        let m = step_metrics(&slow, 0.0, 5.0, 15.0, 0.02);
        assert_eq!(m.rise_s, None);
        assert_eq!(m.settling_s, None);
    }

    #[test]
    fn doubling_time_of_a_synthetic_exponential() {
        // noise-free: exact; with a sign flip and a flat start it picks the growing stretch
        let td = 0.022;
        let pts: Vec<(f64, f64)> = (0..400)
            .map(|k| {
                let t = k as f64 * 2e-3;
                let y = if t < 0.1 {
                    1e-3
                } else {
                    -1e-3 * (std::f64::consts::LN_2 * (t - 0.1) / td).exp()
                };
                (t, y)
            })
            .collect();
        let (d, rate, r2) = doubling_time(&pts, 2e-3, 1.0).unwrap();
        assert!((d - td).abs() < 1e-9, "{d}");
        assert!((rate - std::f64::consts::LN_2 / td).abs() < 1e-6);
        assert!(r2 > 0.999999);
        // a decaying signal has no doubling time
        let dec: Vec<(f64, f64)> = (0..100).map(|k| (k as f64, (-(k as f64)).exp())).collect();
        assert!(doubling_time(&dec, 1e-3, 10.0).is_none());
    }

    #[test]
    fn loop_roots_match_the_closed_form_without_lag() {
        // τm = 0, no delay: s² + s/τr + 1/(τa τr) = 0
        let (tr, ta) = (0.035, 0.097);
        let (re, im) = dominant_root(1e-9, tr, ta, 1e-9);
        let disc = 1.0 / (tr * tr) - 4.0 / (ta * tr);
        let expect = if disc >= 0.0 {
            (-1.0 / tr + disc.sqrt()) / 2.0
        } else {
            -0.5 / tr
        };
        assert!(
            (re - expect).abs() < 1e-3 * expect.abs(),
            "{re} {im} vs {expect}"
        );
        // an inverted rate gain is unstable with a real positive root
        let (re, im) = dominant_root(0.03, -0.035, ta, 0.003);
        assert!(re > 10.0 && im.abs() < 1e-6, "{re} {im}");
        let r = poly_roots(&[1.0, -6.0, 11.0, -6.0]);
        let mut re: Vec<f64> = r.iter().map(|x| x.0).collect();
        re.sort_by(f64::total_cmp);
        assert!((re[0] - 1.0).abs() < 1e-9 && (re[2] - 3.0).abs() < 1e-9);
    }
}
