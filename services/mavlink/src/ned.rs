//! The one conversion between the stack's frames and MAVLink's. The stack flies in its start
//! point's frame with x ahead, y left, z up (north-west-up when it starts facing north), and
//! its body frame is x ahead, y left, z up; MAVLink speaks north-east-down and a body frame x
//! ahead, y right, z down. Both pairs differ by a half turn about x, `F = diag(1, -1, -1)`,
//! which is its own inverse: a vector maps by `F v`, and ZYX Euler angles (roll, pitch, yaw)
//! map to (roll, -pitch, -yaw), since `F Rz(ψ) Ry(θ) Rx(φ) F = Rz(-ψ) Ry(-θ) Rx(φ)`.

/// A vector in the stack's frame (world or body) as MAVLink's, or back (the map is its own
/// inverse).
pub fn vector(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

/// ZYX Euler angles (roll, pitch, yaw) of the stack's attitude as MAVLink's, or back; yaw
/// wrapped into (-π, π].
pub fn euler(e: [f64; 3]) -> [f64; 3] {
    [e[0], -e[1], wrap(-e[2])]
}

/// An angle wrapped into (-π, π].
pub fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    let w = a.rem_euclid(2.0 * PI);
    if w > PI {
        w - 2.0 * PI
    } else {
        w
    }
}

/// A horizontal velocity in the stack's body-yaw frame (x ahead, y left) in its world frame.
pub fn yaw_to_world(v: [f64; 2], yaw: f64) -> [f64; 2] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

/// The flat-earth map around a geodetic origin (latitude, longitude in degrees, altitude m):
/// north and east offsets in m to degrees (good to millimetres over a room; WGS-84 radii at the
/// origin's latitude).
#[derive(Debug, Clone, Copy)]
pub struct Geodetic {
    pub origin: [f64; 3],
}

impl Geodetic {
    const A: f64 = 6_378_137.0;
    const E2: f64 = 6.694_379_990_14e-3;

    /// The radii of curvature north and east at the origin, m.
    fn radii(&self) -> (f64, f64) {
        let lat0 = self.origin[0].to_radians();
        let s2 = lat0.sin().powi(2);
        let w = (1.0 - Self::E2 * s2).sqrt();
        (
            Self::A * (1.0 - Self::E2) / (w * w * w),
            Self::A / w * lat0.cos(),
        )
    }

    /// (latitude deg, longitude deg, altitude m AMSL) of a point `ned` m from the origin.
    pub fn of(&self, ned: [f64; 3]) -> [f64; 3] {
        let (r_north, r_east) = self.radii();
        [
            self.origin[0] + (ned[0] / r_north).to_degrees(),
            self.origin[1] + (ned[1] / r_east).to_degrees(),
            self.origin[2] - ned[2],
        ]
    }

    /// The inverse of [`Geodetic::of`]: north, east, down m from the origin of a point at
    /// latitude, longitude (deg) and altitude (m AMSL).
    pub fn ned_of(&self, geo: [f64; 3]) -> [f64; 3] {
        let (r_north, r_east) = self.radii();
        [
            (geo[0] - self.origin[0]).to_radians() * r_north,
            (geo[1] - self.origin[1]).to_radians() * r_east,
            self.origin[2] - geo[2],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    /// The Euler map agrees with conjugating the rotation matrix by F, and vectors rotated in
    /// one frame are the same vectors in the other.
    #[test]
    fn frames_agree_with_the_rotation_they_describe() {
        let f = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_diagonal(&Vector3::new(
            1.0, -1.0, -1.0,
        )));
        for e in [
            [0.1, -0.2, 0.3],
            [-0.4, 0.25, 2.9],
            [0.0, 0.0, -3.0],
            [0.3, 0.1, 0.0],
        ] {
            let r = Rotation3::from_euler_angles(e[0], e[1], e[2]);
            let m = euler(e);
            let r_ned = Rotation3::from_euler_angles(m[0], m[1], m[2]);
            let conj = f * r * f;
            assert!((r_ned.matrix() - conj.matrix()).norm() < 1e-12, "{e:?}");
            // a body vector rotated to the world, in either frame's terms
            let b = [0.3, -0.7, 1.1];
            let w = r * Vector3::from(b);
            let w_ned = r_ned * Vector3::from(vector(b));
            assert!((Vector3::from(vector([w.x, w.y, w.z])) - w_ned).norm() < 1e-12);
            // back again
            assert!(
                euler(m)
                    .iter()
                    .zip(e)
                    .all(|(a, b)| (wrap(a - b)).abs() < 1e-12),
                "{e:?}"
            );
        }
        // the stack's y (left) is MAVLink's west, its z (up) MAVLink's up
        assert_eq!(vector([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0]);
        // a yaw to the left (counter-clockwise from above) is a negative heading
        assert!((euler([0.0, 0.0, 0.5])[2] + 0.5).abs() < 1e-15);
        assert!((wrap(3.5) - (3.5 - 2.0 * std::f64::consts::PI)).abs() < 1e-12);
    }

    #[test]
    fn velocity_in_the_yaw_frame_turns_with_the_heading() {
        let v = yaw_to_world([1.0, 0.0], std::f64::consts::FRAC_PI_2);
        assert!(v[0].abs() < 1e-12 && (v[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_metre_north_and_east_is_a_metre_on_the_globe() {
        let g = Geodetic {
            origin: [47.397742, 8.545594, 488.0],
        };
        let p = g.of([1.0, 1.0, -0.8]);
        // one metre of latitude is ~1/111,200 degree there, of longitude ~1/75,300
        assert!(((p[0] - 47.397742) * 111_200.0 - 1.0).abs() < 0.01, "{p:?}");
        assert!(((p[1] - 8.545594) * 75_300.0 - 1.0).abs() < 0.01, "{p:?}");
        assert!((p[2] - 488.8).abs() < 1e-9);
        let back = g.ned_of(p);
        assert!(
            (0..3).all(|i| (back[i] - [1.0, 1.0, -0.8][i]).abs() < 1e-9),
            "{back:?}"
        );
    }
}
