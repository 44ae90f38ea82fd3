//! SRG-YOLO segmentation: YOLO11-seg blocks, the model graph and its config, output decoding,
//! the training loss (assigner, targets), post-processing (NMS, masks, class maps) and metrics.
//! (The SRG module plugs into [`YoloSeg::with_neck_modules`] between neck and head.)
mod assigner;
mod attention;
mod augment;
mod blocks;
mod config;
mod conv;
mod data;
mod decode;
mod ema;
mod eval;
mod failures;
mod head;
mod infer;
mod loss;
mod metrics;
mod mixed;
mod model;
mod neck;
mod optim;
mod postprocess;
mod srg;
mod targets;
mod train;
mod weights;

pub use assigner::{bbox_ciou, candidates_in_gts, Assignment, TaskAlignedAssigner};
pub use attention::{Attention, C2Psa, PsaBlock};
pub use augment::{box_candidate, gain_contrast, mosaic, random_affine, train_sample, warp, Affine, AugmentConfig};
pub use blocks::{Bottleneck, C3k, C3k2, Sppf};
pub use config::{Multiples, Scale, SegConfigError, SegModelConfig, DEFAULT_IMGSZ};
pub use conv::{
    to_channels_last, torch_conv2d_1x1, torch_conv_bias_init, yolo_batch_norm_config, Conv, DwConv, FoldBn,
    InferLayout, TORCH_CONV_WEIGHT_INIT,
};
pub use data::{
    collate, epoch_order, model_input, sample_rng, DataOptions, Instance, InstanceImage, SegBatch, SegDataError,
    SegDataset, TrainSample, MASK_RATIO, PAD_VALUE,
};
pub use decode::{anchor_points, decode_predictions, dfl_expectation, dist_to_xyxy, xyxy_to_xywh};
pub use ema::{ema_decay, ModelEma};
pub use eval::{evaluate, prepare, EvalRunError, ValItem};
pub use failures::{FailureCounts, FAILURE_IOU};
pub use head::{
    class_bias_init, Detect, DetectOutput, Dfl, Proto, SegOutput, Segment, BOX_BIAS_INIT, NUM_MASKS, REG_MAX, STRIDES,
};
pub use infer::{
    cpu_has_native_bf16, describe_layout, parse_device, DeviceError, InferError, Precision, SegInstance, Segmentation,
    Segmenter, StageTimes,
};
pub use loss::{crop_mask, dfl_loss, single_mask_loss, LossParts, SegLoss, SegLossConfig, SegLossError};
pub use metrics::{
    ap_per_class, box_iou, compute_ap, interp, iou_thresholds, linspace01, mask_iou, match_predictions, smooth,
    ClassAp, ClassMetrics, EvalConfig, EvalError, Evaluator, GroundTruth, Predictions, SegMetrics, TaskSummary,
    NUM_IOU,
};
pub use mixed::{TrainPrecision, WorkingCopy};
pub use model::{convert_var_store, count_parameters, NeckLevel, NeckModule, NeckOp, YoloSeg};
pub use optim::{auto_optimizer, OptimizerChoice, ParamGroup, SegOptimizer};
pub use postprocess::{
    class_map, class_map_host, class_unions, decode_masks, detection_class_ids, nms, nms_indices, postprocess,
    ImageDetections, Letterbox, MaskMode, NmsConfig, PostprocessError, LETTERBOX_FILL,
};
pub use srg::{
    lattice_hw, node_polar, pair_loop_simd_path, pair_offsets, relation_scores, scorer_width, srg_cost,
    srg_neck_modules, srg_params, table_index, CostPart, GlobalEncoding, LocalRelation, OffsetBias, OffsetBiasModule,
    RelationScorer, Srg, SrgConfig, SrgConfigError, SrgCost, FUSE_INIT_GAIN, INFER_CHUNK_ELEMS, LEAKY_SLOPE,
    MAX_BIAS_BINS, PAIR_CHUNK_ELEMS,
};
pub use targets::{masks_from_overlap, overlap_label_map, GtInstance, SegTargets};
pub use train::{
    lr_factor, mosaic_on, schedule_at, train, DataConfig, EpochRecord, ResolvedOptimizer, SegTrainConfig, TrainHyper,
    TrainOptions, TrainSummary, ValConfig, ValRecord,
};
pub use weights::{
    check_tensors, load_into, load_model_config, read_header, save_atomic, LoadedModel, TensorInfo, WeightsError,
    WeightsPath,
};
