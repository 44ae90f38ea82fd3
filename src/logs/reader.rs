//! Reading usview MCAP files: a lenient record scanner that recovers every whole chunk of a file
//! cut short, and the dataset view that groups messages into frames.

use super::topics;
use super::{fox, LogError, SampleRecord, UsviewMetadata, ViewKind};
use crate::sim::SectorGeometry;
use foxglove::Decode;
use mcap::records::{op, Record};
use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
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

/// What was lost while reading a file cut short or damaged: every whole, intact chunk was read
/// (`messages_recovered` messages), damaged chunks were skipped (`chunks_skipped`, holding
/// `messages_lost` messages where their message indexes say), and the scan may have ended early.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// Messages recovered (all of them from whole, CRC-checked chunks).
    pub messages_recovered: u64,
    /// Frames recovered (set by [`DatasetReader`]; 0 from a bare [`McapScan`]).
    pub frames_recovered: u64,
    /// Damaged chunks skipped.
    pub chunks_skipped: u64,
    /// Messages of the skipped chunks, counted from their message indexes (a lower bound when a
    /// chunk's index is damaged too).
    pub messages_lost: u64,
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

/// Streams the metadata records and messages of an MCAP file in file order, one top-level record
/// at a time (memory scales with one chunk). Each chunk is decompressed and CRC-checked whole
/// before any of its messages is yielded. A damaged chunk is skipped (its messages counted as
/// lost from the message indexes that follow it) and the scan goes on with the next record; where
/// the record framing itself is damaged, the scan jumps to the next chunk listed in the file's
/// summary index when the file has an intact one, and otherwise ends. A file cut short yields
/// exactly its whole chunks. [`McapScan::truncation`] says what was lost and why.
pub struct McapScan {
    path: String,
    file: BufReader<File>,
    schemas: HashMap<u16, Arc<str>>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    /// Items of the chunk being yielded.
    pending: VecDeque<ScanItem>,
    /// Chunk start offsets from the summary index (empty without an intact one).
    chunk_starts: Vec<u64>,
    /// Offset of the next top-level record.
    pos: u64,
    saw_end: bool,
    done: bool,
    last_chunk_damaged: bool,
    messages: u64,
    file_len: u64,
    chunks_skipped: u64,
    messages_lost: u64,
    causes: Vec<String>,
}

/// Record framing: opcode byte + u64 length.
const RECORD_HEAD: u64 = 9;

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
        let mut scan = Self {
            path: ps,
            file: head,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            pending: VecDeque::new(),
            chunk_starts: Vec::new(),
            pos: magic.len() as u64,
            saw_end: false,
            done: false,
            last_chunk_damaged: false,
            messages: 0,
            file_len: len,
            chunks_skipped: 0,
            messages_lost: 0,
            causes: Vec::new(),
        };
        // The summary (when intact) lists every chunk and repeats the schemas and channels, so a
        // damaged chunk holding a channel's definition does not orphan the later chunks.
        if let Ok(Some(index)) = scan.read_summary() {
            scan.chunk_starts = index;
        }
        scan.file.seek(SeekFrom::Start(scan.pos)).map_err(|err| LogError::Io {
            path: scan.path.clone(),
            err,
        })?;
        Ok(scan)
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
        (self.pos.min(self.file_len), self.file_len)
    }

    /// Set when the file was cut short or damaged (final once the scan ended).
    pub fn truncation(&self) -> Option<Truncation> {
        if self.causes.is_empty() {
            return None;
        }
        Some(Truncation {
            messages_recovered: self.messages,
            frames_recovered: 0,
            chunks_skipped: self.chunks_skipped,
            messages_lost: self.messages_lost,
            cause: self.causes.join("; "),
        })
    }

    /// The next metadata record or message; `Ok(None)` at the end of the data, including an
    /// early end (see [`McapScan::truncation`]). Only I/O errors are errors.
    pub fn next_item(&mut self) -> Result<Option<ScanItem>, LogError> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                if matches!(item, ScanItem::Message(_)) {
                    self.messages += 1;
                }
                return Ok(Some(item));
            }
            if self.done {
                return Ok(None);
            }
            self.read_record().map_err(|err| LogError::Io {
                path: self.path.clone(),
                err,
            })?;
        }
    }

    /// The chunk offsets of the summary index (and its schemas and channels), when the file ends
    /// with an intact footer and summary.
    fn read_summary(&mut self) -> std::io::Result<Option<Vec<u64>>> {
        const FOOTER_BODY: u64 = 20;
        let tail = 8 + RECORD_HEAD + FOOTER_BODY;
        if self.file_len < 8 + tail {
            return Ok(None);
        }
        let mut buf = vec![0u8; tail as usize];
        self.file.seek(SeekFrom::Start(self.file_len - tail))?;
        read_full(&mut self.file, &mut buf)?;
        if buf[..1] != [op::FOOTER] || buf[tail as usize - 8..] != *mcap::MAGIC {
            return Ok(None);
        }
        let Ok(Record::Footer(footer)) = mcap::parse_record(op::FOOTER, &buf[RECORD_HEAD as usize..tail as usize - 8])
        else {
            return Ok(None);
        };
        let end = self.file_len - tail;
        if footer.summary_start == 0 || footer.summary_start >= end {
            return Ok(None);
        }
        let mut summary = vec![0u8; (end - footer.summary_start) as usize];
        self.file.seek(SeekFrom::Start(footer.summary_start))?;
        read_full(&mut self.file, &mut summary)?;
        let (mut at, mut starts) = (0usize, Vec::new());
        while at + RECORD_HEAD as usize <= summary.len() {
            let opcode = summary[at];
            let len = u64::from_le_bytes(summary[at + 1..at + 9].try_into().expect("8 bytes"));
            let body_at = at + RECORD_HEAD as usize;
            let Some(body) = usize::try_from(len)
                .ok()
                .and_then(|l| summary.get(body_at..body_at.checked_add(l)?))
            else {
                return Ok(None); // a damaged summary is no index
            };
            match mcap::parse_record(opcode, body) {
                Ok(Record::ChunkIndex(ci)) => starts.push(ci.chunk_start_offset),
                Ok(Record::Schema { header, .. }) => {
                    self.schemas.insert(header.id, Arc::from(header.name.as_str()));
                }
                Ok(Record::Channel(c)) => {
                    if let Some(info) = self.channel_info(&c) {
                        self.channels.insert(c.id, Arc::new(info));
                    }
                }
                Ok(_) => {}
                Err(_) => return Ok(None),
            }
            at = body_at + body.len();
        }
        starts.sort_unstable();
        Ok(Some(starts))
    }

    fn channel_info(&self, c: &mcap::records::Channel) -> Option<ChannelInfo> {
        let schema_name = match c.schema_id {
            0 => Arc::from(""),
            id => self.schemas.get(&id)?.clone(),
        };
        Some(ChannelInfo {
            topic: Arc::from(c.topic.as_str()),
            schema_name,
            message_encoding: Arc::from(c.message_encoding.as_str()),
        })
    }

    /// The framing at `self.pos` is damaged: go on at the next indexed chunk, or end the scan.
    fn resync(&mut self, what: String) -> std::io::Result<()> {
        match self.chunk_starts.iter().find(|&&s| s > self.pos) {
            Some(&next) => {
                self.causes
                    .push(format!("{what}; went on at the next indexed chunk (byte {next})"));
                self.chunks_skipped += 1;
                self.pos = next;
                self.file.seek(SeekFrom::Start(next))?;
            }
            None => {
                self.causes.push(what);
                self.done = true;
            }
        }
        Ok(())
    }

    /// Read the top-level record at `self.pos` and queue what it yields.
    fn read_record(&mut self) -> std::io::Result<()> {
        let mut head = [0u8; RECORD_HEAD as usize];
        let got = read_full(&mut self.file, &mut head)?;
        if got == 0 {
            if !self.saw_end {
                self.causes
                    .push("the file ends before its footer (not finished)".to_string());
            }
            self.done = true;
            return Ok(());
        }
        if got < head.len() {
            self.causes.push(format!(
                "the file ends inside a record header at byte {} (cut short)",
                self.pos
            ));
            self.done = true;
            return Ok(());
        }
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        let room = self.file_len.saturating_sub(self.pos + RECORD_HEAD);
        let known = (op::HEADER..=op::DATA_END).contains(&opcode);
        if !known || len > room {
            let what = if !known {
                format!("damaged record framing at byte {} (opcode {opcode:#04x})", self.pos)
            } else {
                format!(
                    "a record at byte {} runs past the end of the file ({len} bytes, {room} left: cut short or damaged)",
                    self.pos
                )
            };
            return self.resync(what);
        }
        let mut body = vec![0u8; len as usize];
        let got = read_full(&mut self.file, &mut body)?;
        let at = self.pos;
        self.pos += RECORD_HEAD + got as u64;
        if got < body.len() {
            self.causes
                .push(format!("the file ends inside the record at byte {at} (cut short)"));
            self.done = true;
            return Ok(());
        }
        match opcode {
            op::CHUNK => match self.read_chunk(&body) {
                Ok(items) => {
                    self.last_chunk_damaged = false;
                    self.pending.extend(items);
                }
                Err(e) => {
                    self.last_chunk_damaged = true;
                    self.chunks_skipped += 1;
                    self.causes.push(format!("damaged chunk at byte {at} skipped ({e})"));
                }
            },
            op::MESSAGE_INDEX => {
                if self.last_chunk_damaged {
                    if let Ok(Record::MessageIndex(mi)) = mcap::parse_record(opcode, &body) {
                        self.messages_lost += mi.records.len() as u64;
                    }
                }
            }
            op::DATA_END | op::FOOTER => {
                // the data section is complete; the summary after it was read at open
                self.saw_end = true;
                self.done = true;
            }
            _ => {
                self.last_chunk_damaged = false;
                let item = mcap::parse_record(opcode, &body).and_then(|r| self.handle(r));
                match item {
                    Ok(Some(item)) => self.pending.push_back(item),
                    Ok(None) => {}
                    Err(e) => self.causes.push(format!("damaged record at byte {at} skipped ({e})")),
                }
            }
        }
        Ok(())
    }

    /// A schema, channel, message or metadata record (in a chunk or at the top level).
    fn handle(&mut self, record: Record<'_>) -> Result<Option<ScanItem>, mcap::McapError> {
        Ok(match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, Arc::from(header.name.as_str()));
                None
            }
            Record::Channel(c) => {
                let info = self
                    .channel_info(&c)
                    .ok_or_else(|| mcap::McapError::UnknownSchema(c.topic.clone(), c.schema_id))?;
                self.channels.insert(c.id, Arc::new(info));
                None
            }
            Record::Message { header, data } => {
                let ch = self
                    .channels
                    .get(&header.channel_id)
                    .ok_or(mcap::McapError::UnknownChannel(header.sequence, header.channel_id))?;
                Some(ScanItem::Message(RawMessage {
                    topic: ch.topic.clone(),
                    schema_name: ch.schema_name.clone(),
                    message_encoding: ch.message_encoding.clone(),
                    sequence: header.sequence,
                    log_time_ns: header.log_time,
                    data: data.into_owned(),
                }))
            }
            Record::Metadata(m) => Some(ScanItem::Metadata(m)),
            _ => None,
        })
    }

    /// Every item of a chunk, or why it is damaged (nothing of it is used then). Schemas and
    /// channels of a damaged chunk are not registered either.
    fn read_chunk(&mut self, body: &[u8]) -> Result<Vec<ScanItem>, mcap::McapError> {
        let Record::Chunk { header, data } = mcap::parse_record(op::CHUNK, body)? else {
            return Err(mcap::McapError::UnexpectedEoc);
        };
        let records: Vec<Record<'_>> = mcap::read::ChunkReader::new(header, &data)?.collect::<Result<_, _>>()?;
        let (schemas, channels) = (self.schemas.clone(), self.channels.clone());
        let mut items = Vec::new();
        for r in records {
            match self.handle(r) {
                Ok(Some(item)) => items.push(item),
                Ok(None) => {}
                Err(e) => {
                    self.schemas = schemas;
                    self.channels = channels;
                    return Err(e);
                }
            }
        }
        Ok(items)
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

    fn decode_err<E: std::error::Error + Send + Sync + 'static>(
        &self,
        m: &RawMessage,
        what: &'static str,
    ) -> impl FnOnce(E) -> LogError + '_ {
        let (frame, topic) = (m.sequence, m.topic.to_string());
        move |e| LogError::Decode {
            path: self.path().to_string(),
            frame,
            topic,
            what,
            source: Box::new(e),
        }
    }

    fn decode_image(&self, m: &RawMessage) -> Result<(usize, usize, Vec<u8>), LogError> {
        let img =
            foxglove::messages::RawImage::decode(&m.data[..]).map_err(self.decode_err(m, "not a foxglove.RawImage"))?;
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
                    .map_err(self.decode_err(&m, "not a foxglove.PoseInFrame"))?;
                let a = fox::pose_array_mm(&p)
                    .ok_or_else(|| self.bad(m.sequence, &m.topic, "pose missing or not a unit quaternion".into()))?;
                self.cur().pose = Some(a);
            }
            topics::DATASET_SAMPLE => {
                let s: SampleRecord =
                    serde_json::from_slice(&m.data).map_err(self.decode_err(&m, "bad sample record"))?;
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
