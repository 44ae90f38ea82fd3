//! Errors of the log writer and readers: one line each, naming the file and the value at fault.

/// An error reading or writing a usview log.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: {err}")]
    Io { path: String, err: std::io::Error },
    #[error("{path}: MCAP error: {}", mcap_message(.err))]
    Mcap { path: String, err: mcap::McapError },
    #[error("{path}: not an MCAP file ({cause})")]
    NotMcap { path: String, cause: String },
    #[error("{path}: no `usview` metadata record (not written by usview?)")]
    MissingMetadata { path: String },
    #[error("{path}: bad `usview` metadata: {key}: {msg}")]
    BadMetadata { path: String, key: String, msg: String },
    #[error("{path}: bad `usview` metadata: {key}: not JSON")]
    MetadataJson {
        path: String,
        key: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: bad `usview` metadata: geometry")]
    BadGeometry {
        path: String,
        #[source]
        source: crate::sim::GeometryError,
    },
    #[error("{path}: frame {frame}, topic {topic}: {msg}")]
    BadMessage {
        path: String,
        frame: u32,
        topic: String,
        msg: String,
    },
    /// A message that does not decode as what its topic carries (`what`), with the decoder's error.
    #[error("{path}: frame {frame}, topic {topic}: {what}")]
    Decode {
        path: String,
        frame: u32,
        topic: String,
        what: &'static str,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("topic {0} is not in logs::topics::TOPICS")]
    UnknownTopic(String),
    #[error("topic {topic} carries {expected}, not {got}")]
    WrongSchema {
        topic: String,
        expected: String,
        got: String,
    },
    #[error("encoding a {schema} message: {msg}")]
    Encode { schema: String, msg: String },
    /// The encoder failed (its error is the source).
    #[error("encoding a {schema} message")]
    Encoder {
        schema: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("{path}: the log was already finished")]
    Finished { path: String },
    #[error("{0}")]
    Yolo(String),
    /// A YOLO dataset file (`path`, sometimes with what was wrong) that cannot be read or written.
    #[error("{path}")]
    YoloFile {
        path: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// An MCAP error with its cause: the crate's I/O variants hide the operating system's message
/// ("No space left on device", "File too large") in their source.
fn mcap_message(err: &mcap::McapError) -> String {
    let mut msg = err.to_string();
    let mut source = std::error::Error::source(err);
    while let Some(s) = source {
        msg.push_str(": ");
        msg.push_str(&s.to_string());
        source = s.source();
    }
    msg
}
