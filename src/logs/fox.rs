//! Builders from usview types to Foxglove messages and back. Foxglove messages use metres
//! (the 3D panel's unit); usview works in millimetres, so poses are scaled at this boundary.

use super::topics::frame;
use crate::sim::ProbePose;
use foxglove::messages::{
    Color, FrameTransform, ImageAnnotations, Log, Point2, PointsAnnotation, Pose, PoseInFrame, Quaternion, RawImage,
    Timestamp, Vector3,
};

/// Millimetres per metre: usview poses are in mm, Foxglove's in m.
pub const MM_PER_M: f64 = 1000.0;

/// Foxglove timestamp of a log time in nanoseconds (saturating past 2106).
pub fn timestamp(log_time_ns: u64) -> Timestamp {
    let sec = log_time_ns / 1_000_000_000;
    match u32::try_from(sec) {
        Ok(s) => Timestamp::new(s, (log_time_ns % 1_000_000_000) as u32),
        Err(_) => Timestamp::MAX,
    }
}

/// A packed `mono8` image (`data.len() == width * height`, row-major).
pub fn mono8_image(log_time_ns: u64, width: u32, height: u32, data: Vec<u8>) -> RawImage {
    RawImage {
        timestamp: Some(timestamp(log_time_ns)),
        frame_id: frame::US_IMAGE.to_string(),
        width,
        height,
        encoding: "mono8".to_string(),
        step: width,
        data: data.into(),
    }
}

/// `rgb8` colour of a class-map code (0 background, 1 + class id): the class's annotation colour
/// ([`class_color`]), background (and any other code) black.
pub fn class_rgb8(code: u8) -> [u8; 3] {
    if code == 0 || code as usize > crate::anatomy::NUM_CLASSES {
        return [0, 0, 0];
    }
    crate::anatomy::class_rgb(code as usize - 1).map(|v| (v * 255.0).round() as u8)
}

/// `/us/labels_rgb`: a packed class map (`width * height` codes, 0 background, 1 + class id)
/// in the class colours, `rgb8`, frame `us_image`.
pub fn label_rgb_image(log_time_ns: u64, width: u32, height: u32, labels: &[u8]) -> RawImage {
    let mut lut = [[0u8; 3]; 256];
    for (c, v) in lut.iter_mut().enumerate() {
        *v = class_rgb8(c as u8);
    }
    let mut data = Vec::with_capacity(3 * labels.len());
    for &c in labels {
        data.extend_from_slice(&lut[c as usize]);
    }
    RawImage {
        timestamp: Some(timestamp(log_time_ns)),
        frame_id: frame::US_IMAGE.to_string(),
        width,
        height,
        encoding: "rgb8".to_string(),
        step: 3 * width,
        data: data.into(),
    }
}

fn quat(q: &nalgebra::UnitQuaternion<f64>) -> Quaternion {
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

/// `/tf` transform world -> probe for a probe pose (translation in metres).
pub fn world_probe_transform(log_time_ns: u64, pose: &ProbePose) -> FrameTransform {
    let t = pose.world_from_probe.translation.vector / MM_PER_M;
    FrameTransform {
        timestamp: Some(timestamp(log_time_ns)),
        parent_frame_id: frame::WORLD.to_string(),
        child_frame_id: frame::PROBE.to_string(),
        translation: Some(Vector3 { x: t.x, y: t.y, z: t.z }),
        rotation: Some(quat(&pose.world_from_probe.rotation)),
    }
}

/// Rotation `probe_from_image` of the Foxglove image frame (+x right = x_P, +y down = z_P,
/// +z = x x y = -y_P): +90 deg about x_P.
pub(super) fn probe_from_image_rotation() -> nalgebra::UnitQuaternion<f64> {
    nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::FRAC_PI_2)
}

/// `/tf` transform probe -> us_image (fixed; the image origin is the sector apex).
pub fn probe_image_transform(log_time_ns: u64) -> FrameTransform {
    FrameTransform {
        timestamp: Some(timestamp(log_time_ns)),
        parent_frame_id: frame::PROBE.to_string(),
        child_frame_id: frame::US_IMAGE.to_string(),
        translation: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
        rotation: Some(quat(&probe_from_image_rotation())),
    }
}

/// `/probe/pose`: the probe pose in the world frame (metres).
pub fn probe_pose_in_frame(log_time_ns: u64, pose: &ProbePose) -> PoseInFrame {
    let t = pose.world_from_probe.translation.vector / MM_PER_M;
    PoseInFrame {
        timestamp: Some(timestamp(log_time_ns)),
        frame_id: frame::WORLD.to_string(),
        pose: Some(Pose {
            position: Some(Vector3 { x: t.x, y: t.y, z: t.z }),
            orientation: Some(quat(&pose.world_from_probe.rotation)),
        }),
    }
}

/// `[x, y, z (mm), qx, qy, qz, qw]` of a `/probe/pose` message (the layout of
/// [`ProbePose::to_array`]); `None` when a field is missing or not finite.
pub(super) fn pose_array_mm(p: &PoseInFrame) -> Option<[f64; 7]> {
    let pose = p.pose.as_ref()?;
    let t = pose.position.as_ref()?;
    let q = pose.orientation.as_ref()?;
    let a = [t.x * MM_PER_M, t.y * MM_PER_M, t.z * MM_PER_M, q.x, q.y, q.z, q.w];
    let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    (a.iter().all(|v| v.is_finite()) && (norm - 1.0).abs() < 1e-3).then_some(a)
}

/// A `/log` line.
pub fn log_line(log_time_ns: u64, level: foxglove::messages::log::Level, name: &str, message: &str) -> Log {
    Log {
        timestamp: Some(timestamp(log_time_ns)),
        level: level as i32,
        message: message.to_string(),
        name: name.to_string(),
        file: String::new(),
        line: 0,
    }
}

/// Display colour of a segmentation class (RV, LV, RA, LA, MV, TV, AO).
pub fn class_color(class_id: usize, alpha: f64) -> Color {
    let [r, g, b] = crate::anatomy::class_rgb(class_id);
    Color { r, g, b, a: alpha }
}

/// Image annotations outlining class polygons (`(class id, [(x, y)] in pixel-corner
/// coordinates)`), as filled line loops in the class colours.
pub fn mask_outlines(log_time_ns: u64, polygons: &[(usize, Vec<(f64, f64)>)]) -> ImageAnnotations {
    ImageAnnotations {
        timestamp: Some(timestamp(log_time_ns)),
        circles: Vec::new(),
        points: polygons
            .iter()
            .map(|(class, pts)| PointsAnnotation {
                timestamp: Some(timestamp(log_time_ns)),
                r#type: foxglove::messages::points_annotation::Type::LineLoop as i32,
                points: pts.iter().map(|&(x, y)| Point2 { x, y }).collect(),
                outline_color: Some(class_color(*class, 1.0)),
                outline_colors: Vec::new(),
                fill_color: Some(class_color(*class, 0.25)),
                thickness: 1.0,
                metadata: Vec::new(),
            })
            .collect(),
        texts: Vec::new(),
        metadata: Vec::new(),
    }
}
