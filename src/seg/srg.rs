//! The spatial-relation graph (SRG) module of the paper's Sec. II-A (docs/spec.md Sec. 8): one per neck
//! level between the neck and the Segment head. Pooled nodes with polar coordinates, a global
//! encoder, a factorised local relation scorer with an offset bias, shared-attention heads, fusion.
//!
//! For one level with `C` channels, `N = H' W'` nodes and `d = C / 2`:
//!
//! ```text
//! X_down = AdaptiveAvgPool(X_input, (H', W'))              (B, C, H', W') -> G (B, N, C)
//! X~     = ReLU([G || P_g] W_g)        (global on;  P_g = (r, theta) of each node centre)
//!        = ReLU(G W_g)                 (global off)
//! s_pq   = w_b^T LeakyReLU_0.2(W_a xi_pq),  xi_pq = [x~_p || x~_q || dtheta_pq || dr_pq]
//!        = w_b^T LeakyReLU_0.2(A x~_p + B x~_q + a_theta dtheta_pq + a_r dr_pq)   (computed so)
//! A      = softmax_q(s_pq + b_pq)      (local full)     A = I   (local identity)
//! M      = sum_h ReLU(A X~ W_h),  Y = M W_o    (A X~ formed once)   (B, N, C) -> Y_down
//! X_out  = Up_bilinear(Conv1x1([X_down || Y_down])) + Conv1x1(X_input)           (B, C, H, W)
//! ```
//!
//! Variable paths under the module (`srg.{level}` in `YoloSeg::new`), PyTorch layouts:
//! `w_g.weight (C, C+2 | C)` (columns `[G, r, theta]`), `w_a.weight (d, 2C+2)` (columns
//! `[x_p, x_q, dtheta, dr]`, the paper's `W_a`), `w_b.weight (1, d)`, `w_v.weight (H C, C)` (rows
//! `h C..(h+1) C` are `W_h^T`), `w_o.weight (C, C)`, `bias.*` ([`OffsetBiasModule`]),
//! `fuse.{weight (C, 2C, 1, 1), bias}` (input channels `[X_down, Y_down]`), `res.{weight, bias}`.
//! The paper's matrices carry no bias; the two 1x1 convolutions do (PyTorch `nn.Conv2d`).
//!
//! Initialisation (the equations are untouched): the linear maps get PyTorch's `nn.Linear`
//! default U(+-1/sqrt(fan_in)); the offset bias starts at zero; the residual conv starts as the
//! identity (weight I, bias 0) and the fusion conv at [`FUSE_INIT_GAIN`] times the PyTorch default
//! (bias 0). So an untrained SRG passes the neck features through, plus a small graph term whose
//! gradient still reaches every parameter from the first step, and a model initialised from plain
//! YOLO weights starts close to the plain model.
mod bias;
mod config;
#[cfg(test)]
mod cost;
mod geometry;
mod host;
mod pairs;

pub use config::{GlobalEncoding, LocalRelation, OffsetBias, SrgConfig, SrgConfigError};

use bias::OffsetBiasModule;
#[cfg(test)]
use cost::{srg_cost, srg_params};
use geometry::{lattice_hw, node_polar, pair_offsets, table_index};
use host::{HostStage, ScorerInputs, StageInputs};

use super::conv::TORCH_CONV_WEIGHT_INIT;
use super::conv::{host_f32, Conv1x1, InferLayout};
use super::neck::{NeckLevel, NeckModule, NeckOp};
use pairs::PairWeights;
use std::sync::Mutex;
use tch::nn::{self, Init, ModuleT};
use tch::{Device, Kind, Tensor};

/// Negative slope `alpha` of the scorer's LeakyReLU (paper: 0.2).
pub(super) const LEAKY_SLOPE: f64 = 0.2;

/// Scale of the fusion conv's initial weights relative to PyTorch's default (see the module doc).
pub(super) const FUSE_INIT_GAIN: f64 = 0.1;

/// Elements of one `(B, P, N, d)` chunk of the pairwise scorer tensor: rows `p` are processed in
/// chunks of at most this size (64 MiB in fp32), which bounds the transient memory of inference.
pub(super) const PAIR_CHUNK_ELEMS: i64 = 1 << 24;

/// Hidden width of the relation scorer for `channels` input channels: `d = max(C / 2, 1)`.
pub(super) fn scorer_width(channels: i64) -> i64 {
    (channels / 2).max(1)
}

/// Node geometry of one lattice in one dtype on one device (cached per module).
#[derive(Debug)]
struct NodeGeometry {
    /// `(N, 2)`: `[r, theta]` of each node centre.
    polar: Tensor,
    /// `(N, N, 2)`: `[dtheta_pq, dr_pq]`.
    offsets: Tensor,
    /// `(N, N)` Int64 flat bin index into the bias table, when the bias is a table.
    table_index: Option<Tensor>,
    /// `(1,)`: the LeakyReLU slope as a PReLU weight.
    slope: Tensor,
    /// The (feature size, dtype, device) it was built for.
    key: GeometryKey,
}

impl NodeGeometry {
    fn shallow_clone(&self) -> Self {
        Self {
            polar: self.polar.shallow_clone(),
            offsets: self.offsets.shallow_clone(),
            table_index: self.table_index.as_ref().map(Tensor::shallow_clone),
            slope: self.slope.shallow_clone(),
            key: self.key,
        }
    }
}

/// What the cached geometry depends on: feature size, dtype, device.
type GeometryKey = ((i64, i64), Kind, Device);

/// Geometries kept per module (train and validation sizes, fp32 and bf16, inspection).
const GEOMETRY_CACHE_SIZE: usize = 8;

/// The factorised local relation scorer `s_pq = w_b^T LeakyReLU(W_a xi_pq)`.
#[derive(Debug)]
pub(super) struct RelationScorer {
    /// `(d, 2C + 2)`: the paper's `W_a`, columns `[x_p (C), x_q (C), dtheta, dr]`.
    pub w_a: Tensor,
    /// `(1, d)`: `w_b^T`.
    pub w_b: Tensor,
    pub bias: OffsetBiasModule,
}

impl RelationScorer {
    pub(super) fn new(p: &nn::Path, channels: i64, bias: OffsetBias) -> Self {
        let d = scorer_width(channels);
        Self {
            w_a: (p / "w_a").var("weight", &[d, 2 * channels + 2], TORCH_CONV_WEIGHT_INIT),
            w_b: (p / "w_b").var("weight", &[1, d], TORCH_CONV_WEIGHT_INIT),
            bias: OffsetBiasModule::new(&(p / "bias"), bias),
        }
    }
}

/// Raw affinity scores `s_pq`, factorised: `W_a xi_pq = A x_p + B x_q + a_theta dtheta_pq + a_r dr_pq`
/// with `W_a = [A | B | a_theta | a_r]`. Never builds the `(N, N, 2C + 2)` descriptor; the
/// `(B, P, N, d)` pre-activation is built for chunks of `P` rows with `B P N d <= chunk_elems`
/// (at least one row; the module uses [`PAIR_CHUNK_ELEMS`]). Same result for any chunking.
///
/// # Shapes
/// `xt (B, N, C)`, `w_a (d, 2C + 2)`, `w_b (1, d)`, `offsets (N, N, 2)`, `slope (1,)` →
/// `(B, N, N)`.
pub(super) fn relation_scores(
    xt: &Tensor,
    w_a: &Tensor,
    w_b: &Tensor,
    offsets: &Tensor,
    slope: &Tensor,
    chunk_elems: i64,
) -> Tensor {
    let (b, n, c) = xt.size3().expect("relation_scores expects xt (B, N, C)");
    let d = w_a.size()[0];
    let u = xt.matmul(&w_a.narrow(1, 0, c).tr()); // [B, N, d]: A x_p
    let v = xt.matmul(&w_a.narrow(1, c, c).tr()).unsqueeze(1); // [B, 1, N, d]: B x_q
    let w_pos = w_a.narrow(1, 2 * c, 2).tr(); // [2, d]: [a_theta; a_r]
    let rows = (chunk_elems / (b * n * d).max(1)).clamp(1, n.max(1));
    let mut chunks: Vec<Tensor> = (0..n)
        .step_by(rows as usize)
        .map(|p0| {
            let pc = rows.min(n - p0);
            let pos = offsets.narrow(0, p0, pc).matmul(&w_pos); // [P, N, d]
            let mut pre = u.narrow(1, p0, pc).unsqueeze(2) + pos; // [B, P, N, d]
            pre += &v;
            pre.prelu(slope).matmul(&w_b.tr()).squeeze_dim(-1) // [B, P, N]
        })
        .collect();
    match chunks.len() {
        0 => Tensor::zeros([b, 0, n], (xt.kind(), xt.device())),
        1 => chunks.remove(0),
        _ => Tensor::cat(&chunks, 1), // [B, N, N]
    }
}

/// Rows of the pair stage per chunk at inference: `P N d` elements of about 1 MiB (fp32), so a
/// chunk's pre-activation stays in the core's L2 cache through its add, ReLU and reduction.
pub(super) const INFER_CHUNK_ELEMS: i64 = 1 << 18;

/// Weight-only products of a frozen scorer for one node geometry: the offset term
/// `pos_pq = W_pos [dtheta_pq, dr_pq]` `(N, N, d)`, and `0.2 w_b^T pos_pq + b_pq` `(N, N)`.
#[derive(Debug)]
struct FrozenPairs {
    pos: Tensor,
    constant: Tensor,
    /// fp32 copies of the scorer's `W_a` and `w_b` (the pair stage runs in fp32).
    w_a: Tensor,
    w_b: Tensor,
}

/// Relation scores plus offset bias, `s_pq + b_pq` `(B, N, N)`, for frozen weights, with the same
/// maths as [`relation_scores`] rearranged: `LeakyReLU_0.2(z) = 0.2 z + 0.8 ReLU(z)` and `z_pq =
/// u_p + v_q + pos_pq` is linear, so `w_b^T LeakyReLU(z_pq) = 0.8 w_b^T ReLU(z_pq) + 0.2 (w_b^T u_p
/// + w_b^T v_q) + 0.2 w_b^T pos_pq`; the last term (with `b_pq`) and `pos` are cached per geometry.
/// Per frame only one `(B, P, N, d)` tensor per chunk is made, updated in place.
fn frozen_scores(xt: &Tensor, frozen: &FrozenPairs, chunk_elems: i64) -> Tensor {
    let (w_a, w_b) = (&frozen.w_a, &frozen.w_b);
    let (b, n, c) = xt.size3().expect("frozen_scores expects xt (B, N, C)");
    let d = w_a.size()[0];
    let u = xt.matmul(&w_a.narrow(1, 0, c).tr()); // [B, N, d]
    let v = xt.matmul(&w_a.narrow(1, c, c).tr()); // [B, N, d]
    let wb = w_b.tr(); // [d, 1]
    let lin = u.matmul(&wb) + v.matmul(&wb).transpose(1, 2); // [B, N, 1] + [B, 1, N] -> [B, N, N]
    let v1 = v.unsqueeze(1); // [B, 1, N, d]
    let rows = (chunk_elems / (b * n * d).max(1)).clamp(1, n.max(1));
    let chunks: Vec<Tensor> = (0..n)
        .step_by(rows as usize)
        .map(|p0| {
            let pc = rows.min(n - p0);
            let mut pre = frozen.pos.narrow(0, p0, pc).unsqueeze(0) + u.narrow(1, p0, pc).unsqueeze(2); // [B, P, N, d]
            pre += &v1;
            let _ = pre.relu_();
            pre.matmul(&wb).squeeze_dim(-1) // [B, P, N]
        })
        .collect();
    let relu_part = if chunks.len() == 1 {
        chunks.into_iter().next().expect("one chunk")
    } else {
        Tensor::cat(&chunks, 1)
    };
    relu_part * (1.0 - LEAKY_SLOPE) + lin * LEAKY_SLOPE + &frozen.constant
}

/// What a frozen module caches per node geometry: the fused CPU loop's inputs ([`pairs`]), or the
/// tensor form's products on other devices.
#[derive(Debug)]
enum FrozenStage {
    Tensor(FrozenPairs),
    Fused {
        /// fp32 `W_a` and `w_b` (for `u = X~ A^T`, `v = X~ B^T`).
        w_a: Tensor,
        weights: PairWeights,
    },
}

/// `s_pq + b_pq` `(B, N, N)` fp32 on the CPU through [`pairs::fused_scores`].
fn fused_frozen_scores(xt: &Tensor, w_a: &Tensor, weights: &PairWeights) -> Tensor {
    let (b, n, c) = xt.size3().expect("fused_frozen_scores expects xt (B, N, C)");
    let u = host_f32(&xt.matmul(&w_a.narrow(1, 0, c).tr())); // [B, N, d]
    let v = host_f32(&xt.matmul(&w_a.narrow(1, c, c).tr()).transpose(1, 2)); // [B, d, N]
    let mut out = vec![0f32; (b * n * n) as usize];
    pairs::fused_scores(&u, &v, weights, b as usize, &mut out);
    Tensor::from_slice(&out).view([b, n, n])
}

/// The SRG module of one neck level.
#[derive(Debug)]
pub struct Srg {
    cfg: SrgConfig,
    channels: i64,
    stride: i64,
    /// `(C, C + 2)` or `(C, C)`.
    w_g: nn::Linear,
    scorer: Option<RelationScorer>,
    /// `(H C, C)`: the heads' `W_h^T` stacked.
    w_v: nn::Linear,
    w_o: nn::Linear,
    fuse: Conv1x1,
    res: Conv1x1,
    /// Node geometry of the last few (size, dtype, device) seen, most recent last.
    geometry: Mutex<Vec<(GeometryKey, NodeGeometry)>>,
    /// Set by [`NeckOp::prepare_inference`]: the weights are final, so the scorer's weight-only
    /// products are cached per geometry ([`FrozenStage`]).
    frozen: bool,
    frozen_pairs: Mutex<Vec<(GeometryKey, FrozenStage)>>,
    /// Set by [`NeckOp::prepare_inference`] for layouts that run the convolutions on our product
    /// kernel (`InferLayout::nhwc`): fp32 host inputs take the graph branch of [`host`].
    host: bool,
    host_stages: Mutex<Vec<((i64, i64), HostStage)>>,
}

fn linear_no_bias(p: nn::Path, c_in: i64, c_out: i64) -> nn::Linear {
    nn::linear(
        p,
        c_in,
        c_out,
        nn::LinearConfig {
            ws_init: TORCH_CONV_WEIGHT_INIT,
            bs_init: None,
            bias: false,
        },
    )
}

impl Srg {
    /// Builds the module for a level with `channels` channels at `stride` input pixels per cell.
    ///
    /// # Panics
    /// If `cfg` does not [`validate`](SrgConfig::validate) or `channels < 1`: validate user
    /// configs first ([`crate::seg::SegModelConfig::validate`] does).
    pub fn new(p: &nn::Path, cfg: &SrgConfig, channels: i64, stride: i64) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("invalid SrgConfig: {e}");
        }
        assert!(
            channels >= 1 && stride >= 1,
            "SRG needs channels >= 1 and stride >= 1, got {channels}, {stride}"
        );
        let c = channels;
        let c_g = match cfg.global {
            GlobalEncoding::On => c + 2,
            GlobalEncoding::Off => c,
        };
        let scorer = match cfg.local {
            LocalRelation::Full => Some(RelationScorer::new(p, c, cfg.bias)),
            LocalRelation::Identity => None,
        };
        let fuse_bound = FUSE_INIT_GAIN / ((2 * c) as f64).sqrt();
        let fuse_cfg = nn::ConvConfig {
            ws_init: Init::Uniform {
                lo: -fuse_bound,
                up: fuse_bound,
            },
            bs_init: Init::Const(0.0),
            ..Default::default()
        };
        let res_cfg = nn::ConvConfig {
            ws_init: Init::Const(0.0),
            bs_init: Init::Const(0.0),
            ..Default::default()
        };
        let res = nn::conv2d(p / "res", c, c, 1, res_cfg);
        let eye = Tensor::eye(c, (res.ws.kind(), res.ws.device())).view([c, c, 1, 1]);
        tch::no_grad(|| res.ws.shallow_clone().copy_(&eye)); // residual starts as the identity
        Self {
            cfg: cfg.clone(),
            channels: c,
            stride,
            w_g: linear_no_bias(p / "w_g", c_g, c),
            scorer,
            w_v: linear_no_bias(p / "w_v", c, cfg.heads as i64 * c),
            w_o: linear_no_bias(p / "w_o", c, c),
            fuse: Conv1x1::new(nn::conv2d(p / "fuse", 2 * c, c, 1, fuse_cfg)),
            res: Conv1x1::new(res),
            geometry: Mutex::new(Vec::new()),
            frozen: false,
            frozen_pairs: Mutex::new(Vec::new()),
            host: false,
            host_stages: Mutex::new(Vec::new()),
        }
    }

    /// The module of one neck level, as `YoloSeg::with_neck_modules` wants it, under `srg.{index}`.
    pub fn for_level(root: &nn::Path, cfg: &SrgConfig, level: &NeckLevel) -> Self {
        Self::new(&(root / "srg" / level.index), cfg, level.channels, level.stride)
    }

    pub fn config(&self) -> &SrgConfig {
        &self.cfg
    }

    pub fn channels(&self) -> i64 {
        self.channels
    }

    /// The node geometry for an `(H, W)` map, from the cache or built (f64 maths, then `kind`).
    fn node_geometry(&self, feat_hw: (i64, i64), kind: Kind, device: Device) -> NodeGeometry {
        let key = (feat_hw, kind, device);
        let mut cache = self.geometry.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some((_, g)) = cache.iter().find(|(k, _)| *k == key) {
            return g.shallow_clone();
        }
        let nodes = lattice_hw(feat_hw, self.cfg.nodes_hw);
        let polar = node_polar(&self.cfg.sector, feat_hw, nodes, self.stride);
        let offsets = pair_offsets(&polar);
        let n = polar.len() as i64;
        let to = |t: Tensor| t.to_kind(kind).to_device(device);
        let flat_polar: Vec<f64> = polar.iter().flat_map(|&(r, t)| [r, t]).collect();
        let flat_offsets: Vec<f64> = offsets.iter().flatten().copied().collect();
        let table = match self.cfg.bias {
            OffsetBias::Table { bins } if self.scorer.is_some() => {
                let index = table_index(&offsets, &self.cfg.sector, bins);
                Some(Tensor::from_slice(&index).view([n, n]).to_device(device))
            }
            _ => None,
        };
        let g = NodeGeometry {
            polar: to(Tensor::from_slice(&flat_polar).view([n, 2])),
            offsets: to(Tensor::from_slice(&flat_offsets).view([n, n, 2])),
            table_index: table,
            slope: to(Tensor::from_slice(&[LEAKY_SLOPE])),
            key,
        };
        let out = g.shallow_clone();
        if cache.len() >= GEOMETRY_CACHE_SIZE {
            cache.remove(0);
        }
        cache.push((key, g));
        out
    }

    /// `(r, theta)` of the node centres of an `(H, W)` map, `(N, 2)` Float.
    pub fn node_polar_t(&self, feat_hw: (i64, i64)) -> Tensor {
        self.node_geometry(feat_hw, Kind::Float, Device::Cpu).polar
    }

    /// `X_down` `(B, C, H', W')`: the map average-pooled to its node lattice (the map itself where
    /// the lattice is the map).
    fn pooled(&self, xs: &Tensor) -> Tensor {
        let (_, _, h, w) = xs.size4().expect("SRG expects (B, C, H, W)");
        let (hn, wn) = lattice_hw((h, w), self.cfg.nodes_hw);
        if (hn, wn) == (h, w) {
            xs.shallow_clone()
        } else {
            xs.adaptive_avg_pool2d([hn, wn])
        }
    }

    /// Pooled nodes and global encoding: `(B, C, H, W)` → `(X_down (B, C, H', W'), X~ (B, N, C))`.
    fn encode(&self, xs: &Tensor, geo: &NodeGeometry) -> (Tensor, Tensor) {
        let b = xs.size()[0];
        let x_down = self.pooled(xs); // [B, C, H', W']
        let (hn, wn) = (x_down.size()[2], x_down.size()[3]);
        let g = x_down.flatten(2, 3).transpose(1, 2); // [B, N, C]
        let gp = match self.cfg.global {
            GlobalEncoding::On => Tensor::cat(&[g, geo.polar.expand([b, hn * wn, 2], false)], 2), // [B, N, C + 2]
            GlobalEncoding::Off => g,
        };
        (x_down, gp.apply(&self.w_g).relu()) // [B, N, C]
    }

    /// Attention `A = softmax_q(s_pq + b_pq)` `(B, N, N)` from `X~ (B, N, C)`; `None` for `A = I`.
    fn attention_from(&self, xt: &Tensor, geo: &NodeGeometry) -> Option<Tensor> {
        let scorer = self.scorer.as_ref()?;
        if self.frozen && !xt.requires_grad() {
            let (n, key) = (xt.size()[1], geo.key);
            let mut cache = self.frozen_pairs.lock().unwrap_or_else(|p| p.into_inner());
            if !cache.iter().any(|(k, _)| *k == key) {
                let _guard = tch::no_grad_guard();
                let d = scorer.w_a.size()[0];
                let c = self.channels;
                let (w_a, w_b) = (scorer.w_a.to_kind(Kind::Float), scorer.w_b.to_kind(Kind::Float));
                let offsets = geo.offsets.to_kind(Kind::Float);
                let bias = scorer
                    .bias
                    .forward(&geo.offsets, geo.table_index.as_ref())
                    .map(|b| b.to_kind(Kind::Float));
                let stage = if geo.key.2 == Device::Cpu {
                    let weights = PairWeights {
                        n: n as usize,
                        d: d as usize,
                        w_theta: host_f32(&w_a.select(1, 2 * c)),
                        w_r: host_f32(&w_a.select(1, 2 * c + 1)),
                        w_b: host_f32(&w_b),
                        dtheta: host_f32(&offsets.select(2, 0)),
                        dr: host_f32(&offsets.select(2, 1)),
                        bias: bias.as_ref().map_or_else(|| vec![0f32; (n * n) as usize], host_f32),
                    };
                    FrozenStage::Fused { w_a, weights }
                } else {
                    let pos = offsets.matmul(&w_a.narrow(1, 2 * c, 2).tr()); // [N, N, d]
                    let mut constant = pos.matmul(&w_b.tr()).squeeze_dim(-1) * LEAKY_SLOPE; // [N, N]
                    if let Some(b) = &bias {
                        constant += b;
                    }
                    debug_assert_eq!(pos.size(), [n, n, d]);
                    FrozenStage::Tensor(FrozenPairs {
                        pos,
                        constant,
                        w_a,
                        w_b,
                    })
                };
                if cache.len() >= GEOMETRY_CACHE_SIZE {
                    cache.remove(0);
                }
                cache.push((key, stage));
            }
            let stage = &cache.iter().find(|(k, _)| *k == key).expect("just cached").1;
            // The pair stage runs in fp32 whatever the model's dtype: on CPUs bf16 elementwise
            // maths is converted to fp32 and back per op, so it is slower, not faster.
            let xt32 = xt.to_kind(Kind::Float);
            let s = match stage {
                FrozenStage::Fused { w_a, weights } => fused_frozen_scores(&xt32, w_a, weights),
                FrozenStage::Tensor(frozen) => frozen_scores(&xt32, frozen, INFER_CHUNK_ELEMS),
            };
            return Some(s.softmax(-1, Kind::Float).to_kind(xt.kind()));
        }
        let s = relation_scores(xt, &scorer.w_a, &scorer.w_b, &geo.offsets, &geo.slope, PAIR_CHUNK_ELEMS); // [B, N, N]
        let s = match scorer.bias.forward(&geo.offsets, geo.table_index.as_ref()) {
            Some(b) => s + b, // [N, N] broadcast over B
            None => s,
        };
        Some(s.softmax(-1, s.kind()))
    }

    /// The residual path `Conv1x1(X_input)` alone, for inspection: the module's output minus this
    /// is the graph branch `Up(Z)`.
    pub fn residual(&self, xs: &Tensor) -> Tensor {
        xs.apply(&self.res)
    }

    /// The attention matrix `A` `(B, N, N)` the module uses on `xs` `(B, C, H, W)` (`None` when
    /// `local = identity`), for inspection.
    pub fn attention(&self, xs: &Tensor) -> Option<Tensor> {
        let (_, _, h, w) = xs.size4().expect("SRG expects (B, C, H, W)");
        let geo = self.node_geometry((h, w), xs.kind(), xs.device());
        let (_, xt) = self.encode(xs, &geo);
        self.attention_from(&xt, &geo)
    }
}

impl Srg {
    /// The forward pass with the graph branch on the host ([`host`]): for a module prepared for
    /// such a layout, an fp32 CPU input outside autograd with a non-empty batch; else `None`.
    fn host_forward(&self, xs: &Tensor) -> Option<Tensor> {
        if !(self.host && xs.kind() == Kind::Float && xs.device() == Device::Cpu && !xs.requires_grad()) {
            return None;
        }
        let (b, c, h, w) = xs.size4().ok()?;
        let (hn, wn) = lattice_hw((h, w), self.cfg.nodes_hw);
        let g = self.pooled(xs).permute([0, 2, 3, 1]).contiguous(); // [B, H', W', C]: a view when channels-last
        let n = (hn * wn) as usize;
        let mut stages = self.host_stages.lock().unwrap_or_else(|p| p.into_inner());
        if !stages.iter().any(|(k, _)| *k == (h, w)) {
            let stage = self.host_stage((h, w));
            debug_assert_eq!((stage.nodes(), stage.whole()), (n, (hn, wn) == (h, w)));
            if stages.len() >= GEOMETRY_CACHE_SIZE {
                stages.remove(0);
            }
            stages.push(((h, w), stage));
        }
        let stage = &stages.iter().find(|(k, _)| *k == (h, w)).expect("just cached").1;
        let len = b as usize * n * c as usize;
        // SAFETY: `g` is a contiguous fp32 CPU tensor of B N C elements, alive to the end.
        let g_host = unsafe { std::slice::from_raw_parts(g.data_ptr() as *const f32, len) };
        let out = Tensor::empty([b, hn, wn, c], (Kind::Float, Device::Cpu));
        // SAFETY: `out` was just allocated, contiguous, B N C floats; nothing else sees it.
        let out_host = unsafe { std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, len) };
        stage.forward(g_host, b as usize, tch::get_num_threads().max(1) as usize, out_host);
        let out = out.permute([0, 3, 1, 2]); // channels-last
        if stage.whole() {
            return Some(out); // the residual conv is in the stage
        }
        let z_up = out.upsample_bilinear2d([h, w], false, None, None);
        Some(xs.apply(&self.res) + z_up)
    }

    /// The host stage of an `(H, W)` map: the frozen weights and the geometry, in fp32.
    fn host_stage(&self, feat_hw: (i64, i64)) -> HostStage {
        let _guard = tch::no_grad_guard();
        let geo = self.node_geometry(feat_hw, Kind::Float, Device::Cpu);
        let c = self.channels;
        let n = geo.polar.size()[0];
        let bias_of = |conv: &nn::Conv2D| conv.bs.as_ref().map_or_else(|| vec![0f32; c as usize], host_f32);
        let fuse_b = bias_of(&self.fuse.conv);
        let (w_g, polar, w_v, w_o) = (
            host_f32(&self.w_g.ws),
            host_f32(&geo.polar),
            host_f32(&self.w_v.ws),
            host_f32(&self.w_o.ws),
        );
        let fuse_w = host_f32(&self.fuse.conv.ws);
        // the residual conv joins the stage where the nodes are the pixels (no pooling)
        let residual = (lattice_hw(feat_hw, self.cfg.nodes_hw) == feat_hw)
            .then(|| (host_f32(&self.res.conv.ws), bias_of(&self.res.conv)));
        let scorer = self.scorer.as_ref().map(|s| {
            let bias = s
                .bias
                .forward(&geo.offsets, geo.table_index.as_ref())
                .map_or_else(|| vec![0f32; (n * n) as usize], |b| host_f32(&b));
            (
                host_f32(&s.w_a),
                host_f32(&s.w_b),
                host_f32(&geo.offsets.select(2, 0)),
                host_f32(&geo.offsets.select(2, 1)),
                bias,
            )
        });
        HostStage::new(&StageInputs {
            n: n as usize,
            c: c as usize,
            heads: self.cfg.heads,
            w_g: &w_g,
            polar: &polar,
            scorer: scorer.as_ref().map(|(w_a, w_b, dtheta, dr, bias)| ScorerInputs {
                w_a,
                w_b,
                dtheta,
                dr,
                bias,
            }),
            w_v: &w_v,
            w_o: &w_o,
            fuse_w: &fuse_w,
            fuse_b: &fuse_b,
            residual: residual.as_ref().map(|(w, b)| (&w[..], &b[..])),
        })
    }
}

impl ModuleT for Srg {
    /// # Shapes
    /// `(B, C, H, W)` → `(B, C, H, W)`, any `B`, `H`, `W`; nodes `N = min(nodes_hw, H) min(nodes_hw, W)`.
    /// No batch norm or dropout: `train` changes nothing.
    fn forward_t(&self, xs: &Tensor, _train: bool) -> Tensor {
        let (b, c, h, w) = xs.size4().expect("SRG expects (B, C, H, W)");
        assert_eq!(c, self.channels, "SRG built for {} channels got {c}", self.channels);
        if b == 0 || h == 0 || w == 0 {
            return xs.apply(&self.res);
        }
        if let Some(out) = self.host_forward(xs) {
            return out;
        }
        let geo = self.node_geometry((h, w), xs.kind(), xs.device());
        let (x_down, xt) = self.encode(xs, &geo); // [B, C, H', W'], [B, N, C]
        let (hn, wn) = (x_down.size()[2], x_down.size()[3]);
        let n = hn * wn;
        let heads = self.cfg.heads as i64;
        // A V_h = A (X~ W_h) = (A X~) W_h: the shared A multiplies X~ once, not every head.
        let ax = match self.attention_from(&xt, &geo) {
            Some(a) => a.matmul(&xt), // [B, N, C]
            None => xt,
        };
        let av = ax.apply(&self.w_v); // [B, N, H C]: A V_h for every head
        let m = av.relu().view([b, n, heads, c]).sum_dim_intlist(2, false, None::<Kind>); // [B, N, C]
        let y = m.apply(&self.w_o); // [B, N, C]
        let y_down = y.transpose(1, 2).reshape([b, c, hn, wn]); // [B, C, H', W']
        let z = Tensor::cat(&[x_down, y_down], 1).apply(&self.fuse); // [B, C, H', W']
        let z_up = if (hn, wn) == (h, w) {
            z
        } else {
            z.upsample_bilinear2d([h, w], false, None, None)
        }; // [B, C, H, W]
           // residual first: the sum takes its memory format, so a channels-last input (fast
           // inference) gives a channels-last output for the head's convolutions
        xs.apply(&self.res) + z_up
    }
}

impl NeckOp for Srg {
    fn prepare_inference(&mut self, layout: &InferLayout) {
        self.fuse.prepare_inference(layout);
        self.res.prepare_inference(layout);
        self.frozen = true;
        self.frozen_pairs.lock().unwrap_or_else(|p| p.into_inner()).clear();
        self.host = layout.nhwc && layout.kind == Kind::Float && host::enabled();
        self.host_stages.lock().unwrap_or_else(|p| p.into_inner()).clear();
    }
}

/// Whether prepared layouts that run our product kernel (`InferLayout::nhwc`) send the SRG
/// graph branch to the host ([`host`]; `USVIEW_SRG_HOST=0` says no).
pub(super) fn host_enabled() -> bool {
    host::enabled()
}

/// Builder of the per-level SRG modules for `YoloSeg::with_neck_modules` (all three levels).
pub(super) fn srg_neck_modules(cfg: &SrgConfig) -> impl FnMut(&nn::Path, &NeckLevel) -> Option<NeckModule> + '_ {
    move |root, level| Some(Box::new(Srg::for_level(root, cfg, level)) as NeckModule)
}

#[cfg(test)]
mod tests;
