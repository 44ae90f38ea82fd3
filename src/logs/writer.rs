//! `LogWriter`: one `mcap::Writer` per file with usview's topics, schemas, metadata record,
//! frame-aligned chunking and flushing.

use super::topics::{self, Encoding};
use super::{fox, LogError, SampleRecord, UsviewMetadata};
use crate::sim::ProbePose;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// A frame longer than this many times `flush_every_messages` is split across chunks.
const MAX_FRAME_MESSAGES_FACTOR: usize = 16;

/// When and where a message happened: its log time (also the message's `timestamp` field and
/// the MCAP publish time) and the frame it belongs to (written as the MCAP `sequence`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Stamp {
    pub frame: u32,
    pub log_time_ns: u64,
}

impl Stamp {
    pub fn new(frame: u32, log_time_ns: u64) -> Self {
        Self { frame, log_time_ns }
    }
    /// Frame `frame` of a regular stream with `period_ns` between frames (frame 0 at t = 0).
    pub fn periodic(frame: u32, period_ns: u64) -> Self {
        Self {
            frame,
            log_time_ns: u64::from(frame).saturating_mul(period_ns),
        }
    }
}

/// Writer settings.
#[derive(Debug, Clone, Copy)]
pub struct WriterOptions {
    /// Close the chunk (and flush to disk) once this many messages were written since the last
    /// flush, at the next frame boundary. A crash loses at most about this many messages.
    pub flush_every_messages: usize,
    /// zstd chunk compression (single-threaded, so the bytes are reproducible).
    pub compress: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            flush_every_messages: 64,
            compress: true,
        }
    }
}

/// What [`LogWriter::finish`] wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteSummary {
    pub messages: u64,
    pub frames: u64,
    pub chunks: u64,
}

/// MCAP writer for usview files.
///
/// Every message goes on a topic of [`topics::TOPICS`] with its registered schema. Messages of
/// one frame share a [`Stamp`]; a chunk is only ever closed between frames (a new
/// `Stamp::frame` starts a frame), so a file cut short holds whole frames only. [`Drop`] finishes
/// the file too, but only `finish` reports errors.
pub struct LogWriter {
    inner: Option<mcap::Writer<BufWriter<File>>>,
    path: PathBuf,
    /// Where the bytes go until [`LogWriter::finish`] renames the file into `path`.
    tmp: PathBuf,
    opts: WriterOptions,
    channels: HashMap<&'static str, u16>,
    schemas: HashMap<&'static str, u16>,
    since_flush: usize,
    last_frame: Option<u32>,
    messages: u64,
    frames: u64,
    chunks: u64,
    buf: Vec<u8>,
}

impl LogWriter {
    /// Create `path` (parent folders too) with default options and write the `usview` metadata.
    pub fn create(path: impl AsRef<Path>, meta: &UsviewMetadata) -> Result<Self, LogError> {
        Self::with_options(path, meta, WriterOptions::default())
    }

    /// Create `path` with `opts` and write the `usview` metadata record first, so that even a
    /// file cut short carries it.
    pub fn with_options(path: impl AsRef<Path>, meta: &UsviewMetadata, opts: WriterOptions) -> Result<Self, LogError> {
        let path = path.as_ref().to_path_buf();
        let ps = path.display().to_string();
        let io = |err| LogError::Io { path: ps.clone(), err };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let tmp = partial_path(&path);
        let file = File::create(&tmp).map_err(|err| LogError::Io {
            path: tmp.display().to_string(),
            err,
        })?;
        crate::util::register_partial(&tmp);
        let mcap_err = |err| LogError::Mcap { path: ps.clone(), err };
        let mut inner = mcap::WriteOptions::new()
            .compression(opts.compress.then_some(mcap::Compression::Zstd))
            .compression_threads(0)
            .chunk_size(None)
            .profile("")
            .library(format!("usview/{}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        inner.write_metadata(&meta.to_record()).map_err(mcap_err)?;
        Ok(Self {
            inner: Some(inner),
            path,
            tmp,
            opts: WriterOptions {
                flush_every_messages: opts.flush_every_messages.max(1),
                ..opts
            },
            channels: HashMap::new(),
            schemas: HashMap::new(),
            since_flush: 0,
            last_frame: None,
            messages: 0,
            frames: 0,
            chunks: 0,
            buf: Vec::new(),
        })
    }

    /// The file's final path (it holds the file once [`LogWriter::finish`] succeeded).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary file the bytes go to until [`LogWriter::finish`] renames it into place.
    pub fn partial_path(&self) -> &Path {
        &self.tmp
    }

    /// Messages written so far.
    pub fn messages_written(&self) -> u64 {
        self.messages
    }

    fn path_str(&self) -> String {
        if self.inner.is_some() {
            format!("{} (in progress as {})", self.path.display(), self.tmp.display())
        } else {
            self.path.display().to_string()
        }
    }

    fn mcap_err(&self, err: mcap::McapError) -> LogError {
        LogError::Mcap {
            path: self.path_str(),
            err,
        }
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, LogError> {
        let path = self.path_str();
        self.inner.as_mut().ok_or(LogError::Finished { path })
    }

    /// Channel id of `topic`, registering schema and channel on first use. `proto` is the
    /// schema of a protobuf message (checked against the topic table); `None` writes JSON.
    fn channel(&mut self, topic: &str, proto: Option<foxglove::Schema>) -> Result<u16, LogError> {
        let spec = topics::spec(topic).ok_or_else(|| LogError::UnknownTopic(topic.to_string()))?;
        if let Some(&id) = self.channels.get(spec.topic) {
            return Ok(id);
        }
        let wrong = |got: &str| LogError::WrongSchema {
            topic: topic.to_string(),
            expected: match spec.encoding {
                Encoding::Protobuf(name) => name.to_string(),
                Encoding::Json { schema_name, .. } => format!("JSON {schema_name}"),
            },
            got: got.to_string(),
        };
        let (name, encoding, data, msg_encoding): (&'static str, &str, Vec<u8>, &str) = match (spec.encoding, proto) {
            (Encoding::Protobuf(name), Some(s)) if s.name == name && s.encoding == "protobuf" => {
                (name, "protobuf", s.data.into_owned(), "protobuf")
            }
            (Encoding::Json { schema_name, schema }, None) => {
                (schema_name, "jsonschema", schema.as_bytes().to_vec(), "json")
            }
            (_, Some(s)) => return Err(wrong(&s.name)),
            (_, None) => return Err(wrong("JSON")),
        };
        let schema_id = match self.schemas.get(name) {
            Some(&id) => id,
            None => {
                let r = self.writer()?.add_schema(name, encoding, &data);
                let id = r.map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(name, id);
                id
            }
        };
        let r = self
            .writer()?
            .add_channel(schema_id, spec.topic, msg_encoding, &BTreeMap::new());
        let id = r.map_err(|e| self.mcap_err(e))?;
        self.channels.insert(spec.topic, id);
        Ok(id)
    }

    fn write_raw(&mut self, channel_id: u16, stamp: Stamp) -> Result<(), LogError> {
        if self.last_frame != Some(stamp.frame) {
            if self.since_flush >= self.opts.flush_every_messages {
                self.flush()?;
            }
            self.last_frame = Some(stamp.frame);
            self.frames += 1;
        } else if self.since_flush >= MAX_FRAME_MESSAGES_FACTOR * self.opts.flush_every_messages {
            // A runaway frame (one frame index for everything) still gets bounded chunks.
            self.flush()?;
        }
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: stamp.frame,
            log_time: stamp.log_time_ns,
            publish_time: stamp.log_time_ns,
        };
        let buf = std::mem::take(&mut self.buf);
        let r = self.writer()?.write_to_known_channel(&header, &buf);
        self.buf = buf;
        r.map_err(|e| self.mcap_err(e))?;
        self.messages += 1;
        self.since_flush += 1;
        Ok(())
    }

    /// Write a Foxglove protobuf message on `topic`.
    pub fn write_proto<M: foxglove::Encode>(&mut self, topic: &str, stamp: Stamp, msg: &M) -> Result<(), LogError> {
        let schema = M::get_schema().ok_or_else(|| LogError::WrongSchema {
            topic: topic.to_string(),
            expected: "a Foxglove schema".into(),
            got: "a message type without a schema".into(),
        })?;
        let name = schema.name.clone();
        let id = self.channel(topic, Some(schema))?;
        self.buf.clear();
        // `M::Error` is not bound `Send + Sync`, so it cannot be kept as the source: its text is.
        msg.encode(&mut self.buf).map_err(|e| LogError::Encode {
            schema: name,
            msg: e.to_string(),
        })?;
        self.write_raw(id, stamp)
    }

    /// Write a JSON record on a JSON `topic`.
    pub fn write_json<T: serde::Serialize>(&mut self, topic: &str, stamp: Stamp, value: &T) -> Result<(), LogError> {
        let id = self.channel(topic, None)?;
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, value).map_err(|e| LogError::Encoder {
            schema: topic.to_string(),
            source: Box::new(e),
        })?;
        self.write_raw(id, stamp)
    }

    /// A packed `mono8` image (`width * height` bytes) on `topic` (`/us/image`, `/us/labels`).
    pub fn write_mono8(
        &mut self,
        topic: &str,
        stamp: Stamp,
        width: usize,
        height: usize,
        data: &[u8],
    ) -> Result<(), LogError> {
        if data.len() != width * height {
            return Err(LogError::Encode {
                schema: "foxglove.RawImage".into(),
                msg: format!("{topic}: {} bytes for a {width}x{height} mono8 image", data.len()),
            });
        }
        let (w, h) = (u32::try_from(width), u32::try_from(height));
        let (Ok(w), Ok(h)) = (w, h) else {
            return Err(LogError::Encode {
                schema: "foxglove.RawImage".into(),
                msg: format!("image {width}x{height} too large"),
            });
        };
        let img = fox::mono8_image(stamp.log_time_ns, w, h, data.to_vec());
        self.write_proto(topic, stamp, &img)
    }

    /// The probe pose: `/tf` world -> probe and probe -> us_image, and `/probe/pose`.
    pub fn write_pose(&mut self, stamp: Stamp, pose: &ProbePose) -> Result<(), LogError> {
        self.write_proto(topics::TF, stamp, &fox::world_probe_transform(stamp.log_time_ns, pose))?;
        self.write_proto(topics::TF, stamp, &fox::probe_image_transform(stamp.log_time_ns))?;
        self.write_proto(
            topics::PROBE_POSE,
            stamp,
            &fox::probe_pose_in_frame(stamp.log_time_ns, pose),
        )
    }

    /// The `/dataset/sample` record that closes a dataset frame (`stamp.frame` must equal
    /// `sample.index`).
    pub fn write_sample(&mut self, stamp: Stamp, sample: &SampleRecord) -> Result<(), LogError> {
        if stamp.frame != sample.index {
            return Err(LogError::Encode {
                schema: "usview.DatasetSample".into(),
                msg: format!("sample index {} written in frame {}", sample.index, stamp.frame),
            });
        }
        self.write_json(topics::DATASET_SAMPLE, stamp, sample)
    }

    /// Close the current chunk and flush it to disk: everything written so far survives a crash.
    /// Call it between frames (a flush inside a frame splits the frame across chunks).
    pub fn flush(&mut self) -> Result<(), LogError> {
        if self.since_flush == 0 {
            return Ok(());
        }
        let r = self.writer()?.flush();
        r.map_err(|e| self.mcap_err(e))?;
        self.since_flush = 0;
        Ok(())
    }

    /// Write the summary and close the file. Later writes fail with [`LogError::Finished`].
    pub fn finish(&mut self) -> Result<WriteSummary, LogError> {
        self.since_flush = 0;
        let Some(mut w) = self.inner.take() else {
            return Ok(self.summary());
        };
        // errors name the temporary file, which keeps every whole frame written so far
        let partial = self.tmp.display().to_string();
        let kept = |msg: String| format!("{msg}; the frames written so far are in {partial}");
        let mcap_summary = w.finish().map_err(|err| LogError::Io {
            path: self.path.display().to_string(),
            err: std::io::Error::other(kept(format!("finishing the MCAP: {err}"))),
        })?;
        self.chunks = mcap_summary.chunk_indexes.len() as u64;
        let buf = w.into_inner();
        let io = |err: std::io::Error| LogError::Io {
            path: self.path.display().to_string(),
            err: std::io::Error::new(err.kind(), kept(err.to_string())),
        };
        buf.into_inner()
            .map_err(|e| io(e.into_error()))?
            .sync_all()
            .map_err(io)?;
        std::fs::rename(&self.tmp, &self.path).map_err(io)?;
        crate::util::unregister_partial(&self.tmp);
        Ok(self.summary())
    }

    fn summary(&self) -> WriteSummary {
        WriteSummary {
            messages: self.messages,
            frames: self.frames,
            chunks: self.chunks,
        }
    }
}

/// The temporary name of an MCAP being written to `path`: `<stem>.partial-<pid>-<n>.mcap` beside
/// it, unique per process and writer, so two runs writing the same path never share a file, and a
/// run cut short leaves a readable file under a name that says so.
fn partial_path(path: &Path) -> PathBuf {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "usview".into());
    path.with_file_name(format!("{stem}.partial-{}-{n}.mcap", std::process::id()))
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}
