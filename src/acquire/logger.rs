//! The run log writer on its own thread: the loop hands over whole frames (owned buffers and
//! records) through a bounded channel, and the thread extracts the mask outlines, encodes,
//! compresses and writes them while the loop goes on (the overlap that keeps logging off the
//! loop's critical path). One frame is written as one MCAP frame group; the file is flushed after
//! every episode, so a crash loses at most the episode in progress.

use super::records::{EpisodeRecord, FeaturesRecord, StepRecord};
use crate::anatomy::NUM_CLASSES;
use crate::logs::polygon::{self, PolygonOptions};
use crate::logs::{self, topics, LogWriter, SampleRecord, Stamp, WriteSummary};
use crate::sim::{ProbePose, SectorGeometry};
use anyhow::{anyhow, Context, Result};
use foxglove::messages::log::Level;
use foxglove::messages::{KeyValuePair, SceneUpdate};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::thread::JoinHandle;

/// Metadata key of a `/seg/annotations` outline holding its class id.
pub const CLASS_KEY: &str = "class_id";

/// Frames in flight between the loop and the writer thread.
const CHANNEL_FRAMES: usize = 8;

/// Everything logged for one loop frame.
#[derive(Debug, Clone)]
pub struct FrameLog {
    pub stamp: Stamp,
    pub geometry: SectorGeometry,
    pub image: Vec<u8>,
    /// Ground-truth class map (`/us/labels`), when known.
    pub labels: Option<Vec<u8>>,
    /// Perceived class map (outlined on `/seg/annotations`).
    pub class_map: Vec<u8>,
    /// Detected instances `(class, score, box)` for `/seg/instances` (segmenters only).
    pub instances: Vec<(usize, f32, [f32; 4])>,
    pub pose: ProbePose,
    pub features: FeaturesRecord,
    pub step: StepRecord,
    pub sample: SampleRecord,
    /// Scene update of this frame (the episode's scene on its first frame).
    pub scene: Option<SceneUpdate>,
}

/// One item for the writer thread.
#[derive(Debug)]
pub enum LogItem {
    Frame(Box<FrameLog>),
    Episode(Stamp, Box<EpisodeRecord>),
    Line(Stamp, Level, String),
    /// Close the chunk: everything so far survives a crash.
    Flush,
}

/// The writer thread and the sending end of its channel.
pub struct RunLogger {
    tx: Option<SyncSender<LogItem>>,
    handle: Option<JoinHandle<Result<LogStats>>>,
}

/// What the writer thread did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogStats {
    pub write: WriteSummary,
    /// Loop frames written.
    pub frames: u64,
    /// Time the thread spent outlining, encoding, compressing and writing frames (s).
    pub frame_secs: f64,
}

fn write_frame(w: &mut LogWriter, f: &FrameLog) -> Result<()> {
    let (wd, ht) = (f.geometry.width, f.geometry.height);
    let st = f.stamp;
    w.write_mono8(topics::US_IMAGE, st, wd, ht, &f.image)?;
    if let Some(l) = &f.labels {
        w.write_mono8(topics::US_LABELS, st, wd, ht, l)?;
    }
    let outlines = polygon::class_polygons(&f.class_map, wd, ht, NUM_CLASSES, &PolygonOptions::default());
    let mut ann = logs::mask_outlines(st.log_time_ns, &outlines);
    // The class of each outline travels as metadata (replay rasterises the outlines back).
    for (p, (class, _)) in ann.points.iter_mut().zip(&outlines) {
        p.metadata.push(KeyValuePair {
            key: CLASS_KEY.into(),
            value: class.to_string(),
        });
    }
    w.write_proto(topics::SEG_ANNOTATIONS, st, &ann)?;
    if !f.instances.is_empty() {
        let inst: Vec<serde_json::Value> = f
            .instances
            .iter()
            .map(|(c, s, b)| {
                let name = crate::anatomy::Entity::from_class_id(*c)
                    .map(|e| e.name())
                    .unwrap_or("?");
                serde_json::json!({"class": c, "name": name, "score": s, "box_xyxy": b})
            })
            .collect();
        w.write_json(topics::SEG_INSTANCES, st, &serde_json::json!({ "instances": inst }))?;
    }
    w.write_json(topics::ANATOMY_FEATURES, st, &f.features)?;
    w.write_json(topics::RL_STEP, st, &f.step)?;
    w.write_pose(st, &f.pose)?;
    if let Some(s) = &f.scene {
        w.write_proto(topics::SCENE, st, s)?;
    }
    w.write_sample(st, &f.sample)?;
    Ok(())
}

impl RunLogger {
    /// Start the writer thread on `writer`.
    pub fn spawn(mut writer: LogWriter) -> Result<Self> {
        let (tx, rx) = sync_channel::<LogItem>(CHANNEL_FRAMES);
        let handle = std::thread::Builder::new()
            .name("usview-log".into())
            .spawn(move || -> Result<LogStats> {
                let (mut frames, mut frame_secs) = (0u64, 0.0f64);
                for item in rx {
                    match item {
                        LogItem::Frame(f) => {
                            let t = std::time::Instant::now();
                            write_frame(&mut writer, &f)?;
                            frames += 1;
                            frame_secs += t.elapsed().as_secs_f64();
                        }
                        LogItem::Episode(st, rec) => {
                            writer.write_json(topics::EPISODE, st, &*rec)?;
                            writer.flush()?;
                        }
                        LogItem::Line(st, level, msg) => {
                            writer.write_proto(
                                topics::LOG,
                                st,
                                &logs::log_line(st.log_time_ns, level, "acquire", &msg),
                            )?;
                        }
                        LogItem::Flush => writer.flush()?,
                    }
                }
                Ok(LogStats {
                    write: writer.finish()?,
                    frames,
                    frame_secs,
                })
            })
            .context("starting the log writer thread")?;
        Ok(Self {
            tx: Some(tx),
            handle: Some(handle),
        })
    }

    /// Queue an item (blocks while the channel is full). When the writer thread stopped on an
    /// error (a full disk, say), that error is returned here, with its cause.
    pub fn send(&mut self, item: LogItem) -> Result<()> {
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| anyhow!("the run log is already finished"))?;
        if tx.send(item).is_ok() {
            return Ok(());
        }
        self.tx.take();
        let cause = match self.handle.take().map(JoinHandle::join) {
            Some(Ok(Err(e))) => e,
            Some(Ok(Ok(_))) => anyhow!("the log writer finished early"),
            Some(Err(_)) => anyhow!("the log writer thread panicked"),
            None => anyhow!("the run log is already finished"),
        };
        Err(cause.context("writing the run log"))
    }

    /// Close the channel, let the thread write what is queued and finish the file.
    pub fn finish(mut self) -> Result<LogStats> {
        self.tx.take();
        let handle = self
            .handle
            .take()
            .ok_or_else(|| anyhow!("the run log is already finished"))?;
        handle.join().map_err(|_| anyhow!("the log writer thread panicked"))?
    }
}

impl Drop for RunLogger {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
