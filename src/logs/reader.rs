//! Reading usview MCAP files: a lenient record scanner that recovers every whole chunk of a file
//! cut short, and the dataset view that groups messages into frames.

use super::topics;
use super::{fox, LogError, SampleRecord, UsviewMetadata, ViewKind};
use crate::sim::SectorGeometry;
use foxglove::Decode;
use mcap::records::{op, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;
use std::sync::Arc;

/// A message as stored: its channel's topic and schema name, header fields and payload.
#[derive(Debug, Clone)]
pub struct RawMessage {
    pub topic: Arc<str>,
    pub schema_name: Arc<str>,
    pub message_encoding: Arc<str>,
    /// The MCAP `sequence`: the frame index in usview files.
    pub sequence: u32,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// Why and where reading stopped early: the file was cut short or damaged after `messages`
/// messages (all of them from whole chunks).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// Messages recovered before the damage.
    pub messages_recovered: u64,
    /// Frames recovered (set by [`DatasetReader`]; 0 from a bare [`McapScan`]).
    pub frames_recovered: u64,
    pub cause: String,
}

/// One item of a scan.
#[derive(Debug)]
pub enum ScanItem {
    Metadata(mcap::records::Metadata),
    Message(RawMessage),
}

struct ChannelInfo {
    topic: Arc<str>,
    schema_name: Arc<str>,
    message_encoding: Arc<str>,
}

/// Streams the metadata records and messages of an MCAP file in file order, pulling bytes as
/// needed (memory scales with one chunk). Chunks are CRC-checked whole before any of their
/// messages is yielded, so a file cut short or damaged yields exactly its whole chunks; the scan
/// then ends and [`McapScan::truncation`] says why.
pub struct McapScan {
    path: String,
    file: BufReader<File>,
    lin: LinearReader,
    schemas: HashMap<u16, Arc<str>>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    saw_footer: bool,
    done: bool,
    messages: u64,
    bytes: u64,
    file_len: u64,
    truncation: Option<Truncation>,
}

enum PullError {
    Io(std::io::Error),
    Mcap(mcap::McapError),
}

impl From<mcap::McapError> for PullError {
    fn from(e: mcap::McapError) -> Self {
        PullError::Mcap(e)
    }
}

impl McapScan {
    /// Open `path`; fails when it cannot be read or does not start like an MCAP file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, LogError> {
        let path_ref = path.as_ref();
        let ps = path_ref.display().to_string();
        let file = File::open(path_ref).map_err(|err| LogError::Io { path: ps.clone(), err })?;
        let len = file
            .metadata()
            .map_err(|err| LogError::Io { path: ps.clone(), err })?
            .len();
        let mut magic = [0u8; 8];
        let mut head = BufReader::new(file);
        let got = read_full(&mut head, &mut magic).map_err(|err| LogError::Io { path: ps.clone(), err })?;
        if got < magic.len() || magic != mcap::MAGIC {
            let cause = if got < magic.len() {
                format!("{len} bytes, too short")
            } else {
                "bad magic".to_string()
            };
            return Err(LogError::NotMcap { path: ps, cause });
        }
        // Records larger than the file cannot be whole; chunks may decompress to more.
        let limit = usize::try_from(len.saturating_mul(8).clamp(64 << 20, 2 << 30)).unwrap_or(usize::MAX);
        let lin = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_prevalidate_chunk_crcs(true)
                .with_record_length_limit(limit),
        );
        Ok(Self {
            path: ps,
            file: head,
            lin,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            saw_footer: false,
            done: false,
            messages: 0,
            bytes: magic.len() as u64,
            file_len: len,
            truncation: None,
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// Messages yielded so far.
    pub fn messages_read(&self) -> u64 {
        self.messages
    }

    /// Bytes of the file consumed so far and the file's length (for progress bars).
    pub fn progress_bytes(&self) -> (u64, u64) {
        (self.bytes, self.file_len)
    }

    /// Set once the scan ended early (file cut short or damaged).
    pub fn truncation(&self) -> Option<&Truncation> {
        self.truncation.as_ref()
    }

    /// The next metadata record or message; `Ok(None)` at the end of the data, including an
    /// early end (see [`McapScan::truncation`]). Only I/O errors are errors.
    pub fn next_item(&mut self) -> Result<Option<ScanItem>, LogError> {
        if self.done {
            return Ok(None);
        }
        match self.pull() {
            Ok(Some(item)) => {
                if matches!(item, ScanItem::Message(_)) {
                    self.messages += 1;
                }
                Ok(Some(item))
            }
            Ok(None) => {
                self.done = true;
                if !self.saw_footer {
                    self.stop("the file ends before its footer (not finished)".to_string());
                }
                Ok(None)
            }
            Err(PullError::Mcap(e)) => {
                self.done = true;
                self.stop(e.to_string());
                Ok(None)
            }
            Err(PullError::Io(err)) => {
                self.done = true;
                Err(LogError::Io {
                    path: self.path.clone(),
                    err,
                })
            }
        }
    }

    fn stop(&mut self, cause: String) {
        self.truncation = Some(Truncation {
            messages_recovered: self.messages,
            frames_recovered: 0,
            cause,
        });
    }

    fn pull(&mut self) -> Result<Option<ScanItem>, PullError> {
        loop {
            let event = match self.lin.next_event() {
                None => return Ok(None),
                Some(e) => e?,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.lin.insert(need);
                    let got = loop {
                        match self.file.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => return Err(PullError::Io(e)),
                        }
                    };
                    self.bytes += got as u64;
                    self.lin.notify_read(got);
                }
                LinearReadEvent::Record { opcode, data } => match opcode {
                    op::FOOTER => self.saw_footer = true,
                    op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA => match mcap::parse_record(opcode, data)? {
                        Record::Schema { header, .. } => {
                            self.schemas.insert(header.id, Arc::from(header.name.as_str()));
                        }
                        Record::Channel(c) => {
                            let schema_name = match c.schema_id {
                                0 => Arc::from(""),
                                id => self
                                    .schemas
                                    .get(&id)
                                    .cloned()
                                    .ok_or(mcap::McapError::UnknownSchema(c.topic.clone(), id))?,
                            };
                            let info = ChannelInfo {
                                topic: Arc::from(c.topic.as_str()),
                                schema_name,
                                message_encoding: Arc::from(c.message_encoding.as_str()),
                            };
                            self.channels.insert(c.id, Arc::new(info));
                        }
                        Record::Message { header, data } => {
                            let ch = self
                                .channels
                                .get(&header.channel_id)
                                .ok_or(mcap::McapError::UnknownChannel(header.sequence, header.channel_id))?;
                            return Ok(Some(ScanItem::Message(RawMessage {
                                topic: ch.topic.clone(),
                                schema_name: ch.schema_name.clone(),
                                message_encoding: ch.message_encoding.clone(),
                                sequence: header.sequence,
                                log_time_ns: header.log_time,
                                data: data.into_owned(),
                            })));
                        }
                        Record::Metadata(m) => return Ok(Some(ScanItem::Metadata(m))),
                        _ => {}
                    },
                    _ => {}
                },
            }
        }
    }
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// One frame of a dataset: the B-mode image and what was logged with it.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetFrame {
    /// Frame index (the MCAP `sequence` of the frame's messages).
    pub index: u32,
    pub log_time_ns: u64,
    pub width: usize,
    pub height: usize,
    /// `/us/image`, packed mono8, row-major.
    pub image: Vec<u8>,
    /// `/us/labels`, packed class map (0 background, 1 + class id), when logged.
    pub labels: Option<Vec<u8>>,
    /// `world_from_probe` as `[x, y, z (mm), qx, qy, qz, qw]` (`ProbePose::from_array`).
    pub pose: Option<[f64; 7]>,
    pub phantom_seed: Option<u64>,
    pub view: Option<ViewKind>,
    /// The renderer's artifacts record (JSON null when absent).
    pub artifacts: serde_json::Value,
    /// The full `/dataset/sample` record, when logged.
    pub sample: Option<SampleRecord>,
}

impl DatasetFrame {
    /// Tags of the renderer's artifacts on this frame ([`crate::sim::render::ARTIFACT_TAGS`]);
    /// empty when the frame has no artifacts record (e.g. YOLO folders).
    pub fn artifact_tags(&self) -> Vec<&'static str> {
        serde_json::from_value::<crate::sim::Artifacts>(self.artifacts.clone())
            .map(|a| a.tags())
            .unwrap_or_default()
    }
}

#[derive(Default)]
struct FrameBuilder {
    index: u32,
    log_time_ns: u64,
    image: Option<(usize, usize, Vec<u8>)>,
    labels: Option<(usize, usize, Vec<u8>)>,
    pose: Option<[f64; 7]>,
    sample: Option<SampleRecord>,
}

impl FrameBuilder {
    fn holds(&self, topic: &str) -> bool {
        match topic {
            topics::US_IMAGE => self.image.is_some(),
            topics::US_LABELS => self.labels.is_some(),
            topics::PROBE_POSE => self.pose.is_some(),
            topics::DATASET_SAMPLE => self.sample.is_some(),
            _ => false,
        }
    }
}

/// The frames of a usview MCAP file, in file order.
///
/// Grouping: consecutive messages with the same MCAP `sequence` form one frame; a frame also
/// ends after its `/dataset/sample` record or when a topic it already holds repeats. Frames
/// without an `/us/image` (e.g. RL step records) are skipped. A file cut short yields its whole
/// frames and a one-line warning on stderr (see [`DatasetReader::truncation`]).
pub struct DatasetReader {
    scan: McapScan,
    meta: UsviewMetadata,
    pending: VecDeque<RawMessage>,
    current: Option<FrameBuilder>,
    ready: VecDeque<DatasetFrame>,
    frames: u64,
    finished: bool,
    failed: bool,
    warn: bool,
    warned: bool,
}

impl DatasetReader {
    /// Open a usview MCAP file and read its `usview` metadata record.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, LogError> {
        let mut scan = McapScan::open(path)?;
        let mut pending = VecDeque::new();
        let meta = loop {
            match scan.next_item()? {
                Some(ScanItem::Metadata(m)) if m.name == topics::METADATA_NAME => {
                    break UsviewMetadata::from_record(scan.path(), &m)?;
                }
                Some(ScanItem::Message(msg)) => pending.push_back(msg),
                Some(ScanItem::Metadata(_)) => {}
                None => {
                    let path = scan.path().to_string();
                    return Err(match scan.truncation() {
                        Some(t) if t.messages_recovered == 0 && !t.cause.contains("footer") => LogError::NotMcap {
                            path,
                            cause: format!("unreadable: {}", t.cause),
                        },
                        _ => LogError::MissingMetadata { path },
                    });
                }
            }
        };
        Ok(Self {
            scan,
            meta,
            pending,
            current: None,
            ready: VecDeque::new(),
            frames: 0,
            finished: false,
            failed: false,
            warn: true,
            warned: false,
        })
    }

    /// Do not print the truncation warning (the caller reports [`DatasetReader::truncation`]).
    pub fn quiet(mut self) -> Self {
        self.warn = false;
        self
    }

    pub fn metadata(&self) -> &UsviewMetadata {
        &self.meta
    }

    pub fn geometry(&self) -> &SectorGeometry {
        &self.meta.geometry
    }

    pub fn path(&self) -> &str {
        self.scan.path()
    }

    /// Bytes of the file consumed so far and the file's length (for progress bars).
    pub fn progress_bytes(&self) -> (u64, u64) {
        self.scan.progress_bytes()
    }

    /// Frames yielded so far.
    pub fn frames_read(&self) -> u64 {
        self.frames
    }

    /// Set when the file was cut short or damaged; final once the iterator returned `None`.
    pub fn truncation(&self) -> Option<Truncation> {
        self.scan.truncation().map(|t| Truncation {
            frames_recovered: self.frames,
            ..t.clone()
        })
    }

    fn bad(&self, frame: u32, topic: &str, msg: String) -> LogError {
        LogError::BadMessage {
            path: self.path().to_string(),
            frame,
            topic: topic.to_string(),
            msg,
        }
    }

    fn decode_image(&self, m: &RawMessage) -> Result<(usize, usize, Vec<u8>), LogError> {
        let img = foxglove::messages::RawImage::decode(&m.data[..])
            .map_err(|e| self.bad(m.sequence, &m.topic, format!("not a foxglove.RawImage: {e}")))?;
        if img.encoding != "mono8" && img.encoding != "8UC1" {
            return Err(self.bad(
                m.sequence,
                &m.topic,
                format!("encoding {:?}, expected mono8", img.encoding),
            ));
        }
        let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
        let g = &self.meta.geometry;
        if (w, h) != (g.width, g.height) {
            return Err(self.bad(
                m.sequence,
                &m.topic,
                format!("image is {w}x{h} (WxH), the metadata geometry {}x{}", g.width, g.height),
            ));
        }
        let need = if h == 0 { 0 } else { step * (h - 1) + w };
        if step < w || img.data.len() < need {
            return Err(self.bad(
                m.sequence,
                &m.topic,
                format!("{} data bytes for {w}x{h} with step {step}", img.data.len()),
            ));
        }
        let data = if step == w {
            img.data[..w * h].to_vec()
        } else {
            (0..h)
                .flat_map(|r| img.data[r * step..r * step + w].iter().copied())
                .collect()
        };
        Ok((w, h, data))
    }

    /// Add a message to the current frame; frames it closes go to `ready`.
    fn push(&mut self, m: RawMessage) -> Result<(), LogError> {
        let starts_new = match &self.current {
            Some(f) => f.index != m.sequence || f.holds(&m.topic),
            None => true,
        };
        if starts_new {
            self.close_frame();
            self.current = Some(FrameBuilder {
                index: m.sequence,
                log_time_ns: m.log_time_ns,
                ..Default::default()
            });
        }
        match &*m.topic {
            topics::US_IMAGE => {
                let img = self.decode_image(&m)?;
                self.cur().image = Some(img);
            }
            topics::US_LABELS => {
                let img = self.decode_image(&m)?;
                self.cur().labels = Some(img);
            }
            topics::PROBE_POSE => {
                let p = foxglove::messages::PoseInFrame::decode(&m.data[..])
                    .map_err(|e| self.bad(m.sequence, &m.topic, format!("not a foxglove.PoseInFrame: {e}")))?;
                let a = fox::pose_array_mm(&p)
                    .ok_or_else(|| self.bad(m.sequence, &m.topic, "pose missing or not a unit quaternion".into()))?;
                self.cur().pose = Some(a);
            }
            topics::DATASET_SAMPLE => {
                let s: SampleRecord = serde_json::from_slice(&m.data)
                    .map_err(|e| self.bad(m.sequence, &m.topic, format!("bad sample record: {e}")))?;
                self.cur().sample = Some(s);
                // The sample record is written last: it closes the frame.
                self.close_frame();
            }
            _ => {}
        }
        Ok(())
    }

    fn cur(&mut self) -> &mut FrameBuilder {
        self.current.get_or_insert_with(FrameBuilder::default)
    }

    fn close_frame(&mut self) {
        let Some(f) = self.current.take() else { return };
        let Some((width, height, image)) = f.image else { return };
        let sample = f.sample;
        let pose = sample.as_ref().map(|s| s.pose_mm_xyzw).or(f.pose);
        self.ready.push_back(DatasetFrame {
            index: f.index,
            log_time_ns: f.log_time_ns,
            width,
            height,
            image,
            labels: f.labels.map(|l| l.2),
            pose,
            phantom_seed: sample.as_ref().and_then(|s| s.phantom_seed),
            view: sample.as_ref().map(|s| s.view),
            artifacts: sample.as_ref().map(|s| s.artifacts.clone()).unwrap_or_default(),
            sample,
        });
    }

    fn next_frame(&mut self) -> Result<Option<DatasetFrame>, LogError> {
        loop {
            if let Some(f) = self.ready.pop_front() {
                self.frames += 1;
                return Ok(Some(f));
            }
            if self.finished {
                return Ok(None);
            }
            let msg = match self.pending.pop_front() {
                Some(m) => Some(m),
                None => loop {
                    match self.scan.next_item()? {
                        Some(ScanItem::Message(m)) => break Some(m),
                        Some(ScanItem::Metadata(_)) => continue,
                        None => break None,
                    }
                },
            };
            match msg {
                Some(m) => self.push(m)?,
                None => {
                    self.close_frame();
                    self.finished = true;
                }
            }
        }
    }
}

impl Iterator for DatasetReader {
    type Item = Result<DatasetFrame, LogError>;

    /// The next whole frame; after an error the iteration ends.
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.next_frame() {
            Ok(Some(f)) => Some(Ok(f)),
            Ok(None) => {
                if self.warn && !self.warned {
                    self.warned = true;
                    if let Some(t) = self.truncation() {
                        eprintln!(
                            "usview: warning: {} is cut short or damaged ({}); recovered {} messages in {} frames",
                            self.path(),
                            t.cause,
                            t.messages_recovered,
                            t.frames_recovered
                        );
                    }
                }
                None
            }
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// Read every frame of a usview MCAP file (see [`DatasetReader`]).
pub fn read_frames(path: impl AsRef<Path>) -> Result<(UsviewMetadata, Vec<DatasetFrame>), LogError> {
    let mut r = DatasetReader::open(path)?;
    let frames = r.by_ref().collect::<Result<Vec<_>, _>>()?;
    Ok((r.meta.clone(), frames))
}
