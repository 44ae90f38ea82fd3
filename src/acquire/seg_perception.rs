//! Model perception: the segmentation model ([`crate::seg::Segmenter`]: letterbox →
//! SRG-YOLO or YOLO → NMS → masks, in frame pixels) on the B-mode image.

use super::perception::{PerceivedInstance, Percept, Perception, PerceptionKind};
use super::source::Frame;
use crate::seg::{Precision, Segmenter};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// The shipped segmenter weights, best first: SRG-YOLO, then the plain YOLO baseline.
pub const DEFAULT_SEG_WEIGHTS: [&str; 2] = ["weights/srg-yolo11n-seg.safetensors", "weights/yolo11n-seg.safetensors"];

/// The first shipped segmenter weights that exist (with their config beside them).
pub fn find_default_seg_weights() -> Option<PathBuf> {
    DEFAULT_SEG_WEIGHTS
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file() && p.with_extension("toml").is_file())
}

/// Perception by a segmentation model.
pub struct SegPerception {
    segmenter: Segmenter,
    weights: PathBuf,
    /// With `--threads auto` at more than one thread: the watch that re-checks the count.
    guard: Option<ThreadGuard>,
    /// The other count `--threads auto` tries (set by the calibration).
    many: usize,
    /// Frames perceived so far.
    frames: u64,
    /// The re-checks so far.
    rechecks: Vec<ThreadRecheck>,
}

impl SegPerception {
    /// Timed frames per block of [`calibrate_threads`](Self::calibrate_threads).
    pub const BLOCK: usize = 3;
    /// Rounds of [`calibrate_threads`](Self::calibrate_threads) (a block per count each; ~1.4 s in
    /// all on a Zen 3). Six, not three, for twice the samples against a noisy minute: on an idle
    /// Zen 3 three rounds kept one thread in 2 of 8 runs (16.3 against 17.3 ms, 18.2 against 18.2)
    /// where two threads measured 15-22 % faster in the others and ran the loop at 42-52 Hz
    /// against 37-38; six kept one in 1 of 8 (18.2 against 18.9), in a noisier half hour: too few
    /// runs to tell the two apart (docs/acquire.md, session 36).
    pub const ROUNDS: usize = 6;

    /// Load `weights` (a file with its config beside it, or a run folder) onto `device`, prepared
    /// for inference at `precision`.
    pub fn load(weights: &Path, device: tch::Device, precision: Precision) -> Result<Self> {
        let segmenter = Segmenter::load_with(weights, device, precision)
            .with_context(|| format!("loading the segmentation model {}", weights.display()))?;
        Ok(Self::with_segmenter(segmenter, weights))
    }

    /// Load `weights` in one `--precision auto` path (`src/seg/auto.rs`), as a run logged it: a
    /// replay re-decides on the numbers the run saw, whatever this machine would pick now.
    pub fn load_in_path(weights: &Path, device: tch::Device, path: crate::seg::auto::FastPath) -> Result<Self> {
        let segmenter = Segmenter::load_in_layout(weights, device, Some(path.layout))
            .with_context(|| format!("loading the segmentation model {}", weights.display()))?;
        Ok(Self::with_segmenter(segmenter, weights))
    }

    /// After `--threads auto` settled on a count: `--precision auto` timed the paths at the count
    /// of the load (one thread), and their order can change with the count, so ask again at this
    /// one (cached per machine, else about a second of timing) and reload the model where another
    /// path wins. Returns the path it ran in before where that changed.
    pub fn follow_thread_count(&mut self) -> Result<Option<&'static str>> {
        self.segmenter
            .follow_thread_count()
            .with_context(|| format!("--precision auto at the new thread count: {}", self.weights.display()))
    }

    fn with_segmenter(segmenter: Segmenter, weights: &Path) -> Self {
        Self {
            segmenter,
            weights: weights.to_path_buf(),
            guard: None,
            many: 0,
            frames: 0,
            rechecks: Vec::new(),
        }
    }

    pub fn segmenter(&self) -> &Segmenter {
        &self.segmenter
    }

    /// Keep instances scoring at least `conf` (default 0.25, Ultralytics' predict): lower finds
    /// more of the small partial chambers of off-axis views, and more false ones.
    pub fn with_conf(mut self, conf: f64) -> Self {
        self.segmenter.nms.conf_threshold = conf;
        self
    }

    pub fn weights(&self) -> &Path {
        &self.weights
    }

    /// `--threads auto`: time the segmenter on a `size` x `size` test frame at 1 thread and at
    /// `many`, in [`Self::ROUNDS`] rounds of a block per count (the order swapped every round, so both
    /// counts sample the same moments of a machine whose load changes); each block runs one
    /// untimed frame after the switch, then [`Self::BLOCK`] timed ones. Frame-by-frame
    /// alternation was tried first and measured the second thread too slow: the first frame after
    /// a switch pays for waking the other thread and refilling its caches, which the loop, at one
    /// count throughout, never pays. libtorch is left at the faster count ([`choose_threads`]).
    /// While the loop runs at more than one thread, a sustained slowdown (another job taking
    /// the cores) times the counts again ([`ThreadGuard`]).
    pub fn calibrate_threads(&mut self, many: usize, size: usize) -> Result<ThreadCalibration> {
        let frame = test_frame(size);
        let mut times: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
        for round in 0..Self::ROUNDS {
            let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
            for k in order {
                crate::util::set_threads([1, many][k])?;
                self.segmenter.predict(&frame, size, size)?;
                for _ in 0..Self::BLOCK {
                    let t = std::time::Instant::now();
                    self.segmenter.predict(&frame, size, size)?;
                    times[k].push(1e3 * t.elapsed().as_secs_f64());
                }
            }
        }
        let [one_ms, many_ms] = times.map(crate::util::median);
        let chosen = choose_threads(one_ms, many_ms, many);
        crate::util::set_threads(chosen)?;
        // the first watch (before any frame) looks at once; after a re-check it rests
        let rest = if self.frames == 0 { 0 } else { ThreadGuard::REST };
        self.many = many;
        self.guard = (chosen > 1).then(|| ThreadGuard::new(many_ms, rest));
        Ok(ThreadCalibration {
            chosen,
            one_ms,
            many,
            many_ms,
        })
    }
}

/// What `--threads auto` measured and chose.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct ThreadCalibration {
    /// The intra-op thread count kept.
    pub chosen: usize,
    /// Median segmenter time per test frame at 1 thread (ms).
    pub one_ms: f64,
    /// The other count tried (one per core).
    pub many: usize,
    /// Median segmenter time per test frame at `many` threads (ms).
    pub many_ms: f64,
}

impl std::fmt::Display for ThreadCalibration {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (segmenter {:.1} ms per test frame at 1 thread, {:.1} ms at {})",
            self.chosen, self.one_ms, self.many_ms, self.many
        )
    }
}

/// The watch over `--threads auto` at more than one thread. A second intra-op thread that has to
/// wait for a core taken by another job makes every layer wait (20 times slower per frame has been
/// measured on 2 cores, docs/acquire.md), so where the segmenter takes more than twice its
/// calibrated time on [`ThreadGuard::PATIENCE`] frames in a row, the counts are timed again and
/// the faster kept ([`ThreadRecheck`]); after a re-check the watch rests [`ThreadGuard::REST`]
/// frames, so a host that is merely noisy costs at most a few percent. The count sets the speed
/// (the episodes came out the same at 1 and 2 threads where compared, docs/acquire.md).
#[derive(Debug, Clone)]
pub struct ThreadGuard {
    calibrated_ms: f64,
    rest: u64,
    slow_in_a_row: u32,
}

/// A re-check of `--threads auto` during the run: what set it off and what it chose.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct ThreadRecheck {
    /// The frame (1-based, counted over the run) after which the counts were timed again.
    pub frame: u64,
    /// The segmenter's time on that frame (ms).
    pub ms: f64,
    /// Its calibrated time at the count in use (ms).
    pub calibrated_ms: f64,
    /// The new timing and choice.
    pub calibration: ThreadCalibration,
}

impl ThreadGuard {
    /// Slow frames in a row that set off a re-check.
    pub const PATIENCE: u32 = 5;
    /// Frames after a re-check before the watch looks again.
    pub const REST: u64 = 300;

    /// A watch over frames calibrated at `calibrated_ms`, looking after `rest` frames.
    pub fn new(calibrated_ms: f64, rest: u64) -> Self {
        Self {
            calibrated_ms,
            rest,
            slow_in_a_row: 0,
        }
    }

    /// One frame's segmenter time; true when the counts must be timed again now.
    pub fn observe(&mut self, ms: f64) -> bool {
        if self.rest > 0 {
            self.rest -= 1;
            return false;
        }
        self.slow_in_a_row = if ms > 2.0 * self.calibrated_ms {
            self.slow_in_a_row + 1
        } else {
            0
        };
        self.slow_in_a_row >= Self::PATIENCE
    }

    pub fn calibrated_ms(&self) -> f64 {
        self.calibrated_ms
    }
}

/// The thread count `--threads auto` keeps: `many` only where it is at least 5 % faster than one
/// thread. A second thread that must wait for a core busy with another job is slower, not faster
/// (and a re-check catches one that becomes so); below 5 % the gain is within the noise of a
/// short measurement. Idle, 2 threads measured 9-28 % faster on 2 cores (docs/acquire.md).
pub fn choose_threads(one_ms: f64, many_ms: f64, many: usize) -> usize {
    if many > 1 && many_ms.is_finite() && many_ms < 0.95 * one_ms {
        many
    } else {
        1
    }
}

/// A test frame for timing: seeded pseudo-random grey levels (the network's cost does not depend
/// on the content; the same bytes every run).
fn test_frame(size: usize) -> Vec<u8> {
    use rand::RngExt;
    let mut rng = crate::util::rng(0x7E57, 0);
    (0..size * size).map(|_| rng.random::<u8>()).collect()
}

impl Perception for SegPerception {
    fn kind(&self) -> PerceptionKind {
        PerceptionKind::Seg
    }

    fn describe(&self) -> String {
        let c = self.segmenter.config();
        let srg = if c.srg.is_some() {
            format!(", SRG pair loop {}", crate::util::simd::level().name())
        } else {
            String::new()
        };
        let conf = self.segmenter.nms.conf_threshold;
        let conf = if conf == crate::seg::NmsConfig::predict().conf_threshold {
            String::new()
        } else {
            format!(", conf {conf}")
        };
        format!(
            "seg ({}, {} classes, imgsz {}, {}{srg}{conf})",
            self.weights.display(),
            c.num_classes,
            c.imgsz,
            self.segmenter.layout_description()
        ) + &self
            .segmenter
            .auto_choice()
            .map_or(String::new(), |c| format!("; --precision auto: {}", c.summary()))
    }

    fn auto_path(&self) -> Option<&'static str> {
        self.segmenter.auto_choice().map(|c| c.path.name)
    }

    fn input_size(&self) -> Option<usize> {
        Some(self.segmenter.config().imgsz)
    }

    fn thread_rechecks(&self) -> &[ThreadRecheck] {
        &self.rechecks
    }

    fn perceive(&mut self, frame: &Frame) -> Result<Percept> {
        let g = frame.geometry;
        let t = std::time::Instant::now();
        let s = self.segmenter.predict(&frame.image, g.width, g.height)?;
        let ms = 1e3 * t.elapsed().as_secs_f64();
        self.frames += 1;
        if let Some(guard) = &mut self.guard {
            if guard.observe(ms) {
                let calibrated_ms = guard.calibrated_ms();
                let calibration = self.calibrate_threads(self.many, g.width.max(g.height))?;
                self.rechecks.push(ThreadRecheck {
                    frame: self.frames,
                    ms,
                    calibrated_ms,
                    calibration,
                });
            }
        }
        let instances = s
            .instances
            .into_iter()
            .map(|i| PerceivedInstance {
                class_id: i.class_id,
                score: i.score,
                box_xyxy_px: i.box_xyxy_px,
                mask: i.mask,
            })
            .collect();
        Ok(Percept {
            class_map: s.class_map,
            instances,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_threads_keep_one_unless_the_other_count_is_clearly_faster() {
        assert_eq!(choose_threads(36.0, 28.0, 2), 2);
        assert_eq!(choose_threads(36.0, 33.0, 2), 2, "8 % faster");
        assert_eq!(choose_threads(36.0, 35.0, 2), 1, "3 % faster is within the noise");
        assert_eq!(choose_threads(36.0, 70.0, 2), 1, "a busy second core");
        assert_eq!(choose_threads(36.0, 10.0, 1), 1);
        assert_eq!(choose_threads(36.0, f64::NAN, 4), 1);
    }

    #[test]
    fn the_guard_asks_for_a_recheck_on_a_sustained_slowdown_only() {
        let mut g = ThreadGuard::new(30.0, 0);
        // isolated slow frames (a page fault, a short burst elsewhere) are tolerated
        for ms in [31.0, 90.0, 29.0, 80.0, 85.0, 70.0, 95.0, 30.0] {
            assert!(!g.observe(ms));
        }
        for _ in 1..ThreadGuard::PATIENCE {
            assert!(!g.observe(400.0));
        }
        assert!(g.observe(400.0), "the fifth slow frame in a row");
        // a resting watch (after a re-check) looks again only after its rest
        let mut g = ThreadGuard::new(30.0, 10);
        for _ in 0..10 + ThreadGuard::PATIENCE - 1 {
            assert!(!g.observe(400.0));
        }
        assert!(g.observe(400.0));
    }

    #[test]
    fn the_test_frame_is_the_same_every_time_and_not_flat() {
        let a = test_frame(64);
        assert_eq!(a, test_frame(64));
        assert_eq!(a.len(), 64 * 64);
        let distinct: std::collections::BTreeSet<u8> = a.iter().copied().collect();
        assert!(distinct.len() > 200, "{} grey levels", distinct.len());
    }
}
