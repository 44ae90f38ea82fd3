//! A frozen SRG module's graph branch on the host, fp32, on our product kernel
//! (`src/seg/gemm.rs`): for the layouts that run the convolutions on that kernel too
//! (`InferLayout::nhwc`, CPUs below AVX-512).
//!
//! From the pooled nodes `G` (`(B N, C)`, the channels-last `X_down` read in place) to the fusion
//! conv's output `Z` (`(B N, C)`), with the maths of [`super::Srg`]'s tensor form:
//!
//! ```text
//! X~ = ReLU(G W_g,G^T + P_g W_g,P^T)          (the P_g term cached per geometry)
//! [u | v] = X~ [A | B]^T                       (one product)
//! S = scores(u, v) + b,  A = softmax_q(S)      (src/seg/srg/pairs.rs; src/seg/act.rs)
//! M = sum_h ReLU((A X~) W_h)                   (A X~: X~ packed per frame)
//! Z = [X_down | M] [W_f,X | W_f,Y W_o]^T + b_f (the fusion conv with W_o folded in)
//! X_out = [X | M] [W_r + W_f,X | W_f,Y W_o]^T + b_r + b_f   (where the nodes are the pixels)
//! ```
//!
//! `W_o` folds into the fusion conv because both are linear and nothing lies between them:
//! `W_f,Y (W_o m) = (W_f,Y W_o) m`, which saves one `(N, C) (C, C)` product per level. Where the
//! lattice is the feature map itself (no pooling, so no upsampling: SRG-YOLO11n-seg's two coarser
//! levels), `X_down = X` and the residual conv `W_r X + b_r` joins the fusion conv too, which
//! saves another such product and the residual's sum. Where no node offset wraps around (every
//! lattice of the shipped sector), the offset term of the scorer separates into a term of `p` and
//! one of `q` ([`pairs::SeparablePairs`]).
//!
//! Why: libtorch ran these small products through MKL, which packs both operands on every call,
//! plus about fifteen operator calls per level: the modules went from 3.4-3.7 to 2.2-2.5 ms of a
//! 224-px fp32 frame on an AMD EPYC Zen 5 held to AVX2 (session 34; docs/srg.md, "Fast inference").
use super::super::act::softmax_rows;
use super::super::gemm::{matmul, Kernel, Packed};
use super::pairs::{self, PairWeights, SeparablePairs};

/// Whether `USVIEW_SRG_HOST=0` leaves the graph branch to libtorch (a diagnostic switch,
/// docs/seg.md, read when a model is prepared).
pub(super) fn enabled() -> bool {
    std::env::var("USVIEW_SRG_HOST").map_or(true, |v| v.trim() != "0")
}

/// How the scores are formed for one geometry.
#[derive(Debug)]
enum Scores {
    /// The offsets are differences of node coordinates: `shift[p][k] = a_theta[k] theta_p +
    /// a_r[k] r_p` joins `u_p` and leaves `v_q`.
    Separable { shift: Vec<f32>, weights: SeparablePairs },
    /// Some offset wraps around: the general fused loop.
    General(PairWeights),
}

/// The local relation scorer's part of a [`HostStage`].
#[derive(Debug)]
struct Scorer {
    /// `(C, 2d)`: `[A^T | B^T]`.
    uv: Packed,
    d: usize,
    scores: Scores,
}

/// Everything a frozen module's graph branch needs for one node geometry, packed once.
#[derive(Debug)]
pub(super) struct HostStage {
    n: usize,
    c: usize,
    heads: usize,
    /// `(C, C)`: `W_g`'s columns of `G`, transposed.
    w_g: Packed,
    /// `(N, C)`: `P_g W_g,P^T` (zeros with the global encoding off).
    polar_term: Vec<f32>,
    /// `None` for `local = identity` (`A = I`).
    scorer: Option<Scorer>,
    /// `(C, H C)`: the heads' `W_h` side by side.
    w_v: Packed,
    /// `(2C, C)` and the fusion conv's bias: `[W_f,X | W_f,Y W_o]^T`, or with the residual
    /// conv joined where [`Self::whole`].
    fuse: Packed,
    whole: bool,
}

/// The frozen weights and geometry a [`HostStage`] is built from, all fp32 host data in PyTorch
/// layouts (see [`super::Srg`]'s module docs).
pub(super) struct StageInputs<'a> {
    pub n: usize,
    pub c: usize,
    pub heads: usize,
    /// `(C, C + 2)` or `(C, C)`.
    pub w_g: &'a [f32],
    /// `(N, 2)`: `[r, theta]` of each node.
    pub polar: &'a [f32],
    /// The scorer's `W_a` `(d, 2C + 2)`, `w_b` `(d,)`, the offsets `dtheta`, `dr` `(N, N)` each and
    /// the offset bias `(N, N)`; `None` for `local = identity`.
    pub scorer: Option<ScorerInputs<'a>>,
    /// `(H C, C)`.
    pub w_v: &'a [f32],
    /// `(C, C)`.
    pub w_o: &'a [f32],
    /// `(C, 2C)` and `(C,)`.
    pub fuse_w: &'a [f32],
    pub fuse_b: &'a [f32],
    /// The residual conv's `(C, C)` and `(C,)`, where the lattice is the feature map itself
    /// (`X_down = X`): the stage then gives the module's output.
    pub residual: Option<(&'a [f32], &'a [f32])>,
}

/// See [`StageInputs::scorer`].
pub(super) struct ScorerInputs<'a> {
    pub w_a: &'a [f32],
    pub w_b: &'a [f32],
    pub dtheta: &'a [f32],
    pub dr: &'a [f32],
    pub bias: &'a [f32],
}

/// `(rows, cols)` row-major `m` transposed.
fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

/// Largest gap between an offset and the difference of its node coordinates for which the
/// offsets count as differences (radians or depth fractions, in fp32).
const SEPARABLE_TOLERANCE: f32 = 1e-5;

impl HostStage {
    /// Packs the weights and the geometry's terms.
    ///
    /// # Panics
    /// If a slice's length does not match `n`, `c` and `heads`.
    pub(super) fn new(x: &StageInputs) -> Self {
        Self::build(x, true)
    }

    /// [`Self::new`] with the general scorer loop even where the offsets separate (tests).
    #[cfg(test)]
    pub(super) fn new_general(x: &StageInputs) -> Self {
        Self::build(x, false)
    }

    fn build(x: &StageInputs, allow_separable: bool) -> Self {
        let (n, c, heads) = (x.n, x.c, x.heads);
        let c_g = x.w_g.len() / c;
        assert!(c_g == c || c_g == c + 2, "W_g is (C, C) or (C, C + 2)");
        assert_eq!(x.polar.len(), 2 * n, "P_g is (N, 2)");
        // X~ = ReLU(G W_g,G^T + P_g W_g,P^T): the first columns packed, the last two cached
        let w_g_cols: Vec<f32> = (0..c).flat_map(|o| x.w_g[o * c_g..o * c_g + c].to_vec()).collect();
        let w_g = Packed::new(&transpose(&w_g_cols, c, c), 1, c, c, None);
        let mut polar_term = vec![0f32; n * c];
        if c_g == c + 2 {
            for p in 0..n {
                let (r, theta) = (x.polar[2 * p], x.polar[2 * p + 1]);
                for o in 0..c {
                    polar_term[p * c + o] = x.w_g[o * c_g + c] * r + x.w_g[o * c_g + c + 1] * theta;
                }
            }
        }
        let scorer = x
            .scorer
            .as_ref()
            .map(|s| Scorer::new(s, x.polar, n, c, allow_separable));
        assert_eq!(x.w_v.len(), heads * c * c, "W_v is (H C, C)");
        let w_v = Packed::new(&transpose(x.w_v, heads * c, c), 1, c, heads * c, None);
        // [W_f,X | W_f,Y W_o], in f64 for the product
        assert!(x.w_o.len() == c * c && x.fuse_w.len() == 2 * c * c && x.fuse_b.len() == c);
        let mut fused = vec![0f32; c * 2 * c]; // (C, 2C)
        for o in 0..c {
            let row = &x.fuse_w[o * 2 * c..(o + 1) * 2 * c];
            fused[o * 2 * c..o * 2 * c + c].copy_from_slice(&row[..c]);
            for i in 0..c {
                let s: f64 = (0..c).map(|j| row[c + j] as f64 * x.w_o[j * c + i] as f64).sum();
                fused[o * 2 * c + c + i] = s as f32;
            }
        }
        let mut bias = x.fuse_b.to_vec();
        if let Some((w_r, b_r)) = x.residual {
            assert!(
                w_r.len() == c * c && b_r.len() == c,
                "the residual conv is (C, C) and (C,)"
            );
            for o in 0..c {
                for i in 0..c {
                    fused[o * 2 * c + i] += w_r[o * c + i];
                }
                bias[o] += b_r[o];
            }
        }
        let fuse = Packed::new(&transpose(&fused, c, 2 * c), 1, 2 * c, c, Some(&bias));
        Self {
            n,
            c,
            heads,
            w_g,
            polar_term,
            scorer,
            w_v,
            fuse,
            whole: x.residual.is_some(),
        }
    }

    /// Whether [`Self::forward`] gives the module's output (the residual conv joined), not `Z`.
    pub(super) fn whole(&self) -> bool {
        self.whole
    }

    /// Nodes `N` of the geometry.
    pub(super) fn nodes(&self) -> usize {
        self.n
    }

    /// Whether the scores take the separable form (for tests).
    #[cfg(test)]
    pub(super) fn separable(&self) -> Option<bool> {
        self.scorer
            .as_ref()
            .map(|s| matches!(s.scores, Scores::Separable { .. }))
    }

    /// `Z`, or the module's output where [`Self::whole`], `(B N, C)` into `out`, from the pooled
    /// nodes `g` `(B N, C)` (channels-last `X_down`), on `threads` threads of libtorch's team.
    ///
    /// # Panics
    /// If `g` or `out` is not `batch` times `(N, C)`.
    pub(super) fn forward(&self, g: &[f32], batch: usize, threads: usize, out: &mut [f32]) {
        let (n, c) = (self.n, self.c);
        let rows = batch * n;
        assert!(g.len() == rows * c && out.len() == rows * c, "G and Z are (B N, C)");
        let kernel = Kernel::for_this_cpu();
        let mut xt = vec![0f32; rows * c];
        matmul(kernel, &self.w_g, (g, c), rows, &mut xt, false, threads);
        for (row, x) in xt.chunks_exact_mut(c).enumerate() {
            let polar = &self.polar_term[(row % n) * c..(row % n + 1) * c];
            for (x, p) in x.iter_mut().zip(polar) {
                *x = (*x + p).max(0.0);
            }
        }
        let ax = match &self.scorer {
            Some(s) => s.attend(kernel, &xt, batch, n, c, threads),
            None => xt,
        };
        // M = sum_h ReLU(A X~ W_h), written beside X_down as the fusion conv's input
        let hc = self.heads * c;
        let mut av = vec![0f32; rows * hc];
        matmul(kernel, &self.w_v, (&ax, c), rows, &mut av, false, threads);
        let mut zin = vec![0f32; rows * 2 * c];
        for ((z, g), av) in zin
            .chunks_exact_mut(2 * c)
            .zip(g.chunks_exact(c))
            .zip(av.chunks_exact(hc))
        {
            z[..c].copy_from_slice(g);
            let m = &mut z[c..];
            for head in av.chunks_exact(c) {
                for (m, &v) in m.iter_mut().zip(head) {
                    *m += v.max(0.0);
                }
            }
        }
        matmul(kernel, &self.fuse, (&zin, 2 * c), rows, out, false, threads);
    }
}

impl Scorer {
    fn new(s: &ScorerInputs, polar: &[f32], n: usize, c: usize, allow_separable: bool) -> Self {
        let d = s.w_b.len();
        let width = 2 * c + 2;
        assert_eq!(s.w_a.len(), d * width, "W_a is (d, 2C + 2)");
        assert!(s.dtheta.len() == n * n && s.dr.len() == n * n && s.bias.len() == n * n);
        // [A^T | B^T]: (C, 2d)
        let mut uv = vec![0f32; c * 2 * d];
        for k in 0..d {
            for i in 0..c {
                uv[i * 2 * d + k] = s.w_a[k * width + i];
                uv[i * 2 * d + d + k] = s.w_a[k * width + c + i];
            }
        }
        let w_theta: Vec<f32> = (0..d).map(|k| s.w_a[k * width + 2 * c]).collect();
        let w_r: Vec<f32> = (0..d).map(|k| s.w_a[k * width + 2 * c + 1]).collect();
        let (r, theta) = (|p: usize| polar[2 * p], |p: usize| polar[2 * p + 1]);
        let separable = allow_separable
            && (0..n * n).all(|i| {
                let (p, q) = (i / n, i % n);
                (s.dtheta[i] - (theta(p) - theta(q))).abs() <= SEPARABLE_TOLERANCE
                    && (s.dr[i] - (r(p) - r(q))).abs() <= SEPARABLE_TOLERANCE
            });
        let scores = if separable {
            let shift = (0..n * d)
                .map(|i| w_theta[i % d] * theta(i / d) + w_r[i % d] * r(i / d))
                .collect();
            Scores::Separable {
                shift,
                weights: SeparablePairs {
                    n,
                    d,
                    w_b: s.w_b.to_vec(),
                    bias: s.bias.to_vec(),
                },
            }
        } else {
            Scores::General(PairWeights {
                n,
                d,
                w_theta,
                w_r,
                w_b: s.w_b.to_vec(),
                dtheta: s.dtheta.to_vec(),
                dr: s.dr.to_vec(),
                bias: s.bias.to_vec(),
            })
        };
        Self {
            uv: Packed::new(&uv, 1, c, 2 * d, None),
            d,
            scores,
        }
    }

    /// `A X~` `(B N, C)` for `X~` `(B N, C)`.
    fn attend(&self, kernel: Kernel, xt: &[f32], batch: usize, n: usize, c: usize, threads: usize) -> Vec<f32> {
        let (rows, d) = (batch * n, self.d);
        let mut uv = vec![0f32; rows * 2 * d];
        matmul(kernel, &self.uv, (xt, c), rows, &mut uv, false, threads);
        // u (B, N, d) and v transposed (B, d, N), shifted where the offsets separate
        let shift = match &self.scores {
            Scores::Separable { shift, .. } => Some(shift),
            Scores::General(_) => None,
        };
        let mut u = vec![0f32; rows * d];
        let mut v_t = vec![0f32; rows * d];
        for (row, uv) in uv.chunks_exact(2 * d).enumerate() {
            let (b, p) = (row / n, row % n);
            for k in 0..d {
                let s = shift.map_or(0.0, |s| s[p * d + k]);
                u[row * d + k] = uv[k] + s;
                v_t[(b * d + k) * n + p] = uv[d + k] - s;
            }
        }
        let mut a = vec![0f32; rows * n];
        match &self.scores {
            Scores::Separable { weights, .. } => pairs::separable_scores(&u, &v_t, weights, batch, &mut a, threads),
            Scores::General(weights) => pairs::fused_scores(&u, &v_t, weights, batch, &mut a),
        }
        softmax_rows(&mut a, n);
        let mut ax = vec![0f32; rows * c];
        for b in 0..batch {
            let x_b = Packed::new(&xt[b * n * c..(b + 1) * n * c], 1, n, c, None);
            let a_b = &a[b * n * n..(b + 1) * n * n];
            matmul(
                kernel,
                &x_b,
                (a_b, n),
                n,
                &mut ax[b * n * c..(b + 1) * n * c],
                false,
                threads,
            );
        }
        ax
    }
}
