//! The plant's sensors: the IMU (1 kHz, delivered as the mean of two samples), the range
//! sensor, the optical-flow sensor, the battery voltage and the motor stand's tachometer, with
//! their noise, quality and faults.

use crate::faults::Sensor;
use crate::profile::RangeSigma;
use crate::sim::{euler_of, gauss, up_z, BatteryMsg, Frame, Plant, Rig};
use ipc_types::*;
use rand::Rng;

impl Plant {
    /// One 1 kHz IMU sample, accumulated into the tick's mean.
    pub(crate) fn sample_imu(&mut self) {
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
            if self.imbalanced {
                // a propeller's imbalance: a force rotating with its rotor, ∝ Ω_r², rocking
                // the body at the rotor's own speed
                for r in 0..4 {
                    let s = (self.omega[r] / imu.hover_rotor_speed).powi(2);
                    let (sn, cs) = self.rotor_angle[r].sin_cos();
                    let (ea, eg) = (
                        self.imp.imbalance_accel[r] * s,
                        self.imp.imbalance_gyro[r] * s,
                    );
                    acc.x += ea * cs;
                    acc.y += ea * sn;
                    gyro.x += eg * cs;
                    gyro.y += eg * sn;
                }
            }
        }
        // mounting, misalignment and scale factors (identity on the ideal vehicle)
        let g = self.imp.gyro_map * gyro;
        let a = self.imp.accel_map * acc;
        let (sg, sa, n) = &mut self.imu_acc;
        for i in 0..3 {
            sg[i] += g[i];
            sa[i] += a[i];
        }
        *n += 1;
    }

    /// Integrates the true optical flow over a substep (in counts).
    pub(crate) fn integrate_flow(&mut self, h: f64) {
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
    pub(crate) fn make_frame(&mut self) {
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
        let battery = BATTERY.due(tick).then(|| self.battery_sample(hdr));
        let t = self.thrusts_now();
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
            battery,
        };
    }

    /// Is `sensor` in a scheduled silent window at the current tick?
    fn silent(&self, sensor: Sensor) -> bool {
        self.opts.noise && self.profile.faults.silent(sensor, self.tick)
    }

    fn range_sample(&mut self, header: Header) -> Range {
        let rs = &self.profile.range;
        let up = up_z(&self.body.q);
        let height = if self.opts.rig == Rig::Free {
            self.body.p.z
        } else {
            1.0
        };
        // no reading when the sensor looks along the floor (R22 ≤ 0.1)
        let d = if up > 0.1 { height / up } else { f64::INFINITY };
        let sigma = match rs.sigma_model {
            RangeSigma::Linear if d <= rs.near_m => rs.sigma_near,
            RangeSigma::Linear => {
                rs.sigma_near
                    + (rs.sigma_far - rs.sigma_near)
                        * ((d - rs.near_m) / (rs.max_m - rs.near_m)).min(1.0)
            }
            RangeSigma::Vl53l1x => {
                let k = (rs.sigma_far / rs.sigma_near - 1.0).ln() / (rs.max_m - rs.near_m);
                rs.sigma_near * (1.0 + (k * (d.min(rs.max_m) - rs.near_m)).exp())
            }
        };
        let noise = if self.opts.noise {
            sigma * gauss(&mut self.rng)
        } else {
            0.0
        };
        let (mut distance_m, mut status) = if d < rs.min_m {
            (rs.min_m, range_status::TOO_LOW)
        } else if d > rs.max_m {
            (rs.max_m, range_status::OUT_OF_RANGE)
        } else {
            (d + noise, range_status::VALID)
        };
        if self.opts.noise && rs.outlier_rate > 0.0 {
            let (u, v): (f64, f64) = (self.range_rng.random(), self.range_rng.random());
            if u < rs.outlier_rate {
                // a spurious return far beyond the floor, reported as a valid reading
                distance_m = rs.outlier_m[0] + (rs.outlier_m[1] - rs.outlier_m[0]) * v;
                status = range_status::VALID;
            }
        }
        if self.silent(Sensor::Range) {
            (distance_m, status) = (0.0, range_status::NO_DATA);
        }
        Range {
            header,
            distance_m,
            status,
        }
    }

    fn flow_sample(&mut self, header: Header) -> Flow {
        let (_, tracks) = self.true_flow();
        let fl = &self.profile.flow;
        let period = ipc_types::TICK_S * FLOW.divider as f64;
        let frame = u64::from(fl.frame_every.max(1));
        self.flow_ticks += 1;
        if self.flow_ticks % frame != 0 {
            // read between two frames: no motion reported; the motion adds to the next frame
            return Flow {
                header,
                window_s: period,
                ..Default::default()
            };
        }
        let window = period * frame as f64;
        // the quality figure: the texture under the vehicle (a uniformly rich floor without a map)
        let texture = match &self.floor {
            Some(f) => f.texture(self.body.p.x, self.body.p.y),
            None => 1.0,
        };
        let squal = if tracks {
            (fl.squal_max * texture).round()
        } else {
            0.0
        };
        let mut valid = tracks && squal >= fl.min_squal;
        if self.opts.noise
            && fl.dropout_rate > 0.0
            && self.flow_rng.random::<f64>() < fl.dropout_rate
        {
            valid = false;
        }
        if self.silent(Sensor::Flow) {
            valid = false;
        }
        let sigma = match fl.noise_fit {
            Some([a, b]) => (a + b * squal).max(0.0),
            None => fl.noise_counts,
        };
        let mut counts = [0i64; 2];
        if valid {
            for i in 0..2 {
                let ideal = self.flow_frac[i] + self.flow_acc[i];
                let q = ideal.round();
                self.flow_frac[i] = ideal - q;
                let n = if self.opts.noise {
                    (sigma * gauss(&mut self.rng)).round()
                } else {
                    0.0
                };
                counts[i] = (q + n) as i64;
            }
            if self.opts.noise && fl.outlier_rate > 0.0 {
                let (u, v, w): (f64, f64, f64) = (
                    self.flow_rng.random(),
                    self.flow_rng.random(),
                    self.flow_rng.random(),
                );
                if u < fl.outlier_rate {
                    // a burst of motion that did not happen: one axis, either sign
                    let size =
                        fl.outlier_counts[0] + (fl.outlier_counts[1] - fl.outlier_counts[0]) * v;
                    let axis = (w >= 0.5) as usize;
                    let sign = if (2.0 * w).fract() < 0.5 { 1.0 } else { -1.0 };
                    counts[axis] += (sign * size).round() as i64;
                }
            }
        } else {
            self.flow_frac = [0.0; 2];
        }
        self.flow_acc = [0.0; 2];
        let c = fl.rad_per_count;
        Flow {
            header,
            flow_rad_s: [counts[0] as f64 * c / window, counts[1] as f64 * c / window],
            window_s: window,
            counts,
            valid: valid as u64,
            squal: if valid { squal as u64 } else { 0 },
        }
    }

    fn battery_sample(&mut self, header: Header) -> BatteryMsg {
        let sigma = self.profile.battery.sensor_sigma_v;
        let noise = if self.opts.noise && sigma > 0.0 {
            sigma * gauss(&mut self.battery_rng)
        } else {
            0.0
        };
        let silent = self.silent(Sensor::Battery);
        BatteryMsg {
            header,
            voltage_v: if silent {
                0.0
            } else {
                self.battery.volts() + noise
            },
            status: if silent {
                battery_status::NO_DATA
            } else {
                battery_status::VALID
            },
        }
    }
}
