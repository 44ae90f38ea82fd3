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

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.
pub use error::LogError;
pub use fox::{
    class_color, class_rgb8, label_rgb_image, log_line, mask_outlines, mono8_image, probe_image_transform,
    probe_pose_in_frame, timestamp, world_probe_transform, MM_PER_M,
};
pub use metadata::UsviewMetadata;
pub use reader::{read_frames, DatasetFrame, DatasetReader, McapScan, RawMessage, ScanItem, Truncation};
pub use records::{opt_u64_string, u64_string, SampleRecord, SampleSource, ViewKind};
pub use source::DatasetSource;
pub use writer::{LogWriter, Stamp, WriteSummary, WriterOptions};

#[cfg(test)]
mod tests;
