//! YOLO11's position-sensitive attention: Attention, PSABlock and the C2PSA block (layer 10).
use super::conv::{Conv, FoldBn, InferLayout};
use tch::nn::{self, ModuleT};
use tch::Tensor;

/// Multi-head self-attention over the H·W positions of a feature map.
///
/// `head_dim = dim/heads`, `key_dim = int(head_dim*attn_ratio)`; `qkv` (1x1, BN, no act) maps
/// `dim → dim + 2·key_dim·heads`, grouped per head as `[q(key_dim), k(key_dim), v(head_dim)]`;
/// `pe` is a depthwise 3x3 (BN, no act) on v; `proj` a 1x1 (BN, no act). Paths `qkv`, `proj`, `pe`.
#[derive(Debug)]
pub struct Attention {
    qkv: Conv,
    proj: Conv,
    pe: Conv,
    num_heads: i64,
    head_dim: i64,
    key_dim: i64,
}

impl Attention {
    pub fn new(p: &nn::Path, dim: i64, num_heads: i64, attn_ratio: f64) -> Self {
        assert!(
            num_heads >= 1 && dim % num_heads == 0,
            "Attention: dim {dim} not divisible by {num_heads} heads"
        );
        let head_dim = dim / num_heads;
        let key_dim = (head_dim as f64 * attn_ratio) as i64;
        let h = dim + 2 * key_dim * num_heads;
        Self {
            qkv: Conv::with_options(&(p / "qkv"), dim, h, 1, 1, 1, false),
            proj: Conv::with_options(&(p / "proj"), dim, dim, 1, 1, 1, false),
            pe: Conv::with_options(&(p / "pe"), dim, dim, 3, 1, dim, false),
            num_heads,
            head_dim,
            key_dim,
        }
    }
}

impl FoldBn for Attention {
    fn fold_bn(&mut self, l: &InferLayout) {
        for c in [&mut self.qkv, &mut self.proj, &mut self.pe] {
            c.fold_bn(l);
        }
    }
}

impl ModuleT for Attention {
    /// `(B, dim, H, W) → (B, dim, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let (b, c, h, w) = xs.size4().expect("Attention expects (B, C, H, W)");
        let n = h * w;
        let (kd, hd) = (self.key_dim, self.head_dim);
        // reshape, not view: a channels-last input (fast inference) is not NCHW-contiguous.
        let qkv = xs
            .apply_t(&self.qkv, train)
            .reshape([b, self.num_heads, 2 * kd + hd, n]);
        let parts = qkv.split_with_sizes([kd, kd, hd], 2);
        let (q, k, v) = (&parts[0], &parts[1], &parts[2]);
        // [B, heads, N, N]: softmax over the keys.
        let attn = (q.transpose(-2, -1).matmul(k) * (kd as f64).powf(-0.5)).softmax(-1, xs.kind());
        let out = v.matmul(&attn.transpose(-2, -1)).view([b, c, h, w]); // [B, heads, hd, N] → [B, C, H, W]
        let pe = v.reshape([b, c, h, w]).apply_t(&self.pe, train);
        (out + pe).apply_t(&self.proj, train)
    }
}

/// `PSABlock(c, attn_ratio, heads, shortcut)`: `x += attn(x)`, `x += ffn(x)` with
/// ffn = Conv1x1 c→2c (SiLU), Conv1x1 2c→c (no act). Paths `attn`, `ffn.0`, `ffn.1`.
#[derive(Debug)]
pub(super) struct PsaBlock {
    attn: Attention,
    ffn0: Conv,
    ffn1: Conv,
    add: bool,
}

impl PsaBlock {
    pub(super) fn new(p: &nn::Path, c: i64, attn_ratio: f64, num_heads: i64, shortcut: bool) -> Self {
        Self {
            attn: Attention::new(&(p / "attn"), c, num_heads, attn_ratio),
            ffn0: Conv::new(&(p / "ffn" / 0), c, 2 * c, 1, 1),
            ffn1: Conv::with_options(&(p / "ffn" / 1), 2 * c, c, 1, 1, 1, false),
            add: shortcut,
        }
    }
}

impl FoldBn for PsaBlock {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.attn.fold_bn(l);
        self.ffn0.fold_bn(l);
        self.ffn1.fold_bn(l);
    }
}

impl ModuleT for PsaBlock {
    /// `(B, c, H, W) → (B, c, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let a = xs.apply_t(&self.attn, train);
        let xs = if self.add { xs + a } else { a };
        let f = xs.apply_t(&self.ffn0, train).apply_t(&self.ffn1, train);
        if self.add {
            xs + f
        } else {
            f
        }
    }
}

/// `C2PSA(c1, c2 = c1, n, e)`: `c = int(c1*e)`; cv1 1x1 c1→2c split into (a, b); b through n
/// PSABlock(c, attn_ratio 0.5, heads = c/64); cv2 1x1 over [a, b] → c1. Paths `cv1`, `cv2`, `m.{i}`.
#[derive(Debug)]
pub struct C2Psa {
    cv1: Conv,
    cv2: Conv,
    m: Vec<PsaBlock>,
    c: i64,
}

impl C2Psa {
    pub fn new(p: &nn::Path, c1: i64, c2: i64, n: i64, e: f64) -> Self {
        assert_eq!(c1, c2, "C2PSA needs c1 == c2");
        let c = (c1 as f64 * e) as i64;
        // Ultralytics uses c // 64 heads, which is 0 (a crash) for c < 64; one head is the only
        // sensible reading there and changes nothing for the YOLO11 scales (c >= 128).
        let heads = (c / 64).max(1);
        let m = (0..n)
            .map(|i| PsaBlock::new(&(p / "m" / i), c, 0.5, heads, true))
            .collect();
        Self {
            cv1: Conv::new(&(p / "cv1"), c1, 2 * c, 1, 1),
            cv2: Conv::new(&(p / "cv2"), 2 * c, c1, 1, 1),
            m,
            c,
        }
    }
}

impl FoldBn for C2Psa {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.cv1.fold_bn(l);
        self.cv2.fold_bn(l);
        self.m.iter_mut().for_each(|b| b.fold_bn(l));
    }
}

impl ModuleT for C2Psa {
    /// `(B, c1, H, W) → (B, c1, H, W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let ab = xs.apply_t(&self.cv1, train).split_with_sizes([self.c, self.c], 1);
        let b = self
            .m
            .iter()
            .fold(ab[1].shallow_clone(), |y, blk| y.apply_t(blk, train));
        Tensor::cat(&[&ab[0], &b], 1).apply_t(&self.cv2, train)
    }
}
