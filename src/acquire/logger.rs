//! The run log writer on its own thread: the loop hands over whole frames (owned buffers and
//! records) through a bounded channel, and the thread extracts the mask outlines, encodes,
//! compresses and writes them while the loop goes on (the overlap that keeps logging off the
//! loop's critical path). One frame is written as one MCAP frame group; the file is flushed after
//! every episode, so a crash loses at most the episode in progress. The thread also draws the
//! frame's image into `/scene` ([`ImageMesh`]), colours `/us/labels_rgb`, and, with `--live`,
//! serves every message it writes on the Foxglove WebSocket server ([`LiveServer`]).

use super::live::LiveServer;
use super::records::{EpisodeRecord, FeaturesRecord, StepRecord};
use super::scene::{self, ImageMesh};
use crate::anatomy::NUM_CLASSES;
use crate::logs::polygon::{self, PolygonOptions};
use crate::logs::{self, topics, LogWriter, SampleRecord, Stamp, WriteSummary};
use crate::sim::{ProbePose, SectorGeometry};
use anyhow::{anyhow, Context, Result};
use foxglove::messages::log::Level;
use foxglove::messages::{scene_entity_deletion, KeyValuePair, SceneUpdate};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::thread::JoinHandle;

/// Metadata key of a `/seg/annotations` outline holding its class id.
pub(super) const CLASS_KEY: &str = "class_id";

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
    /// Scene update of this frame (the episode's scene on its first frame); the writer stamps it
    /// with the frame's time and adds the frame's image in its plane.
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

/// Where the writer thread puts each message: the MCAP file and, with `--live`, the WebSocket
/// server (the same message, encoded again only when a client subscribed to its topic).
struct Out<'a> {
    w: &'a mut LogWriter,
    live: Option<&'a mut LiveServer>,
}

impl Out<'_> {
    fn proto<M: foxglove::Encode>(&mut self, topic: &str, st: Stamp, msg: &M) -> Result<()> {
        self.w.write_proto(topic, st, msg)?;
        if let Some(l) = self.live.as_deref_mut() {
            l.publish_proto(topic, st.log_time_ns, msg, None);
        }
        Ok(())
    }

    fn json<T: serde::Serialize>(&mut self, topic: &str, st: Stamp, value: &T) -> Result<()> {
        self.w.write_json(topic, st, value)?;
        if let Some(l) = self.live.as_deref_mut() {
            l.publish_json(topic, st.log_time_ns, value);
        }
        Ok(())
    }

    fn mono8(&mut self, topic: &str, st: Stamp, g: &SectorGeometry, data: &[u8]) -> Result<()> {
        self.w.write_mono8(topic, st, g.width, g.height, data)?;
        if let Some(l) = self.live.as_deref_mut().filter(|l| l.wants(topic)) {
            let img = logs::mono8_image(st.log_time_ns, g.width as u32, g.height as u32, data.to_vec());
            l.publish_proto(topic, st.log_time_ns, &img, None);
        }
        Ok(())
    }

    fn pose(&mut self, st: Stamp, pose: &ProbePose) -> Result<()> {
        self.w.write_pose(st, pose)?;
        if let Some(l) = self.live.as_deref_mut() {
            let t = st.log_time_ns;
            l.publish_proto(topics::TF, t, &logs::world_probe_transform(t, pose), None);
            l.publish_proto(topics::TF, t, &logs::probe_image_transform(t), None);
            l.publish_proto(topics::PROBE_POSE, t, &logs::probe_pose_in_frame(t, pose), None);
        }
        Ok(())
    }

    fn sample(&mut self, st: Stamp, sample: &SampleRecord) -> Result<()> {
        self.w.write_sample(st, sample)?;
        if let Some(l) = self.live.as_deref_mut() {
            l.publish_json(topics::DATASET_SAMPLE, st.log_time_ns, sample);
        }
        Ok(())
    }
}

/// What the writer thread keeps between frames.
#[derive(Default)]
struct WriterState {
    /// The image mesh of `/scene` for the frames' geometry (built on the first frame).
    mesh: Option<ImageMesh>,
    /// The scene of the current episode, for live clients that subscribe mid-episode.
    episode_scene: Option<SceneUpdate>,
}

fn write_frame(out: &mut Out, state: &mut WriterState, f: &FrameLog) -> Result<()> {
    let g = f.geometry;
    let st = f.stamp;
    out.mono8(topics::US_IMAGE, st, &g, &f.image)?;
    if let Some(l) = &f.labels {
        out.mono8(topics::US_LABELS, st, &g, l)?;
        if l.len() == g.width * g.height {
            let rgb = logs::label_rgb_image(st.log_time_ns, g.width as u32, g.height as u32, l);
            out.proto(topics::US_LABELS_RGB, st, &rgb)?;
        }
    }
    let outlines = polygon::class_polygons(&f.class_map, g.width, g.height, NUM_CLASSES, &PolygonOptions::default());
    let mut ann = logs::mask_outlines(st.log_time_ns, &outlines);
    // The class of each outline travels as metadata (replay rasterises the outlines back).
    for (p, (class, _)) in ann.points.iter_mut().zip(&outlines) {
        p.metadata.push(KeyValuePair {
            key: CLASS_KEY.into(),
            value: class.to_string(),
        });
    }
    out.proto(topics::SEG_ANNOTATIONS, st, &ann)?;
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
        out.json(topics::SEG_INSTANCES, st, &serde_json::json!({ "instances": inst }))?;
    }
    out.json(topics::ANATOMY_FEATURES, st, &f.features)?;
    out.json(topics::RL_STEP, st, &f.step)?;
    out.pose(st, &f.pose)?;
    if let Some(s) = &f.scene {
        let mut s = s.clone();
        // the episode's scene is built before its first frame: it gets the frame's time
        scene::set_timestamps(&mut s, st.log_time_ns);
        if s.deletions
            .iter()
            .any(|d| d.r#type == scene_entity_deletion::Type::All as i32)
        {
            state.episode_scene = Some(s.clone());
        }
        let mesh = match &mut state.mesh {
            Some(m) if *m.geometry() == g => m,
            slot => slot.insert(ImageMesh::new(&g)),
        };
        s.entities.push(mesh.entity(&f.image, st.log_time_ns));
        if let Some(l) = out.live.as_deref_mut() {
            // a client that subscribed mid-episode gets the episode's scene first
            for sink in l.take_scene_subscribers() {
                if let Some(e) = &state.episode_scene {
                    let mut e = e.clone();
                    scene::set_timestamps(&mut e, st.log_time_ns);
                    l.publish_proto(topics::SCENE, st.log_time_ns, &e, Some(sink));
                }
            }
        }
        out.proto(topics::SCENE, st, &s)?;
    }
    out.sample(st, &f.sample)?;
    Ok(())
}

impl RunLogger {
    /// Start the writer thread on `writer`.
    pub fn spawn(writer: LogWriter) -> Result<Self> {
        Self::spawn_live(writer, None)
    }

    /// Start the writer thread on `writer`, serving every message on `live` as well (the
    /// server stops when the log is finished).
    pub fn spawn_live(mut writer: LogWriter, mut live: Option<LiveServer>) -> Result<Self> {
        let (tx, rx) = sync_channel::<LogItem>(CHANNEL_FRAMES);
        let handle = std::thread::Builder::new()
            .name("usview-log".into())
            .spawn(move || -> Result<LogStats> {
                let (mut frames, mut frame_secs) = (0u64, 0.0f64);
                let mut state = WriterState::default();
                for item in rx {
                    let mut out = Out {
                        w: &mut writer,
                        live: live.as_mut(),
                    };
                    match item {
                        LogItem::Frame(f) => {
                            let t = std::time::Instant::now();
                            write_frame(&mut out, &mut state, &f)?;
                            frames += 1;
                            frame_secs += t.elapsed().as_secs_f64();
                        }
                        LogItem::Episode(st, rec) => {
                            out.json(topics::EPISODE, st, &*rec)?;
                            out.w.flush()?;
                        }
                        LogItem::Line(st, level, msg) => {
                            out.proto(topics::LOG, st, &logs::log_line(st.log_time_ns, level, "acquire", &msg))?;
                        }
                        LogItem::Flush => out.w.flush()?,
                    }
                }
                drop(live);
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
