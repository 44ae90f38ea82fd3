//! The closed loop (docs/design.md `acquire/`): a [`Robot`] holds the probe, an [`ImageSource`] gives
//! the B-mode frame at its pose, a [`Perception`] segments it, the features and the state
//! (spec §3, 5) feed the trained agent, whose greedy action moves the robot, until the stop
//! rule (spec §6). Every frame goes to a run MCAP ([`RunLogger`]) that opens in Foxglove and
//! that `usview replay` summarises, draws and re-checks.
mod closed_loop;
pub mod live;
mod logger;
mod perception;
mod records;
pub mod replay;
pub mod report;
mod robot;
pub mod scene;
mod seg_perception;
mod source;
mod summary;

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.
pub use closed_loop::{ClosedLoop, EpisodeSpec, GateWindow, LoopSettings, LoopTotals, SimClock, StopCheck};
pub use live::{LiveServer, DEFAULT_LIVE_ADDR};
pub use logger::{FrameLog, LogItem, LogStats, RunLogger};
pub use perception::{LabelsPerception, PerceivedInstance, Percept, Perception, PerceptionKind};
pub use records::{EpisodeRecord, FeaturesRecord, GroundTruthSummary, StageTimes, StepRecord, StopReason};
pub use robot::{Command, Refusal, Robot, RobotError, SimRobot, SimRobotConfig, Workspace};
pub use seg_perception::{
    choose_threads, find_default_seg_weights, SegPerception, ThreadCalibration, ThreadGuard, ThreadRecheck,
    DEFAULT_SEG_WEIGHTS,
};
pub use source::{Frame, ImageSource, RenderSource};
pub use summary::{AcquireSummary, LevelResult};
