//! Probe pose and the 7 discrete actions (spec §6): rotations of +/-delta about the probe's own
//! axes, pivoting about the probe origin (the skin contact point).

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// One of the 7 actions: a0/a1 = +/- about x_P, a2/a3 = +/- about y_P, a4/a5 = +/- about z_P, a6 hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Action(pub u8);

pub const NUM_ACTIONS: usize = 7;
pub const HOLD: Action = Action(6);

impl Action {
    pub fn all() -> impl Iterator<Item = Action> {
        (0..NUM_ACTIONS as u8).map(Action)
    }
    pub fn is_hold(self) -> bool {
        self.0 == 6
    }
    /// Probe-frame axis index (0 = x, 1 = y, 2 = z) and sign, or None for hold.
    pub fn axis_sign(self) -> Option<(usize, f64)> {
        match self.0 {
            0..=5 => Some(((self.0 / 2) as usize, if self.0.is_multiple_of(2) { 1.0 } else { -1.0 })),
            _ => None,
        }
    }
    pub fn label(self) -> &'static str {
        ["+rx", "-rx", "+ry", "-ry", "+rz", "-rz", "hold"][self.0 as usize]
    }
    /// The action that undoes this one.
    pub fn inverse(self) -> Action {
        match self.0 {
            6 => self,
            a => Action(a ^ 1),
        }
    }
}

/// Pose of the probe in the world: `p_in_world = world_from_probe * p_in_probe`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbePose {
    pub world_from_probe: Isometry3<f64>,
}

impl ProbePose {
    pub fn new(world_from_probe: Isometry3<f64>) -> Self {
        Self { world_from_probe }
    }
    /// Pose from an origin and the probe axes expressed in world coordinates.
    /// `x` and `z` must be orthonormal; `y = z x x`.
    pub fn from_axes(origin: Point3<f64>, x: Vector3<f64>, z: Vector3<f64>) -> Self {
        let y = z.cross(&x);
        let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
        let rot =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_eps(&m, 1e-12, 100, Rotation3::identity()));
        Self {
            world_from_probe: Isometry3::from_parts(Translation3::from(origin.coords), rot),
        }
    }
    pub fn origin(&self) -> Point3<f64> {
        Point3::from(self.world_from_probe.translation.vector)
    }
    /// Probe axis `a` (0 x_P, 1 y_P, 2 z_P) in world coordinates.
    pub fn axis(&self, a: usize) -> Vector3<f64> {
        let mut e = Vector3::zeros();
        e[a] = 1.0;
        self.world_from_probe.rotation * e
    }
    /// Image-plane normal (y_P) in world coordinates.
    pub fn normal(&self) -> Vector3<f64> {
        self.axis(1)
    }
    /// Rotate by `angle_rad` about probe axis `axis` through the probe origin (right-multiplied).
    pub fn rotated(&self, axis: usize, angle_rad: f64) -> Self {
        let mut e = Vector3::zeros();
        e[axis] = 1.0;
        let r = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(e), angle_rad);
        let mut iso = self.world_from_probe;
        iso.rotation = (iso.rotation * r).renormalize_fast_copy();
        Self { world_from_probe: iso }
    }
    /// Apply one action with step `delta_rad`.
    pub fn apply(&self, action: Action, delta_rad: f64) -> Self {
        match action.axis_sign() {
            Some((axis, sign)) => self.rotated(axis, sign * delta_rad),
            None => *self,
        }
    }
    /// Rotation angle between two poses' orientations (rad).
    pub fn angle_to(&self, other: &ProbePose) -> f64 {
        self.world_from_probe
            .rotation
            .angle_to(&other.world_from_probe.rotation)
    }
    /// Angle between the image-plane normals (rad, in [0, pi/2]: planes are unoriented).
    pub fn plane_angle_to(&self, other: &ProbePose) -> f64 {
        let c = self.normal().dot(&other.normal()).abs().min(1.0);
        c.acos()
    }
    /// In-plane rotation error (rad): angle between the beam axes projected into `other`'s plane.
    pub fn in_plane_angle_to(&self, other: &ProbePose) -> f64 {
        let n = other.normal();
        let z = self.axis(2);
        let zp = z - n * z.dot(&n);
        if zp.norm() < 1e-12 {
            return std::f64::consts::FRAC_PI_2;
        }
        let zo = other.axis(2);
        (zp.normalize().dot(&zo)).clamp(-1.0, 1.0).acos()
    }
    /// Flat `[x, y, z, qx, qy, qz, qw]` for logs.
    pub fn to_array(&self) -> [f64; 7] {
        let t = self.world_from_probe.translation.vector;
        let q = self.world_from_probe.rotation;
        [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
    }
    pub fn from_array(a: [f64; 7]) -> Self {
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(a[6], a[3], a[4], a[5]));
        Self {
            world_from_probe: Isometry3::from_parts(Translation3::new(a[0], a[1], a[2]), q),
        }
    }
}

trait RenormCopy {
    fn renormalize_fast_copy(self) -> Self;
}
impl RenormCopy for UnitQuaternion<f64> {
    fn renormalize_fast_copy(mut self) -> Self {
        self.renormalize_fast();
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn plus_then_minus_returns_the_pose() {
        let p0 = ProbePose::from_axes(
            Point3::new(1.0, 2.0, 3.0),
            Vector3::new(1.0, 1.0, 0.0).normalize(),
            Vector3::new(-1.0, 1.0, 1.0)
                .normalize()
                .cross(&Vector3::new(1.0, 1.0, 0.0).normalize())
                .normalize(),
        );
        for a in Action::all() {
            let p1 = p0.apply(a, 1f64.to_radians()).apply(a.inverse(), 1f64.to_radians());
            let m0 = p0.world_from_probe.to_homogeneous();
            let m1 = p1.world_from_probe.to_homogeneous();
            assert!((m0 - m1).abs().max() < 1e-9, "action {a:?}");
            assert!((p1.origin() - p0.origin()).norm() < 1e-12, "pivot about the origin");
        }
    }
    #[test]
    fn rotation_is_in_probe_frame() {
        let p = ProbePose::new(Isometry3::identity());
        let q = p.apply(Action(0), 90f64.to_radians()); // +x_P by 90 deg: z_P -> -y
        assert!((q.axis(2) - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((q.axis(0) - Vector3::x()).norm() < 1e-12);
        assert!((q.plane_angle_to(&p) - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        let r = ProbePose::from_array(q.to_array());
        assert!(r.angle_to(&q) < 1e-12);
    }
}
