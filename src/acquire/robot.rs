//! The robot that holds the probe: the [`Robot`] trait (place, command a pose, wait for the motion
//! to settle, read the measured pose) that a real arm driver implements, and [`SimRobot`], which
//! pivots the probe about the skin contact point with a per-step latency, seeded pose noise and
//! a workspace check.
//!
//! A command the workspace forbids is *refused*: the robot stays where it is and the caller gets
//! a [`Refusal`] to log; only a failing driver is an error.

use crate::sim::ProbePose;
use crate::util::Rng;
use nalgebra::{Point3, Unit, UnitQuaternion, Vector3};
use rand::RngExt;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// A failure of the robot or its driver (not a refused command).
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("robot config: {field}: {message}")]
    Config { field: &'static str, message: String },
    #[error("robot {robot}: {message}")]
    Driver { robot: String, message: String },
}

/// Where the probe may go: it rests on the skin at `contact_point_mm` (the pivot) and its beam
/// axis (`z_P`) must stay within the configured tilt of `window_normal`, the inward normal of
/// the acoustic window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub contact_point_mm: Point3<f64>,
    pub window_normal: Unit<Vector3<f64>>,
}

impl Workspace {
    /// The workspace of a probe placed at `pose`, tilt measured from `window_normal`.
    pub fn at(pose: &ProbePose, window_normal: Vector3<f64>) -> Self {
        Self {
            contact_point_mm: pose.origin(),
            window_normal: Unit::new_normalize(window_normal),
        }
    }

    /// Angle between the beam axis of `pose` and the window normal (rad).
    pub fn tilt_rad(&self, pose: &ProbePose) -> f64 {
        pose.axis(2).dot(&self.window_normal).clamp(-1.0, 1.0).acos()
    }
}

/// Why a command was refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Refusal {
    /// One line naming the limit and the values.
    pub reason: String,
}

/// Outcome of [`Robot::set_pose`].
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// The motion started.
    Accepted,
    /// The target is outside the workspace; the probe did not move.
    Refused(Refusal),
}

/// A robot holding the probe. A real driver implements the same five calls.
pub trait Robot {
    /// A short name for logs (`sim`, the arm's model, ...).
    fn name(&self) -> &str;
    /// Place the probe at `pose` on the skin (start of an episode) and set the workspace.
    /// Returns the measured pose once settled.
    fn start(&mut self, pose: &ProbePose, workspace: &Workspace) -> Result<ProbePose, RobotError>;
    /// Start moving to `target` (non-blocking: the caller may work while the arm moves). A
    /// target outside the workspace is refused and the probe stays put.
    fn set_pose(&mut self, target: &ProbePose) -> Result<Command, RobotError>;
    /// Block until the last accepted motion has settled.
    fn wait_settled(&mut self) -> Result<(), RobotError>;
    /// The measured probe pose.
    fn read_pose(&mut self) -> Result<ProbePose, RobotError>;
    /// Nominal time one step's motion takes to settle.
    fn step_latency(&self) -> Duration;
}

/// Settings of [`SimRobot`] (defaults: no latency, small repeatability noise, a 45 deg cone).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimRobotConfig {
    /// Time a step's motion takes to settle (ms); [`Robot::wait_settled`] sleeps until then.
    pub latency_ms: f64,
    /// Standard deviation of the achieved orientation error per motion, per probe axis (deg).
    /// The error does not accumulate: every motion lands near its target.
    pub rot_noise_deg: f64,
    /// Standard deviation of the achieved contact point per motion, in the skin plane (mm).
    pub pos_noise_mm: f64,
    /// Largest angle between the beam axis and the window normal (deg).
    pub max_tilt_deg: f64,
    /// Largest distance of a target's origin from the contact point (mm): the simulated arm
    /// only pivots about the contact point.
    pub max_shift_mm: f64,
}

impl Default for SimRobotConfig {
    fn default() -> Self {
        Self {
            latency_ms: 0.0,
            rot_noise_deg: 0.05,
            pos_noise_mm: 0.05,
            max_tilt_deg: 45.0,
            max_shift_mm: 0.5,
        }
    }
}

impl SimRobotConfig {
    /// No latency, no noise, the default workspace.
    pub fn ideal() -> Self {
        Self {
            latency_ms: 0.0,
            rot_noise_deg: 0.0,
            pos_noise_mm: 0.0,
            ..Default::default()
        }
    }

    pub fn validate(&self) -> Result<(), RobotError> {
        let bad = |field, message: String| Err(RobotError::Config { field, message });
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !finite_nonneg(self.latency_ms) || self.latency_ms > 60_000.0 {
            return bad("latency_ms", format!("must be in [0, 60000], got {}", self.latency_ms));
        }
        if !finite_nonneg(self.rot_noise_deg) || self.rot_noise_deg > 10.0 {
            return bad(
                "rot_noise_deg",
                format!("must be in [0, 10], got {}", self.rot_noise_deg),
            );
        }
        if !finite_nonneg(self.pos_noise_mm) || self.pos_noise_mm > 10.0 {
            return bad("pos_noise_mm", format!("must be in [0, 10], got {}", self.pos_noise_mm));
        }
        if !(self.max_tilt_deg > 0.0 && self.max_tilt_deg <= 180.0) {
            return bad(
                "max_tilt_deg",
                format!("must be in (0, 180], got {}", self.max_tilt_deg),
            );
        }
        if !finite_nonneg(self.max_shift_mm) {
            return bad(
                "max_shift_mm",
                format!("must be finite and >= 0, got {}", self.max_shift_mm),
            );
        }
        Ok(())
    }
}

/// A simulated arm pivoting the probe about the skin contact point.
///
/// Every accepted motion lands on the target's orientation perturbed by a rotation of
/// `N(0, rot_noise_deg^2)` about each probe axis, with the origin at the contact point moved by
/// `N(0, pos_noise_mm^2)` along each skin-plane axis; the noise is drawn from the robot's seeded
/// RNG, so a run is reproducible.
pub struct SimRobot {
    cfg: SimRobotConfig,
    rng: Rng,
    pose: Option<ProbePose>,
    workspace: Option<Workspace>,
    settles_at: Option<Instant>,
}

impl SimRobot {
    pub fn new(cfg: SimRobotConfig, rng: Rng) -> Result<Self, RobotError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            rng,
            pose: None,
            workspace: None,
            settles_at: None,
        })
    }

    pub fn config(&self) -> &SimRobotConfig {
        &self.cfg
    }

    /// Replace the noise RNG (e.g. one stream per episode, so episodes are independent).
    pub fn reseed(&mut self, rng: Rng) {
        self.rng = rng;
    }

    fn not_started(&self) -> RobotError {
        RobotError::Driver {
            robot: "sim".into(),
            message: "no probe placed (call start first)".into(),
        }
    }

    fn gauss(&mut self, sigma: f64) -> f64 {
        if sigma == 0.0 {
            return 0.0;
        }
        let z: f64 = self.rng.sample(StandardNormal);
        sigma * z
    }

    /// `target` as the arm reaches it: orientation noise in the probe frame, origin at the
    /// contact point plus skin-plane noise.
    fn achieved(&mut self, target: &ProbePose, contact: Point3<f64>) -> ProbePose {
        let s = self.cfg.rot_noise_deg.to_radians();
        let noise = Vector3::new(self.gauss(s), self.gauss(s), self.gauss(s));
        let mut iso = target.world_from_probe;
        iso.rotation *= UnitQuaternion::from_scaled_axis(noise);
        let (dx, dy) = (self.gauss(self.cfg.pos_noise_mm), self.gauss(self.cfg.pos_noise_mm));
        let p = ProbePose::new(iso);
        iso.translation.vector = contact.coords + p.axis(0) * dx + p.axis(1) * dy;
        ProbePose::new(iso)
    }
}

impl Robot for SimRobot {
    fn name(&self) -> &str {
        "sim"
    }

    fn start(&mut self, pose: &ProbePose, workspace: &Workspace) -> Result<ProbePose, RobotError> {
        self.workspace = Some(*workspace);
        self.pose = Some(*pose);
        self.settles_at = None;
        Ok(*pose)
    }

    fn set_pose(&mut self, target: &ProbePose) -> Result<Command, RobotError> {
        let ws = self.workspace.ok_or_else(|| self.not_started())?;
        let tilt_deg = ws.tilt_rad(target).to_degrees();
        if tilt_deg > self.cfg.max_tilt_deg {
            return Ok(Command::Refused(Refusal {
                reason: format!(
                    "workspace: beam axis {tilt_deg:.1} deg from the window normal exceeds max_tilt_deg {}",
                    self.cfg.max_tilt_deg
                ),
            }));
        }
        let shift_mm = (target.origin() - ws.contact_point_mm).norm();
        if shift_mm > self.cfg.max_shift_mm {
            return Ok(Command::Refused(Refusal {
                reason: format!(
                    "workspace: target origin {shift_mm:.2} mm from the contact point exceeds max_shift_mm {} \
                     (the simulated arm only pivots)",
                    self.cfg.max_shift_mm
                ),
            }));
        }
        let pose = self.achieved(target, ws.contact_point_mm);
        self.pose = Some(pose);
        self.settles_at = Some(Instant::now() + self.step_latency());
        Ok(Command::Accepted)
    }

    fn wait_settled(&mut self) -> Result<(), RobotError> {
        if let Some(t) = self.settles_at.take() {
            let now = Instant::now();
            if t > now {
                std::thread::sleep(t - now);
            }
        }
        Ok(())
    }

    fn read_pose(&mut self) -> Result<ProbePose, RobotError> {
        self.pose.ok_or_else(|| self.not_started())
    }

    fn step_latency(&self) -> Duration {
        Duration::from_secs_f64(self.cfg.latency_ms / 1000.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::Action;

    fn start_pose() -> ProbePose {
        ProbePose::from_axes(Point3::new(1.0, 2.0, 3.0), Vector3::x(), Vector3::z())
    }

    #[test]
    fn ideal_robot_pivots_exactly() {
        let mut r = SimRobot::new(SimRobotConfig::ideal(), crate::util::rng(0, 0)).unwrap();
        let p0 = start_pose();
        r.start(&p0, &Workspace::at(&p0, Vector3::z())).unwrap();
        let t = p0.apply(Action(2), 1f64.to_radians());
        assert_eq!(r.set_pose(&t).unwrap(), Command::Accepted);
        r.wait_settled().unwrap();
        let p = r.read_pose().unwrap();
        assert!(p.angle_to(&t) < 1e-12 && (p.origin() - p0.origin()).norm() < 1e-12);
    }

    #[test]
    fn noise_is_seeded_and_small_and_the_pivot_stays() {
        let cfg = SimRobotConfig {
            rot_noise_deg: 0.2,
            pos_noise_mm: 0.1,
            ..SimRobotConfig::ideal()
        };
        let run = |seed| {
            let mut r = SimRobot::new(cfg, crate::util::rng(seed, 0)).unwrap();
            let p0 = start_pose();
            r.start(&p0, &Workspace::at(&p0, Vector3::z())).unwrap();
            r.set_pose(&p0.apply(Action(0), 0.02)).unwrap();
            r.read_pose().unwrap()
        };
        let (a, b, c) = (run(1), run(1), run(2));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(a.angle_to(&start_pose().apply(Action(0), 0.02)) < 2f64.to_radians());
        assert!((a.origin() - start_pose().origin()).norm() < 1.0);
    }

    #[test]
    fn commands_outside_the_workspace_are_refused_not_errors() {
        let cfg = SimRobotConfig {
            max_tilt_deg: 10.0,
            ..SimRobotConfig::ideal()
        };
        let mut r = SimRobot::new(cfg, crate::util::rng(0, 0)).unwrap();
        let p0 = start_pose();
        r.start(&p0, &Workspace::at(&p0, Vector3::z())).unwrap();
        let far = p0.rotated(0, 11f64.to_radians());
        match r.set_pose(&far).unwrap() {
            Command::Refused(f) => assert!(f.reason.contains("max_tilt_deg"), "{}", f.reason),
            Command::Accepted => panic!("accepted a tilt beyond the limit"),
        }
        assert_eq!(r.read_pose().unwrap(), p0);
        let mut shifted = p0;
        shifted.world_from_probe.translation.vector.x += 5.0;
        assert!(matches!(r.set_pose(&shifted).unwrap(), Command::Refused(_)));
        assert!(SimRobotConfig {
            max_tilt_deg: 0.0,
            ..Default::default()
        }
        .validate()
        .is_err());
    }

    #[test]
    fn latency_is_waited_for() {
        let cfg = SimRobotConfig {
            latency_ms: 20.0,
            ..SimRobotConfig::ideal()
        };
        let mut r = SimRobot::new(cfg, crate::util::rng(0, 0)).unwrap();
        let p0 = start_pose();
        r.start(&p0, &Workspace::at(&p0, Vector3::z())).unwrap();
        let t0 = Instant::now();
        r.set_pose(&p0.apply(Action(4), 0.01)).unwrap();
        r.wait_settled().unwrap();
        assert!(t0.elapsed() >= Duration::from_millis(20));
    }
}
