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
    #[error("{path}: frame {frame}, topic {topic}: {msg}")]
    BadMessage {
        path: String,
        frame: u32,
        topic: String,
        msg: String,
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
    #[error("{path}: the log was already finished")]
    Finished { path: String },
    #[error("{0}")]
    Yolo(String),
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
