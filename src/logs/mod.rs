//! MCAP logs: the writer and reader of every usview file, topic names and schemas in one place,
//! the dataset view of a file (frames of image + labels + pose) and the YOLO-seg interchange.
//!
//! Frame grouping: every message of one sample (image, labels, transforms, pose, records) is
//! written with the same MCAP `sequence` (the frame index) and the same `log_time`; the
//! `/dataset/sample` record comes last. The writer never closes a chunk inside a frame, so a
//! file cut short still yields whole frames only.
mod error;
mod fox;
mod metadata;
pub mod polygon;
mod reader;
mod records;
mod source;
pub mod topics;
mod writer;
pub mod yolo;

pub use error::LogError;
pub use fox::*;
pub use metadata::{apex_pixel, UsviewMetadata, FORMAT};
pub use reader::{read_frames, DatasetFrame, DatasetReader, McapScan, RawMessage, ScanItem, Truncation};
pub use records::{opt_u64_string, u64_string, SampleRecord, SampleSource, ViewKind};
pub use source::DatasetSource;
pub use writer::{LogWriter, Stamp, WriteSummary, WriterOptions};

#[cfg(test)]
mod tests;
