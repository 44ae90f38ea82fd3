//! Closed-form cost of one SRG module: parameters, FLOPs and activation memory (created, and kept
//! for the backward pass), as the forward pass in `srg.rs` runs it (tables in `docs/srg.md`).
use super::bias::OffsetBiasModule;
use super::config::{GlobalEncoding, LocalRelation, OffsetBias, SrgConfig};
use super::geometry::lattice_hw;
use super::scorer_width;

/// Cost of one SRG module on one `(C, H, W)` feature map, split into what grows with the batch
/// (`per_sample`) and what does not (`shared`: the pair-offset terms `a_theta dtheta + a_r dr` and
/// `b_pq`, which depend on the lattice only).
///
/// FLOPs count a multiply-add as 2 (as `torch.utils.flop_counter` and Ultralytics' GFLOPs do).
/// "Saved" is what autograd keeps for the backward pass (exact: checked against PyTorch's
/// `saved_tensors_hooks` on the same ops, excluding parameters and the module input; `N C`
/// elements too many for `global = off` at batch 1 on a native lattice); "created"
/// is every intermediate the forward allocates (an upper bound on inference memory).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SrgCost {
    /// Nodes `N = H' W'`.
    pub nodes: i64,
    /// Scorer width `d`.
    pub width: i64,
    pub params: i64,
    pub per_sample: CostPart,
    pub shared: CostPart,
    /// Bytes of the Int64 table index autograd keeps (`8 N^2` for a table bias, else 0).
    pub index_bytes: i64,
    /// Elements of the largest intermediate, the `(N, N, d)` pre-activation of the scorer per
    /// sample (0 for `local = identity`).
    pub pair_elems: i64,
}

/// One part (per sample or shared) of an [`SrgCost`]; elements are in the model dtype.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct CostPart {
    /// FLOPs in matrix products and 1x1 convolutions.
    pub matmul_flops: i64,
    /// All FLOPs: `matmul_flops` plus element-wise work (pooling, activations, softmax, adds,
    /// upsampling).
    pub flops: i64,
    /// Elements of the intermediates the forward creates.
    pub created_elems: i64,
    /// Elements autograd saves for the backward pass.
    pub saved_elems: i64,
}

impl SrgCost {
    fn total(&self, batch: i64, f: impl Fn(&CostPart) -> i64) -> i64 {
        batch * f(&self.per_sample) + f(&self.shared)
    }

    /// Matmul / 1x1-conv FLOPs of one forward at `batch`.
    pub(crate) fn matmul_flops(&self, batch: i64) -> i64 {
        self.total(batch, |p| p.matmul_flops)
    }

    /// All FLOPs of one forward at `batch`.
    pub(crate) fn flops(&self, batch: i64) -> i64 {
        self.total(batch, |p| p.flops)
    }

    /// Bytes autograd keeps for the backward pass at `batch` (`bytes_per_elem` 4 for fp32, 2 for bf16).
    pub(crate) fn saved_bytes(&self, batch: i64, bytes_per_elem: i64) -> i64 {
        self.total(batch, |p| p.saved_elems) * bytes_per_elem + self.index_bytes
    }

    /// Bytes of every intermediate the forward creates at `batch`.
    pub(crate) fn created_bytes(&self, batch: i64, bytes_per_elem: i64) -> i64 {
        self.total(batch, |p| p.created_elems) * bytes_per_elem
    }
}

/// Parameters of one SRG module with `channels` channels:
/// `W_g: C (C + 2 | C)`, `W_a: d (2C + 2)`, `w_b: d`, bias (`bins^2 | 4 hidden | 0`; the last three
/// only for `local = full`), `W_v: H C^2`, `W_o: C^2`, fusion `2 C^2 + C`, residual `C^2 + C`.
pub(crate) fn srg_params(cfg: &SrgConfig, channels: i64) -> i64 {
    let c = channels;
    let d = scorer_width(c);
    let h = cfg.heads as i64;
    let c_g = global_width(cfg, c);
    let scorer = match cfg.local {
        LocalRelation::Full => d * (2 * c + 2) + d + OffsetBiasModule::num_params(cfg.bias),
        LocalRelation::Identity => 0,
    };
    c * c_g + scorer + h * c * c + c * c + (2 * c * c + c) + (c * c + c)
}

fn global_width(cfg: &SrgConfig, c: i64) -> i64 {
    match cfg.global {
        GlobalEncoding::On => c + 2,
        GlobalEncoding::Off => c,
    }
}

/// Cost of one SRG module with `channels` channels on a `feat_hw` map (see [`SrgCost`]), op by
/// op as `Srg::forward_t` runs them.
pub(crate) fn srg_cost(cfg: &SrgConfig, channels: i64, feat_hw: (i64, i64)) -> SrgCost {
    let c = channels;
    let d = scorer_width(c);
    let h = cfg.heads as i64;
    let s = feat_hw.0 * feat_hw.1;
    let (hn, wn) = lattice_hw(feat_hw, cfg.nodes_hw);
    let n = hn * wn;
    let n2 = n * n;
    let pooled = (hn, wn) != feat_hw;
    let full = cfg.local == LocalRelation::Full;
    let (mut one, mut shared) = (CostPart::default(), CostPart::default());
    let mut index_bytes = 0;
    // `mm`: matmul FLOPs, `ew`: element-wise FLOPs, `new`: created, `keep`: saved for backward.
    let op = |part: &mut CostPart, mm: i64, ew: i64, new: i64, keep: i64| {
        part.matmul_flops += mm;
        part.flops += mm + ew;
        part.created_elems += new;
        part.saved_elems += keep;
    };

    if pooled {
        op(&mut one, 0, c * s, c * n, 0); // X_down (the pool keeps only its input)
    }
    match cfg.global {
        GlobalEncoding::On => {
            op(&mut one, 0, 0, n * (c + 2), 0); // [G || P_g]
            op(&mut one, 2 * n * (c + 2) * c, 0, n * c, n * (c + 2)); // W_g keeps its input
        }
        // W_g keeps G: X_down transposed, which matmul folds into a (B N, C) copy (no copy, and so
        // nothing beyond the module input, only for B = 1 on a native lattice)
        GlobalEncoding::Off => op(&mut one, 2 * n * c * c, 0, n * c, n * c),
    }
    op(&mut one, 0, n * c, n * c, n * c); // ReLU keeps X~
    if full {
        op(&mut one, 2 * 2 * n * c * d, 0, 2 * n * d, 0); // A x_p, B x_q
        op(&mut shared, 2 * n2 * 2 * d, 0, n2 * d, 2 * n2 + 1); // offsets W_pos (keeps offsets; slope)
        op(&mut one, 0, 2 * n2 * d, n2 * d, 0); // two broadcast adds (the second in place)
        op(&mut one, 0, n2 * d, n2 * d, n2 * d); // LeakyReLU keeps its input
        op(&mut one, 2 * n2 * d, 0, n2, n2 * d); // w_b keeps the LeakyReLU output
        match cfg.bias {
            OffsetBias::Table { .. } => {
                op(&mut shared, 0, 0, n2, 0);
                index_bytes = 8 * n2;
            }
            OffsetBias::Mlp { hidden } => {
                let k = hidden as i64;
                op(&mut shared, 2 * n2 * 2 * k, n2 * k, 2 * n2 * k, 0); // fc1 (+ bias)
                op(&mut shared, 0, n2 * k, n2 * k, n2 * k); // ReLU keeps its output
                op(&mut shared, 2 * n2 * k, 0, n2, 0); // fc2
            }
            OffsetBias::None => {}
        }
        if cfg.bias != OffsetBias::None {
            op(&mut one, 0, n2, n2, 0); // s + b
        }
        op(&mut one, 0, 5 * n2, n2, n2); // softmax (max, subtract, exp, sum, divide) keeps A
        op(&mut one, 2 * n2 * c, 0, n * c, 0); // A X~ (shared by the heads)
    }
    // (A X~) W_v for all heads keeps A X~ (X~, already kept, for A = I)
    op(&mut one, 2 * n * c * h * c, 0, n * h * c, if full { n * c } else { 0 });
    op(&mut one, 0, n * h * c, n * h * c, n * h * c); // ReLU keeps its output
    op(&mut one, 0, n * (h - 1) * c, n * c, 0); // sum over heads: M
    op(&mut one, 2 * n * c * c, 0, n * c, n * c); // W_o keeps M
    op(&mut one, 0, 0, n * c + 2 * c * n, 0); // Y_down (a copy), [X_down || Y_down]
    op(&mut one, 2 * n * 2 * c * c, n * c, c * n, 2 * c * n); // fusion conv keeps its input
    if pooled {
        op(&mut one, 0, 7 * s * c, c * s, 0); // bilinear: 4 products, 3 sums per output
    }
    op(&mut one, 2 * s * c * c, s * c, c * s, 0); // residual conv (keeps the module input)
    op(&mut one, 0, s * c, c * s, 0); // output

    SrgCost {
        nodes: n,
        width: d,
        params: srg_params(cfg, c),
        per_sample: one,
        shared,
        index_bytes,
        pair_elems: if full { n2 * d } else { 0 },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_by_hand() {
        // C = 4, d = 2, H = 4, table 31: W_g 24, W_a 20, w_b 2, table 961, W_v 64, W_o 16, fuse 36, res 20
        let cfg = SrgConfig::default();
        assert_eq!(srg_params(&cfg, 4), 24 + 20 + 2 + 961 + 64 + 16 + 36 + 20);
        let id = SrgConfig::with_switches(GlobalEncoding::Off, LocalRelation::Identity);
        assert_eq!(srg_params(&id, 4), 16 + 64 + 16 + 36 + 20);
    }

    /// Matmul FLOPs (`torch.utils.flop_counter.FlopCounterMode`) and bytes saved for backward
    /// (`torch.autograd.graph.saved_tensors_hooks`, unique storages, without parameters and the
    /// input) of a PyTorch 2.13 fp32 mirror of the forward (same ops), heads 4, nodes 16, table 31:
    /// `tests/data/measure_srg_cost.py`.
    #[test]
    fn flops_and_saved_bytes_match_pytorch_measurements() {
        use GlobalEncoding::{Off, On};
        use LocalRelation::{Full, Identity};
        #[rustfmt::skip]
        let measured = [
            // (C, side, global, local, batch, matmul FLOPs, saved bytes)
            (64, 32, On, Full, 1, 48_300_032, 18_745_348), (64, 32, On, Full, 3, 128_122_880, 54_138_884),
            (64, 32, On, Identity, 1, 25_231_360, 591_872), (64, 32, On, Identity, 3, 75_694_080, 1_775_616),
            (64, 32, Off, Full, 1, 48_234_496, 18_743_300), (64, 32, Off, Full, 3, 127_926_272, 54_132_740),
            (64, 32, Off, Identity, 1, 25_165_824, 589_824), (64, 32, Off, Identity, 3, 75_497_472, 1_769_472),
            (128, 16, On, Full, 1, 125_960_192, 36_177_924), (128, 16, On, Full, 3, 344_326_144, 106_436_612),
            (128, 16, On, Identity, 1, 75_628_544, 1_181_696), (128, 16, On, Identity, 3, 226_885_632, 3_545_088),
            (128, 16, Off, Full, 1, 125_829_120, 36_044_804), (128, 16, Off, Full, 3, 343_932_928, 106_430_468),
            (128, 16, Off, Identity, 1, 75_497_472, 1_048_576), (128, 16, Off, Identity, 3, 226_492_416, 3_538_944),
            (256, 8, On, Full, 1, 89_194_496, 4_932_100), (256, 8, On, Full, 3, 263_389_184, 14_665_220),
            (256, 8, On, Identity, 1, 75_563_008, 590_336), (256, 8, On, Identity, 3, 226_689_024, 1_771_008),
            (256, 8, Off, Full, 1, 89_128_960, 4_866_052), (256, 8, Off, Full, 3, 263_192_576, 14_663_684),
            (256, 8, Off, Identity, 1, 75_497_472, 524_288), (256, 8, Off, Identity, 3, 226_492_416, 1_769_472),
            (16, 12, On, Full, 1, 2_405_376, 1_835_140), (16, 12, On, Full, 3, 5_889_024, 4_841_860),
            (16, 12, On, Identity, 1, 672_768, 84_096), (16, 12, On, Identity, 3, 2_018_304, 252_288),
            (16, 12, Off, Full, 1, 2_396_160, 1_824_772), (16, 12, Off, Full, 3, 5_861_376, 4_838_404),
            (16, 12, Off, Identity, 1, 663_552, 73_728), (16, 12, Off, Identity, 3, 1_990_656, 248_832),
        ];
        for (c, side, global, local, batch, flops, saved) in measured {
            let k = srg_cost(&SrgConfig::with_switches(global, local), c, (side, side));
            let what = format!("C {c} side {side} {global:?} {local:?} B {batch}");
            assert_eq!(k.matmul_flops(batch), flops, "{what}");
            // matmul folds G (B, N, C) without a copy only for B = 1 on a native lattice
            let no_copy = global == Off && batch == 1 && side <= 16;
            let fold_copy = if no_copy { 4 * k.nodes * c } else { 0 };
            assert_eq!(k.saved_bytes(batch, 4) - fold_copy, saved, "{what}");
        }
    }

    #[test]
    fn cost_grows_with_pairs_and_pools_only_when_larger() {
        let cfg = SrgConfig::default();
        let p3 = srg_cost(&cfg, 64, (32, 32));
        assert_eq!((p3.nodes, p3.width, p3.pair_elems), (256, 32, 256 * 256 * 32));
        assert_eq!(srg_cost(&cfg, 256, (8, 8)).nodes, 64);
        let id = srg_cost(
            &SrgConfig::with_switches(GlobalEncoding::On, LocalRelation::Identity),
            64,
            (32, 32),
        );
        assert!(id.flops(1) < p3.flops(1) && id.saved_bytes(1, 4) < p3.saved_bytes(1, 4) && id.pair_elems == 0);
        assert_eq!(id.shared, CostPart::default());
        assert_eq!(p3.created_bytes(2, 4), 2 * p3.created_bytes(2, 2));
        assert!(p3.matmul_flops(1) < p3.flops(1));
    }
}
