//! The vehicle's four feet on the floor (`[contact.feet]`): one under each rotor, each a
//! spring and damper against the floor with regularised Coulomb friction. A vehicle whose
//! thrust is off its centre of mass pivots on the feet of one side before it lifts off, and
//! the ground holds the rest of the torque; with the rigid floor (no feet) it sits level until
//! its thrust exceeds its weight and is then released with the whole torque at once.
//!
//! The floor's surface lies the feet's reach less the static sag below z = 0 (the feet sink
//! into it by the sag under the weight), so that a level vehicle with its weight on its feet
//! rests with its centre of mass at z = 0, as on the rigid floor: heights, the ground effect
//! and the range sensor keep their meaning.

use crate::profile::{Feet as FeetProfile, GRAVITY};
use nalgebra::{Matrix3, Vector3};

/// Below this sliding speed a foot's friction is viscous (μ·N·v/SLIP_V), m/s: the regularised
/// Coulomb law, so that a standing foot holds without a stick state.
const SLIP_V: f64 = 0.01;

#[derive(Debug, Clone)]
pub(crate) struct Feet {
    /// Each foot's position from the centre of mass, body axes, m.
    r: [Vector3<f64>; 4],
    /// Stiffness (N/m) and damping (N·s/m) of one foot; friction coefficient.
    k: f64,
    c: f64,
    mu: f64,
    /// World height of the floor's surface, m.
    floor_z: f64,
    /// Centres of mass higher than this cannot touch the floor with any foot, m.
    reach: f64,
}

impl Feet {
    /// The feet of a vehicle of `mass` with rotors at ±`arm` along body x and y from the
    /// geometric centre, its centre of mass at `com` from there.
    pub(crate) fn new(p: &FeetProfile, mass: f64, arm: f64, com: Vector3<f64>) -> Feet {
        let w0 = std::f64::consts::TAU * p.hz;
        let r = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
            .map(|(x, y)| Vector3::new(x * arm - com.x, y * arm - com.y, -p.height));
        let sag = GRAVITY / (w0 * w0);
        let floor_z = -p.height + sag;
        Feet {
            r,
            k: mass * w0 * w0 / 4.0,
            c: 2.0 * p.damping * mass * w0 / 4.0,
            mu: p.friction,
            floor_z,
            reach: floor_z + r.iter().map(|r| r.norm()).fold(0.0, f64::max),
        }
    }

    /// The floor's force on the feet (world axes, N) and its torque about the centre of mass
    /// (body axes, N·m) for a body at `p` moving at `v` (world), rotated by `rot` (body →
    /// world) at rates `w` (body); None when no foot touches.
    #[inline]
    pub(crate) fn force(
        &self,
        p: &Vector3<f64>,
        v: &Vector3<f64>,
        rot: &Matrix3<f64>,
        w: &Vector3<f64>,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        if p.z >= self.reach {
            return None;
        }
        let (mut f, mut tau_w) = (Vector3::zeros(), Vector3::zeros());
        let mut any = false;
        for r in &self.r {
            let rw = rot * r;
            let pen = self.floor_z - (p.z + rw.z);
            if pen <= 0.0 {
                continue;
            }
            let vf = v + rot * w.cross(r);
            let n = self.k * pen - self.c * vf.z;
            if n <= 0.0 {
                continue;
            }
            let slide = (vf.x * vf.x + vf.y * vf.y).sqrt();
            let s = -self.mu * n / slide.max(SLIP_V);
            let fi = Vector3::new(s * vf.x, s * vf.y, n);
            f += fi;
            tau_w += rw.cross(&fi);
            any = true;
        }
        any.then(|| (f, rot.tr_mul(&tau_w)))
    }

    /// Whether any foot is on (or in) the floor for a body at `p` rotated by `rot`.
    pub(crate) fn touching(&self, p: &Vector3<f64>, rot: &Matrix3<f64>) -> bool {
        p.z < self.reach && self.r.iter().any(|r| p.z + (rot * r).z < self.floor_z)
    }
}

#[cfg(test)]
mod tests {
    use crate::profile::{Feet as FeetProfile, GRAVITY};
    use crate::*;
    use ipc_types::truth_events;

    fn on_feet(mut p: Profile) -> Profile {
        p.contact.feet = Some(FeetProfile {
            height: 0.015,
            hz: 40.0,
            damping: 0.7,
            friction: 0.5,
        });
        p.motor.speed_noise = 0.0;
        p
    }

    fn plant(p: Profile, noise: bool) -> Plant {
        Plant::new(
            p,
            PlantOptions {
                seed: 1,
                noise,
                rig: Rig::Free,
            },
        )
    }

    fn tilt_deg(f: &Frame) -> f64 {
        let [w, x, y, z] = f.truth.quaternion;
        (w * w - x * x - y * y + z * z)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    #[test]
    fn a_vehicle_on_its_feet_rests_level_at_the_rigid_floors_height() {
        let mut pl = plant(on_feet(Profile::course()), false);
        let mut f = *pl.frame();
        for _ in 0..1000 {
            f = *pl.step(&[0.0; 4]);
        }
        assert!(f.truth.position[2].abs() < 1e-9, "{:?}", f.truth.position);
        assert!(tilt_deg(&f) < 1e-6 && f.truth.on_ground == 1);
        let v = f.truth.velocity;
        assert!(v.iter().all(|x| x.abs() < 1e-9), "{v:?}");
    }

    /// Rotor speeds rising from 0.85 to 1.02 of the weight over 2 s, all four equal, until the
    /// vehicle tilts 2° or lifts off: (its tilt, its height, whether a foot still touches).
    fn ramp(p: Profile) -> (f64, f64, bool) {
        let mut pl = plant(p, true);
        let w = pl.hover_omega();
        let mut f = *pl.frame();
        for k in 0..1000u64 {
            let share = 0.85 + 0.17 * k as f64 / 1000.0;
            let pwm = pl.true_pwm_for(w * share.sqrt());
            f = *pl.step(&[pwm; 4]);
            if tilt_deg(&f) > 2.0 || f.truth.on_ground == 0 {
                break;
            }
        }
        (tilt_deg(&f), f.truth.position[2], f.truth.on_ground == 1)
    }

    #[test]
    fn thrust_off_the_centre_of_mass_pivots_the_vehicle_on_its_feet_before_it_lifts_off() {
        // 3 mm to the right: the thrust at the centre lifts the left feet first, the right
        // ones still on the floor
        let mut p = Profile::course();
        p.body.com_offset = [0.0, -0.003, 0.0];
        let (tilt, z, touching) = ramp(on_feet(p.clone()));
        assert!(tilt > 2.0 && touching && z < 0.005, "{tilt} {z} {touching}");
        // the rigid floor holds it level until its thrust exceeds the weight, then lets go
        p.motor.speed_noise = 0.0;
        let (tilt, _, touching) = ramp(p);
        assert!(tilt < 0.01 && !touching, "{tilt}");
    }

    #[test]
    fn a_hard_touchdown_on_the_feet_is_a_crash_and_a_soft_one_comes_to_rest() {
        for (vz, crash) in [(-1.5, true), (-0.3, false)] {
            let mut pl = plant(on_feet(Profile::course()), false);
            pl.place([0.0, 0.0, 0.01], [0.0, 0.0, vz], [0.0; 3], [0.0; 4]);
            let (mut events, mut f) = (0, *pl.frame());
            for _ in 0..500 {
                f = *pl.step(&[0.0; 4]);
                events |= f.truth.events;
                if pl.ended() {
                    break;
                }
            }
            assert!(events & truth_events::TOUCHDOWN != 0);
            assert_eq!(
                events & truth_events::CRASH != 0,
                crash,
                "{vz}: impact {} tilt {} at z {}",
                f.truth.impact_speed,
                tilt_deg(&f),
                f.truth.position[2]
            );
            if !crash {
                assert!(f.truth.position[2].abs() < 1e-4 && tilt_deg(&f) < 1e-3);
                assert!(f.truth.velocity[2].abs() < 1e-3);
            }
        }
        let _ = GRAVITY;
    }
}
