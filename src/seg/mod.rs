//! SRG-YOLO segmentation: YOLO11-seg blocks, the model graph and its config, output decoding,
//! the training loss (assigner, targets), post-processing (NMS, masks, class maps) and metrics.
//! (The SRG module plugs into [`YoloSeg::with_neck_modules`] between neck and head.)
mod act;
mod assigner;
mod attention;
mod augment;
pub mod auto;
mod blocks;
mod config;
mod conv;
mod cuda;
mod data;
mod decode;
mod dnnl;
mod ema;
mod eval;
mod failures;
mod gemm;
mod head;
mod host_post;
mod infer;
mod loss;
mod metrics;
mod mixed;
mod model;
mod neck;
mod nhwc;
mod onednn;
mod optim;
mod postprocess;
mod srg;
mod targets;
mod train;
mod weights;
mod winograd;

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.

// The model: its config, the graph and the blocks it is built from, the SRG module, output decoding.
pub use attention::{Attention, C2Psa};
pub use blocks::C3k2;
pub use config::{Multiples, Scale, SegConfigError, SegModelConfig};
pub use conv::{to_channels_last, InferLayout};
pub use decode::{decode_predictions, dfl_expectation};
pub use head::{Detect, DetectOutput, Dfl, SegOutput, Segment, NUM_MASKS, STRIDES};
pub use model::{count_parameters, NeckLevel, NeckOp, YoloSeg};
pub use srg::{GlobalEncoding, LocalRelation, OffsetBias, Srg, SrgConfig, SrgConfigError};

// Inference: the segmenter, post-processing (NMS, masks, class maps) and the weights files.
pub use cuda::load as load_cuda_backend;
pub use infer::{
    describe_layout, parse_device, DeviceError, InferError, Precision, SegInstance, Segmentation, Segmenter, StageTimes,
};
pub use postprocess::{class_map, Letterbox, MaskMode, NmsConfig, PostprocessError};
pub use weights::{load_model_config, read_header, save_atomic, LoadedModel, TensorInfo, WeightsError, WeightsPath};

// Training: data, augmentation, targets, assigner, loss, optimizer, bf16 working copy, the loop.
pub use assigner::{Assignment, TaskAlignedAssigner};
pub use augment::{train_sample, AugmentConfig, AugmentError};
pub use data::{
    collate, model_input, sample_rng, DataOptions, Instance, InstanceImage, SegBatch, SegDataError, SegDataset,
    TrainSample,
};
pub use loss::{LossParts, SegLoss, SegLossConfig, SegLossError};
pub use mixed::{TrainPrecision, WorkingCopy};
pub use optim::{OptimStateError, OptimizerChoice, ParamGroup, SegOptimizer};
pub use targets::{overlap_label_map, GtInstance, SegTargets};
pub use train::{
    train, DataConfig, ResolvedOptimizer, SegTrainConfig, TrainHyper, TrainOptions, TrainSummary, ValConfig, ValRecord,
};

// Evaluation: metrics, the paper's failure modes, the validation run.
pub use eval::{evaluate, prepare, EvalRunError, ValItem};
pub use failures::{FailureCounts, FAILURE_IOU};
pub use metrics::{
    ap_per_class, match_predictions, ClassAp, ClassMetrics, EvalConfig, EvalError, Evaluator, GroundTruth,
    HeadlineMetrics, Predictions, SegMetrics, NUM_IOU,
};
