//! Inference on single B-mode frames: letterbox → model → NMS → masks → per-class map, in the
//! source image's frame, for the closed loop (`FeatureExtractor::from_class_map`) and tools.
use super::config::SegModelConfig;
use super::conv::{host_f32, InferLayout};
use super::host_post::{applies, postprocess_host};
use super::model::YoloSeg;
use super::postprocess::{
    class_map_host, detection_class_ids, postprocess, Letterbox, MaskMode, NmsConfig, PostprocessError,
};
use super::weights::{LoadedModel, WeightsError, WeightsPath};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// A `--device` value that names no usable device.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    #[error("--device {0}: expected cpu, cuda or cuda:N")]
    Syntax(String),
    #[error("--device {0}: {1}")]
    NoCudaBackend(String, String),
    #[error("--device {0}: no CUDA device is available (libtorch sees none)")]
    NoCuda(String),
    #[error("--device {device}: only {count} CUDA devices")]
    NoSuchCuda { device: String, count: i64 },
}

/// `--device cpu|cuda|cuda:N` → a libtorch device (CUDA only where one is present; the first
/// CUDA request loads libtorch's CUDA backend, [`super::load_cuda_backend`]).
pub fn parse_device(s: &str) -> Result<Device, DeviceError> {
    match s {
        "cpu" => Ok(Device::Cpu),
        _ => {
            let syntax = || DeviceError::Syntax(s.into());
            let index = match s.strip_prefix("cuda") {
                Some("") => 0,
                Some(rest) => rest
                    .strip_prefix(':')
                    .and_then(|n| n.parse::<usize>().ok())
                    .ok_or_else(syntax)?,
                None => return Err(syntax()),
            };
            super::cuda::load().map_err(|why| DeviceError::NoCudaBackend(s.into(), why))?;
            if !tch::Cuda::is_available() {
                return Err(DeviceError::NoCuda(s.into()));
            }
            if index >= tch::Cuda::device_count() as usize {
                return Err(DeviceError::NoSuchCuda {
                    device: s.into(),
                    count: tch::Cuda::device_count(),
                });
            }
            Ok(Device::Cuda(index))
        }
    }
}

/// Numeric precision of inference (`--precision`).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// The fastest of this machine's fast paths (bf16 where native, fp32 through oneDNN, fp32
    /// on our kernels), timed once per CPU, binary and model shape and cached
    /// (`src/seg/auto.rs`); bf16 on CUDA.
    #[default]
    Auto,
    /// The model exactly as trained: fp32, batch norms unfolded, NCHW.
    Exact,
    /// fp32 with batch norms folded into the convolutions, channels-last (oneDNN's faster
    /// convolutions on x86; docs/benchmarks.md).
    Fp32,
    /// bf16 weights and activations, batch norms folded, channels-last; outputs decoded in fp32.
    Bf16,
}

impl Precision {
    /// The layout `weights` run in on `device` at this precision (`None`: exactly as trained):
    /// [`layout`](Self::layout)'s, except that `auto` picks among the paths that apply here by
    /// timing them ([`super::auto::choose`]).
    pub fn resolve(self, weights: &Path, device: Device) -> Result<Option<InferLayout>, WeightsError> {
        match self {
            Precision::Auto => Ok(Some(super::auto::choose(weights, device)?.path.layout)),
            p => Ok(p.layout(device)),
        }
    }

    /// The layout to prepare a model in on `device` (`None`: leave it exactly as trained), by the
    /// CPU-flag rule: for `auto`, bf16 where it is native (or on CUDA), else fp32 as
    /// [`InferLayout::channels_last`] gives it. What `auto` runs where one path applies, or with
    /// `USVIEW_AUTO=flags`; [`resolve`](Self::resolve) is what loading a model uses.
    pub fn layout(self, device: Device) -> Option<InferLayout> {
        // only the chosen dtype's layout is built: each checks its dtype's prepacked path once
        let kind = match self {
            Precision::Exact => return None,
            Precision::Fp32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
            Precision::Auto if device != Device::Cpu || cpu_has_native_bf16() => Kind::BFloat16,
            Precision::Auto => Kind::Float,
        };
        Some(InferLayout::channels_last(kind, device))
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::Auto => "auto",
            Precision::Exact => "exact",
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// Whether this CPU computes bf16 dot products natively (AVX-512 BF16; AMX-capable CPUs have it
/// too) and `ONEDNN_MAX_CPU_ISA` does not hold oneDNN below those kernels. Without them libtorch
/// emulates bf16 and is slower than fp32 (5-9x on a Zen 3; 130 against 19 ms a frame on a Zen 5
/// held to AVX2).
pub(super) fn cpu_has_native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
            && !super::onednn::caps_below_bf16(std::env::var("ONEDNN_MAX_CPU_ISA").ok().as_deref())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A short description of a prepared layout, for logs and reports.
pub fn describe_layout(layout: Option<InferLayout>) -> String {
    match layout {
        None => "fp32 exact (batch norm unfolded, NCHW)".into(),
        Some(l) => format!(
            "{}, batch norm folded, {}{}{}{}{}",
            if l.kind == Kind::BFloat16 { "bf16" } else { "fp32" },
            if l.channels_last { "channels-last" } else { "NCHW" },
            match (l.prepacked, super::onednn::primitives(l.kind)) {
                (true, true) => ", oneDNN prepacked conv+SiLU (kept primitives)",
                (true, false) => ", oneDNN prepacked conv+SiLU",
                (false, _) => "",
            },
            if l.winograd {
                format!(
                    ", Winograd F(4x4,3x3) for 3x3 stride-1 convs{} ({} transforms)",
                    if super::winograd::stride2_enabled() {
                        format!(
                            " and polyphase F(4x4,2x2) for stride-2 ones with outputs of {} px or more",
                            super::winograd::STRIDE2_MIN_OUTPUT
                        )
                    } else {
                        String::new()
                    },
                    crate::util::simd::level().name()
                )
            } else {
                String::new()
            },
            if l.nhwc {
                ", our NHWC kernels for the other dense 1x1 and 3x3 convs and the mask prototypes' upsampling"
            } else {
                ""
            },
            if l.nhwc && l.kind == Kind::Float && super::srg::host_enabled() {
                ", the SRG graph branch on our kernel"
            } else {
                ""
            }
        ),
    }
}

/// Errors of a prediction (bad frames from the caller).
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("frame has {got} bytes, expected {width}x{height} mono8")]
    FrameSize { got: usize, width: usize, height: usize },
    #[error(transparent)]
    Postprocess(#[from] PostprocessError),
}

/// One detected instance, in source-image pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct SegInstance {
    pub class_id: usize,
    pub score: f32,
    /// `[x1, y1, x2, y2]` in source pixels, clipped to the image.
    pub box_xyxy_px: [f32; 4],
    /// Row-major `height x width` mask (1 inside).
    pub mask: Vec<u8>,
}

/// The segmentation of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    pub width: usize,
    pub height: usize,
    /// Instances by score, highest first.
    pub instances: Vec<SegInstance>,
    /// Row-major class map: 0 background, `1 + class id` (highest score wins where masks overlap).
    pub class_map: Vec<u8>,
}

/// Wall time of the stages of [`Segmenter::predict_timed`], in milliseconds (summed over calls).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    /// Letterbox and channel replication.
    pub letterbox_ms: f64,
    /// The network ([`YoloSeg::infer`]).
    pub forward_ms: f64,
    /// Box decoding, NMS and instance masks at input resolution.
    pub nms_masks_ms: f64,
    /// Masks and boxes back to the source frame, class map, host copies.
    pub to_source_ms: f64,
}

impl StageTimes {
    /// Every stage divided by `n` (sums over `n` calls to means).
    pub fn per_call(&self, n: usize) -> Self {
        let k = 1.0 / n.max(1) as f64;
        Self {
            letterbox_ms: self.letterbox_ms * k,
            forward_ms: self.forward_ms * k,
            nms_masks_ms: self.nms_masks_ms * k,
            to_source_ms: self.to_source_ms * k,
        }
    }
}

/// A loaded segmentation model with its post-processing settings.
pub struct Segmenter {
    loaded: LoadedModel,
    device: Device,
    /// What `--precision auto` picked, and why, where the model was loaded at `auto`.
    auto: Option<super::auto::AutoChoice>,
    /// NMS settings (Ultralytics' predict defaults: conf 0.25, IoU 0.7).
    pub nms: NmsConfig,
    /// Mask decoding (Ultralytics 8.3.0 predict: crop at prototype resolution, then upsample).
    pub mask_mode: MaskMode,
}

impl std::fmt::Debug for Segmenter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Segmenter")
            .field("model", &self.loaded)
            .field("device", &self.device)
            .finish()
    }
}

impl Segmenter {
    /// Loads weights (a file with its config beside it, or a run folder) onto `device`, exactly as
    /// trained ([`Precision::Exact`]).
    pub fn load(weights: &Path, device: Device) -> Result<Self, WeightsError> {
        Self::load_with(weights, device, Precision::Exact)
    }

    /// Loads weights and prepares the model for fast inference at `precision`.
    /// At `auto`, the path timed fastest on this machine ([`Segmenter::auto_choice`]).
    pub fn load_with(weights: &Path, device: Device, precision: Precision) -> Result<Self, WeightsError> {
        if precision != Precision::Auto {
            return Self::load_in_layout(weights, device, precision.layout(device));
        }
        let choice = super::auto::choose(weights, device)?;
        let mut seg = Self::load_in_layout(weights, device, Some(choice.path.layout))?;
        seg.auto = Some(choice);
        Ok(seg)
    }

    /// A model loaded at `auto` whose paths were timed at another thread count than libtorch's
    /// now: the choice for this count (cached, else timed now), and the model prepared again where
    /// another path wins at it, with the same post-processing settings. Returns the path it ran
    /// in before where that changed. Nothing happens to a model loaded otherwise, one with a single
    /// path, or one timed at this count.
    pub fn follow_thread_count(&mut self) -> Result<Option<&'static str>, WeightsError> {
        self.follow_thread_count_with(super::auto::choose)
    }

    /// [`Self::follow_thread_count`] with the chooser given (tests: another cache file).
    pub(crate) fn follow_thread_count_with(
        &mut self,
        choose: impl FnOnce(&Path, Device) -> Result<super::auto::AutoChoice, WeightsError>,
    ) -> Result<Option<&'static str>, WeightsError> {
        let Some(old) = &self.auto else { return Ok(None) };
        let timed = matches!(old.source, super::auto::Source::Measured | super::auto::Source::Cached);
        if !timed || old.threads == crate::util::threads() {
            return Ok(None);
        }
        let before = old.path;
        let choice = choose(&self.loaded.paths.weights, self.device)?;
        if choice.path == before {
            self.auto = Some(choice);
            return Ok(None);
        }
        let mut seg = Self::load_in_layout(&self.loaded.paths.weights, self.device, Some(choice.path.layout))?;
        seg.auto = Some(choice);
        seg.nms = self.nms;
        seg.mask_mode = self.mask_mode;
        *self = seg;
        Ok(Some(before.name))
    }

    /// The model with `choice` as its `auto` choice (tests: a choice made at another count).
    #[cfg(test)]
    pub(crate) fn with_auto_choice(mut self, choice: super::auto::AutoChoice) -> Self {
        self.auto = Some(choice);
        self
    }

    /// Loads weights and prepares the model in `layout` (`None`: exactly as trained); what
    /// [`Segmenter::load_with`] does with the layout a precision picks, open for benchmarks that
    /// compare layouts (the prepacked convolutions against ATen's, say).
    pub fn load_in_layout(weights: &Path, device: Device, layout: Option<InferLayout>) -> Result<Self, WeightsError> {
        let mut loaded = LoadedModel::load(weights, device)?;
        if let Some(layout) = layout {
            loaded.model.prepare_inference(&loaded.vs, layout);
        }
        Ok(Self {
            loaded,
            device,
            auto: None,
            nms: NmsConfig::predict(),
            mask_mode: MaskMode::default(),
        })
    }

    pub fn config(&self) -> &SegModelConfig {
        &self.loaded.config
    }

    pub fn paths(&self) -> &WeightsPath {
        &self.loaded.paths
    }

    pub fn model(&self) -> &YoloSeg {
        &self.loaded.model
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// What `--precision auto` picked for this model and on what evidence (`None`: loaded at
    /// another precision or in a given layout).
    pub fn auto_choice(&self) -> Option<&super::auto::AutoChoice> {
        self.auto.as_ref()
    }

    /// What the model runs in (dtype, batch-norm folding, memory format).
    pub fn layout_description(&self) -> String {
        describe_layout(self.loaded.model.inference_layout())
    }

    /// Segments one mono8 frame (`width x height`, row-major).
    pub fn predict(&self, frame: &[u8], width: usize, height: usize) -> Result<Segmentation, InferError> {
        self.predict_timed(frame, width, height, None)
    }

    /// [`predict`](Self::predict), adding the wall time of each stage to `times` when given.
    pub fn predict_timed(
        &self,
        frame: &[u8],
        width: usize,
        height: usize,
        mut times: Option<&mut StageTimes>,
    ) -> Result<Segmentation, InferError> {
        let mut clock = std::time::Instant::now();
        let mut lap = |slot: fn(&mut StageTimes) -> &mut f64| {
            if let Some(t) = times.as_deref_mut() {
                let now = std::time::Instant::now();
                *slot(t) += (now - clock).as_secs_f64() * 1e3;
                clock = now;
            }
        };
        if frame.len() != width * height || width == 0 || height == 0 {
            return Err(InferError::FrameSize {
                got: frame.len(),
                width,
                height,
            });
        }
        let s = self.loaded.config.imgsz as i64;
        let lb = Letterbox::new((height as i64, width as i64), (s, s), true)?;
        let c = self.loaded.config.in_channels;
        let input = match self.loaded.model.inference_layout() {
            // a frame at the input size: the model's input in its own layout, built in one pass
            Some(layout) if lb.is_identity() && layout.channels_last => input_channels_last(frame, height, width, c),
            _ => {
                let img = Tensor::from_slice(frame).view([1, 1, height as i64, width as i64]);
                let x = lb.apply(&img)?; // [1, 1, s, s] in [0, 1]
                if c == 1 {
                    x
                } else {
                    x.repeat([1, c as i64, 1, 1])
                }
            }
        }
        .to_device(self.device);
        lap(|t| &mut t.letterbox_ms);
        let out = self.loaded.model.infer(&input);
        lap(|t| &mut t.forward_ms);
        let mode = if self.mask_mode == MaskMode::Proto {
            MaskMode::CropThenUpsample
        } else {
            self.mask_mode
        };
        let hw = width * height;
        let (class_ids, scores, boxes, mask_bytes) = if mode == MaskMode::CropThenUpsample && applies(&out, &self.nms) {
            // the same maths in plain loops on the host (super::host_post): a tenth of the frame at 160 px
            let det = postprocess_host(&out, &self.nms)?;
            lap(|t| &mut t.nms_masks_ms);
            let n = det.detections.len();
            let class_ids: Vec<i64> = det.detections.iter().map(|d| d.class_id as i64).collect();
            let scores: Vec<f32> = det.detections.iter().map(|d| d.score).collect();
            let boxes: Vec<f32> = det
                .detections
                .iter()
                .flat_map(|d| lb.box_to_source(d.box_xyxy))
                .collect();
            let masks = if lb.is_identity() {
                det.masks
            } else {
                let (ih, iw) = det.input_hw;
                let t = Tensor::from_slice(&det.masks)
                    .view([n as i64, ih as i64, iw as i64])
                    .to_kind(Kind::Bool);
                Vec::try_from(lb.masks_to_source(&t)?.to_kind(Kind::Uint8).contiguous().view([-1]))
                    .expect("uint8 masks")
            };
            (class_ids, scores, boxes, masks)
        } else {
            let det = postprocess(&out, &self.nms, mode)?
                .into_iter()
                .next()
                .expect("one image in, one out");
            lap(|t| &mut t.nms_masks_ms);
            let masks = lb.masks_to_source(&det.masks)?.to_device(Device::Cpu); // [N, h, w] Bool
            let dets = det.detections.to_device(Device::Cpu);
            let class_ids = detection_class_ids(&dets, 255)?;
            let scores = host_f32(&dets.select(1, 4));
            let boxes = host_f32(&lb.boxes_to_source(&dets)); // [N, 4]
            let mask_bytes: Vec<u8> =
                Vec::try_from(masks.to_kind(Kind::Uint8).contiguous().view([-1])).expect("uint8 masks");
            (class_ids, scores, boxes, mask_bytes)
        };
        let n = class_ids.len();
        let class_map = class_map_host(&scores, &class_ids, &mask_bytes, hw);
        let instances = (0..n)
            .map(|i| SegInstance {
                class_id: class_ids[i] as usize,
                score: scores[i],
                box_xyxy_px: [boxes[4 * i], boxes[4 * i + 1], boxes[4 * i + 2], boxes[4 * i + 3]],
                mask: mask_bytes[i * hw..(i + 1) * hw].to_vec(),
            })
            .collect();
        lap(|t| &mut t.to_source_ms);
        Ok(Segmentation {
            width,
            height,
            instances,
            class_map,
        })
    }
}

/// `(1, c, h, w)` fp32 in channels-last memory order: `frame / 255` in each of the `c` channels,
/// what [`Letterbox::apply`] (when it is the identity), the grey-to-`c` repeat and the model's
/// layout conversion give, in one allocation instead of five tensors.
fn input_channels_last(frame: &[u8], h: usize, w: usize, c: usize) -> Tensor {
    let mut x = Vec::with_capacity(frame.len() * c);
    for &v in frame {
        let v = f32::from(v) / 255.0;
        x.extend(std::iter::repeat_n(v, c));
    }
    Tensor::from_slice(&x)
        .view([1, h as i64, w as i64, c as i64])
        .permute([0, 3, 1, 2])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_last_input_equals_the_letterbox_path() {
        let (h, w) = (8usize, 6usize);
        let frame: Vec<u8> = (0..h * w).map(|i| (i * 37 % 256) as u8).collect();
        let lb = Letterbox::new((h as i64, w as i64), (h as i64, w as i64), true).unwrap();
        assert!(lb.is_identity());
        let img = Tensor::from_slice(&frame).view([1, 1, h as i64, w as i64]);
        let want = super::super::to_channels_last(&lb.apply(&img).unwrap().repeat([1, 3, 1, 1]));
        let got = input_channels_last(&frame, h, w, 3);
        assert_eq!(got.size(), want.size());
        assert_eq!(got.stride(), want.stride(), "channels-last strides");
        assert!(got.equal(&want), "bit-identical values");
        assert!(!Letterbox::new((h as i64, w as i64), (8, 8), true)
            .unwrap()
            .is_identity());
    }

    #[test]
    fn device_parsing() {
        assert_eq!(parse_device("cpu"), Ok(Device::Cpu));
        assert!(parse_device("gpu").is_err());
        assert!(parse_device("cuda:x").is_err());
        if !tch::Cuda::is_available() {
            assert!(parse_device("cuda").unwrap_err().to_string().contains("no CUDA"));
        }
    }
}
