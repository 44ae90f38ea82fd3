//! Our register-blocked fp32 product kernel, shared by the Winograd layers' 36 products
//! (`src/seg/winograd/`) and the NHWC direct convolutions (`src/seg/nhwc.rs`).
//!
//! One call of the kernel computes a block of up to [`MR`] output rows by [`NR`] output channels,
//!
//! ```text
//! c[r][o] = bias[o] + sum over taps t, input channels i of a[r][tap[t] + i] * w[t c1 + i][o]
//! ```
//!
//! with the accumulators in vector registers (twelve AVX2 registers for one panel of six rows;
//! 24 AVX-512 registers for four panels of six rows) and one rank-one update per tap and input
//! channel. A "row" is a tile of a Winograd layer, or an output pixel of a convolution, whose
//! inputs for tap `t` start `tap[t]` floats after its own start `a[r]`. So a 1x1 convolution is
//! one tap and a padded 3x3 convolution nine, with no im2col copy, and a block of rows may span
//! output rows of the image.
//!
//! The weights are packed once per layer ([`Packed`]): per group (a Winograd position, or the one
//! group of a convolution), panels of [`NR`] output channels, each panel `k = taps c1` rows of
//! [`NR`] floats on their own 64-byte cache line, zero past `c2`. Callers sweep one panel over a
//! block of rows that fits L1 ([`sweep`], [`block_rows`]) so the panel stays there too; products
//! of few rows, whose inputs fit in L2, go the other way round, panel by panel over all rows
//! ([`Order::Panels`]), so that each panel is fetched once rather than once per [`MR`] rows (the
//! fp32 frame about 1 % faster on a Zen 3, session 36).
//!
//! Why our own: libtorch's `bmm` (MKL) packs both operands on every call although the weights
//! never change, and its small-matrix paths are slow: on the Winograd product shapes it ran at
//! 57-101 GFLOP/s where this kernel runs at 116-132 (an AMD EPYC Zen 5 held to AVX2, session 33,
//! docs/benchmarks.md).
//!
//! Every path sums in the same order (taps, then input channels) with one rounding per step (a
//! fused multiply-add: in hardware on AVX2, `f32::mul_add` on the portable path), starting from the
//! bias, so every path gives the same bits.

use std::ops::Range;

/// Output channels per panel: two AVX2 vectors.
pub(super) const NR: usize = 16;
/// Rows per register block.
pub(super) const MR: usize = 6;

/// One panel row: [`NR`] output channels of one tap and input channel, on its own cache line.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug)]
pub(super) struct Row([f32; NR]);

/// Weights (and a bias) packed for the kernel.
#[derive(Debug)]
pub(super) struct Packed {
    /// `[group][panel][k]` rows.
    rows: Vec<Row>,
    /// One row per panel; `None` for no bias.
    bias: Option<Vec<Row>>,
    k: usize,
    c2: usize,
}

impl Packed {
    /// `w` laid out `(groups, k, c2)` row-major; `bias` of `c2`.
    pub(super) fn new(w: &[f32], groups: usize, k: usize, c2: usize, bias: Option<&[f32]>) -> Self {
        assert_eq!(w.len(), groups * k * c2, "weights are groups x k x c2");
        let panels = c2.div_ceil(NR);
        let width = |j: usize| NR.min(c2 - j * NR);
        let mut rows = vec![Row([0.0; NR]); groups * panels * k];
        for g in 0..groups {
            for j in 0..panels {
                for kk in 0..k {
                    let from = (g * k + kk) * c2 + j * NR;
                    rows[(g * panels + j) * k + kk].0[..width(j)].copy_from_slice(&w[from..from + width(j)]);
                }
            }
        }
        let bias = bias.map(|b| {
            assert_eq!(b.len(), c2, "a bias per output channel");
            (0..panels)
                .map(|j| {
                    let mut row = Row([0.0; NR]);
                    row.0[..width(j)].copy_from_slice(&b[j * NR..j * NR + width(j)]);
                    row
                })
                .collect()
        });
        Self { rows, bias, k, c2 }
    }

    /// Rows per panel (`taps c1`).
    pub(super) fn k(&self) -> usize {
        self.k
    }

    /// Output channels.
    pub(super) fn c2(&self) -> usize {
        self.c2
    }

    /// Groups (taps or positions), each its own `(k, c2)` matrix.
    pub(super) fn groups(&self) -> usize {
        self.rows.len() / (self.panels() * self.k).max(1)
    }

    fn panels(&self) -> usize {
        self.c2.div_ceil(NR)
    }
}

/// Rows per block for `c1` input channels per tap: a block's input rows of one tap (about 16 KiB)
/// stay in L1 while every panel sweeps them. A multiple of [`MR`].
pub(super) fn block_rows(c1: usize) -> usize {
    ((4096 / c1.max(1)).max(MR) / MR) * MR
}

/// One call of the kernel: `rows <= MR` output rows, row `r` reading its inputs from `a[r]` on
/// (see the module docs), against `cols.div_ceil(NR)` adjacent panels (1, or up to the kernel's
/// [`Kernel::panels`]: each panel's `taps c1` rows after the previous one's, its bias the row after
/// the previous one's); written at `c + r ldc`, channels `0..cols`.
struct Block<'a> {
    rows: usize,
    a: [*const f32; MR],
    taps: &'a [usize],
    /// Input channels per tap.
    c1: usize,
    /// `taps c1` rows.
    panel: *const Row,
    /// Null or one row a panel: the panels' bias.
    bias: *const Row,
    c: *mut f32,
    ldc: usize,
    cols: usize,
}

/// One instruction set's kernel.
type BlockFn = unsafe fn(&Block);

/// The kernel for the level [`crate::util::simd::level`] allows (`USVIEW_MAX_SIMD` caps it), and
/// how many panels one call of it computes. AVX-512 CPUs run these kernels where `--precision
/// auto` times them fastest (`fp32-kernels`, `src/seg/auto.rs`), and in tests and benchmarks.
#[derive(Clone, Copy)]
pub(super) struct Kernel {
    block: BlockFn,
    /// Panels per call: 1, or up to 4 for the AVX-512 kernel (24 of its 32 registers hold the
    /// sums of six rows by four panels; up to two or three a call were 3-4 % slower in the
    /// SRG-YOLO frame on a Zen 5, session 40).
    panels: usize,
}

impl Kernel {
    pub(super) fn for_this_cpu() -> Self {
        use crate::util::simd::{level, Simd};
        match level() {
            #[cfg(target_arch = "x86_64")]
            Simd::Avx512 => Self::AVX512,
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => Self::AVX2,
            _ => Self::portable(),
        }
    }

    #[cfg(target_arch = "x86_64")]
    const AVX2: Self = Self {
        block: avx2::block,
        panels: 1,
    };
    #[cfg(target_arch = "x86_64")]
    const AVX512: Self = Self {
        block: avx512::block,
        panels: 4,
    };

    /// The one-lane kernel (every path's reference).
    pub(super) fn portable() -> Self {
        Self {
            block: portable::block,
            panels: 1,
        }
    }

    /// Every kernel that runs on this CPU, whatever `USVIEW_MAX_SIMD` says, named: the portable
    /// one first (tests hold every other to its bits).
    #[cfg(test)]
    pub(super) fn all_here() -> Vec<(&'static str, Self)> {
        #[allow(unused_mut)]
        let mut all = vec![("portable", Self::portable())];
        #[cfg(target_arch = "x86_64")]
        {
            use crate::util::simd::{detected, Simd};
            if detected() >= Simd::Avx2 {
                all.push(("avx2", Self::AVX2));
            }
            if detected() >= Simd::Avx512 {
                all.push(("avx512", Self::AVX512));
            }
        }
        all
    }
}

/// The loop order of [`sweep`].
#[derive(Clone, Debug)]
pub(super) enum Order {
    /// Register block by register block ([`MR`] rows), each against every panel, so the block's
    /// inputs stay in L1: keep `rows` to about [`block_rows`].
    RowBlocks,
    /// Panel by panel (only these panels), each over all the rows, so that each panel is fetched
    /// from L2 or L3 once and then read from L1, where [`Order::RowBlocks`] fetches all the
    /// weights again for every [`MR`] rows: for products of few rows against many weights, with
    /// the rows' inputs within L2 ([`PANEL_OUTER_INPUT_BYTES`]).
    Panels(Range<usize>),
}

/// `rows` output rows of group `group` of `u`: row `r` reads its inputs at `a_of(r) + taps[t]`
/// and is written at `c + r ldc`, channels `0..c2` (those of the panels in [`Order::Panels`]),
/// plus the bias where `with_bias`, in the loop order `order`. Both orders give every output
/// the same sums in the same order, so the same bits.
///
/// # Safety
/// Every input read (`a_of(r) + taps[t] + i` for `i < k / taps.len()`) and output written lies
/// in live buffers the caller owns for the call; `taps.len()` divides `u.k()`; the panels of
/// [`Order::Panels`] are the weights'.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn sweep(
    kernel: Kernel,
    u: &Packed,
    group: usize,
    a_of: impl Fn(usize) -> *const f32,
    taps: &[usize],
    rows: usize,
    (c, ldc): (*mut f32, usize),
    with_bias: bool,
    order: Order,
) {
    debug_assert!(!taps.is_empty() && u.k.is_multiple_of(taps.len()), "taps x c1 = k");
    // a register block's first row, its row count and its rows' inputs (found once per block)
    let block_of = |r: usize| {
        let n = MR.min(rows - r);
        let a: [*const f32; MR] = std::array::from_fn(|i| a_of(r + i.min(n - 1)));
        (r, n, a)
    };
    let call = |(r, n, a): (usize, usize, [*const f32; MR]), j: usize, panels: usize| {
        block_at(
            kernel,
            u,
            group,
            a,
            n,
            taps,
            (j, panels),
            c.add(r * ldc),
            ldc,
            with_bias,
        )
    };
    match order {
        Order::RowBlocks => {
            for block in (0..rows).step_by(MR).map(block_of) {
                for j in (0..u.panels()).step_by(kernel.panels) {
                    call(block, j, kernel.panels.min(u.panels() - j));
                }
            }
        }
        Order::Panels(panels) => {
            debug_assert!(panels.end <= u.panels(), "panels of the weights");
            let blocks: Vec<_> = (0..rows).step_by(MR).map(block_of).collect();
            let end = panels.end;
            for j in panels.step_by(kernel.panels) {
                for &block in &blocks {
                    call(block, j, kernel.panels.min(end - j));
                }
            }
        }
    }
}

/// `rows` output rows of `u` (group 0, with its bias) written densely at `c` (`u.c2()` floats a
/// row), row `r` reading its inputs at `a_of(r) + taps[t]`, then the SiLU where `silu`, on
/// `threads` threads of libtorch's team. Where the rows' inputs span at most
/// [`PANEL_OUTER_INPUT_BYTES`] (`input_bytes`) and more than one block of `block` rows, panel by
/// panel over all rows ([`Order::Panels`], the panels split over the threads), else in blocks of
/// `block` rows ([`Order::RowBlocks`], the blocks split over the threads, each block's SiLU run
/// while it is in cache). Each row is computed alone, so any split gives the same bits.
///
/// # Safety
/// As [`sweep`] for every row; `c` holds `rows u.c2()` floats that nothing else touches meanwhile.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn product(
    kernel: Kernel,
    u: &Packed,
    a_of: &(dyn Fn(usize) -> *const f32 + Sync),
    taps: &[usize],
    rows: usize,
    (input_bytes, block): (usize, usize),
    c: *mut f32,
    silu: bool,
    threads: usize,
) {
    let (c2, out) = (u.c2, crate::util::omp::SharedMut(c));
    let with_bias = u.bias.is_some();
    if rows > block && input_bytes <= PANEL_OUTER_INPUT_BYTES {
        crate::util::omp::parallel_for(u.panels(), threads, &|panels| {
            // SAFETY: the caller's contract; the parts write disjoint panels' columns.
            unsafe {
                sweep(
                    kernel,
                    u,
                    0,
                    a_of,
                    taps,
                    rows,
                    (out.get(), c2),
                    with_bias,
                    Order::Panels(panels),
                )
            };
        });
        if silu {
            super::act::silu_slice(std::slice::from_raw_parts_mut(c, rows * c2));
        }
        return;
    }
    crate::util::omp::parallel_for(rows.div_ceil(block), threads, &|blocks| {
        for b in blocks {
            let (r0, r1) = (b * block, ((b + 1) * block).min(rows));
            // SAFETY: the caller's contract; the parts write disjoint blocks of rows.
            unsafe {
                let c0 = out.get().add(r0 * c2);
                let order = Order::RowBlocks;
                sweep(
                    kernel,
                    u,
                    0,
                    |r| a_of(r0 + r),
                    taps,
                    r1 - r0,
                    (c0, c2),
                    with_bias,
                    order,
                );
                if silu {
                    super::act::silu_slice(std::slice::from_raw_parts_mut(c0, (r1 - r0) * c2));
                }
            }
        }
    });
}

/// Bytes of a product's input rows (all taps' spans) up to which it runs panel by panel
/// ([`Order::Panels`]): half the L2 of a Zen 3 core, so the rows stay there while every panel
/// passes over them. Larger inputs run block by block ([`sweep`]), whose weights then stay in
/// cache instead.
pub(super) const PANEL_OUTER_INPUT_BYTES: usize = 256 * 1024;

/// One kernel call: `n` rows from `a` against `panels` panels from panel `j` of group `group`
/// (at most the kernel's [`Kernel::panels`]), written at `c` (the block's first row), channels of
/// those panels.
///
/// # Safety
/// As [`sweep`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn block_at(
    kernel: Kernel,
    u: &Packed,
    group: usize,
    a: [*const f32; MR],
    n: usize,
    taps: &[usize],
    (j, panels): (usize, usize),
    c: *mut f32,
    ldc: usize,
    with_bias: bool,
) {
    debug_assert!((1..=kernel.panels).contains(&panels) && j + panels <= u.panels());
    let panel = u.rows.as_ptr().add((group * u.panels() + j) * u.k);
    let bias = match (&u.bias, with_bias) {
        (Some(b), true) => &b[j] as *const Row,
        _ => std::ptr::null(),
    };
    (kernel.block)(&Block {
        rows: n,
        a,
        taps,
        c1: u.k / taps.len(),
        panel,
        bias,
        c: c.add(j * NR),
        ldc,
        cols: (panels * NR).min(u.c2 - j * NR),
    });
}

/// A plain product on the kernel: `c[r][o] = bias[o] + sum_i a[r][i] w[i][o]` (the bias where
/// `u` has one), then `silu` in place where asked, for `rows` rows of `a` given as `(data, row
/// stride)` into the dense rows of `c` (`u.c2()` floats each), group 0 of `u`, on `threads`
/// threads (libtorch's OpenMP team), in the loop order [`product`] picks. Each row is computed
/// alone, so any split gives the same bits.
///
/// # Panics
/// If `a`'s row stride is below `u.k()` or a buffer is too short for `rows` rows.
pub(super) fn matmul(
    kernel: Kernel,
    u: &Packed,
    (a, lda): (&[f32], usize),
    rows: usize,
    c: &mut [f32],
    silu: bool,
    threads: usize,
) {
    if rows == 0 {
        return;
    }
    let input_bytes = ((rows - 1) * lda + u.k) * 4;
    assert!(
        lda >= u.k && a.len() * 4 >= input_bytes,
        "a: {rows} rows of {} inputs",
        u.k
    );
    assert!(c.len() >= rows * u.c2, "c: {rows} rows of {} outputs", u.c2);
    let a_of = |r: usize| a.as_ptr().wrapping_add(r * lda);
    // SAFETY: rows of `a` and `c` lie in the buffers (lengths checked above), and `c` is borrowed
    // mutably; `kernel` runs on this CPU (`Kernel` only hands out those).
    unsafe {
        product(
            kernel,
            u,
            &a_of,
            &[0],
            rows,
            (input_bytes, block_rows(u.k)),
            c.as_mut_ptr(),
            silu,
            threads,
        );
    }
}

/// `$f::<R>(b)` (or `$f::<R, P>(b)`) for the block's row count `R` in `1..=MR`: each count its own
/// monomorphised kernel, with the row loop unrolled.
#[cfg(target_arch = "x86_64")]
macro_rules! by_rows {
    ($b:expr, $f:ident $(, $p:ident)?) => {
        match $b.rows {
            1 => $f::<1 $(, $p)?>($b),
            2 => $f::<2 $(, $p)?>($b),
            3 => $f::<3 $(, $p)?>($b),
            4 => $f::<4 $(, $p)?>($b),
            5 => $f::<5 $(, $p)?>($b),
            _ => $f::<MR $(, $p)?>($b),
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Block, MR, NR};
    use std::arch::x86_64::*;

    /// [`super::BlockFn`] on AVX2 + FMA.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; the pointers as [`super::sweep`] requires.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn block(b: &Block) {
        by_rows!(b, rows_of)
    }

    #[inline(always)]
    unsafe fn rows_of<const R: usize>(b: &Block) {
        let &Block {
            ref a,
            taps,
            c1,
            panel,
            bias,
            c,
            ldc,
            cols,
            ..
        } = b;
        let init = if bias.is_null() {
            [_mm256_setzero_ps(); 2]
        } else {
            let b = bias as *const f32;
            [_mm256_load_ps(b), _mm256_load_ps(b.add(8))]
        };
        let mut acc = [init; R];
        for (t, &off) in taps.iter().enumerate() {
            let at: [*const f32; R] = std::array::from_fn(|r| a[r].add(off));
            let panel = panel.add(t * c1);
            for i in 0..c1 {
                let w = panel.add(i) as *const f32;
                let (w0, w1) = (_mm256_load_ps(w), _mm256_load_ps(w.add(8)));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x = _mm256_broadcast_ss(&*at[r].add(i));
                    acc[0] = _mm256_fmadd_ps(x, w0, acc[0]);
                    acc[1] = _mm256_fmadd_ps(x, w1, acc[1]);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            let out = c.add(r * ldc);
            if cols == NR {
                _mm256_storeu_ps(out, acc[0]);
                _mm256_storeu_ps(out.add(8), acc[1]);
            } else {
                let mut tmp = [0f32; NR];
                _mm256_storeu_ps(tmp.as_mut_ptr(), acc[0]);
                _mm256_storeu_ps(tmp.as_mut_ptr().add(8), acc[1]);
                std::ptr::copy_nonoverlapping(tmp.as_ptr(), out, cols);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Block, MR, NR};
    use std::arch::x86_64::*;

    /// [`super::BlockFn`] on AVX-512F: one 16-lane register a panel and row, up to four panels a
    /// call, the same fused multiply-adds in the same order as the other kernels (so the same bits).
    ///
    /// # Safety
    /// The CPU has AVX-512F; the pointers as [`super::sweep`] requires.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(b: &Block) {
        match b.cols.div_ceil(NR) {
            1 => by_rows::<1>(b),
            2 => by_rows::<2>(b),
            3 => by_rows::<3>(b),
            _ => by_rows::<4>(b),
        }
    }

    /// [`rows_of`] for the block's row count (inlined into [`block`], so in AVX-512).
    #[inline(always)]
    unsafe fn by_rows<const P: usize>(b: &Block) {
        by_rows!(b, rows_of, P)
    }

    #[inline(always)]
    unsafe fn rows_of<const R: usize, const P: usize>(b: &Block) {
        let &Block {
            ref a,
            taps,
            c1,
            panel,
            bias,
            c,
            ldc,
            cols,
            ..
        } = b;
        // each panel's `taps c1` rows follow the previous panel's
        let k = taps.len() * c1;
        let init: [__m512; P] = std::array::from_fn(|p| {
            if bias.is_null() {
                _mm512_setzero_ps()
            } else {
                _mm512_load_ps(bias.add(p) as *const f32)
            }
        });
        let mut acc = [init; R];
        for (t, &off) in taps.iter().enumerate() {
            let at: [*const f32; R] = std::array::from_fn(|r| a[r].add(off));
            let panel = panel.add(t * c1);
            for i in 0..c1 {
                let w: [__m512; P] = std::array::from_fn(|p| _mm512_load_ps(panel.add(p * k + i) as *const f32));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x = _mm512_set1_ps(*at[r].add(i));
                    for p in 0..P {
                        acc[p] = _mm512_fmadd_ps(x, w[p], acc[p]);
                    }
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            let out = c.add(r * ldc);
            for (p, v) in acc.iter().enumerate() {
                let n = cols.saturating_sub(p * NR).min(NR);
                if n == NR {
                    _mm512_storeu_ps(out.add(p * NR), *v);
                } else if n > 0 {
                    _mm512_mask_storeu_ps(out.add(p * NR), ((1u32 << n) - 1) as u16, *v);
                }
            }
        }
    }
}

mod portable {
    use super::{Block, MR, NR};

    /// [`super::BlockFn`] one lane at a time: the same steps as the AVX2 kernel, `mul_add`
    /// rounding once as the fused instruction does.
    ///
    /// # Safety
    /// The pointers as [`super::sweep`] requires.
    pub(super) unsafe fn block(b: &Block) {
        let init = if b.bias.is_null() { [0f32; NR] } else { (*b.bias).0 };
        let mut acc = [init; MR];
        let acc = &mut acc[..b.rows];
        for (t, &off) in b.taps.iter().enumerate() {
            for i in 0..b.c1 {
                let w = &(*b.panel.add(t * b.c1 + i)).0;
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x = *b.a[r].add(off + i);
                    for (s, w) in acc.iter_mut().zip(w) {
                        *s = x.mul_add(*w, *s);
                    }
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            std::ptr::copy_nonoverlapping(acc.as_ptr(), b.c.add(r * b.ldc), b.cols);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    /// Every kernel against an f64 sum, and bit for bit against the portable one: row counts
    /// that leave every remainder of a register block, a partial panel (alone, and last of a call
    /// of two, three or four panels for the AVX-512 kernel), four panels then one, one to three taps, a
    /// row stride wider than the channels, with and without the bias (the second in the panel
    /// order).
    #[test]
    fn kernels_match_an_f64_sum_and_each_other() {
        let kernels = Kernel::all_here();
        for &(rows, c1, c2, taps, lda) in &[
            (1, 16, 16, &[0usize][..], 16),
            (7, 19, 33, &[0, 40, 97][..], 38),
            (13, 300, 5, &[0][..], 300),
            (200, 3, 48, &[0, 3, 6][..], 6),
            (9, 8, 20, &[0, 11][..], 11),
            (6, 5, 60, &[0, 5][..], 5),
            (8, 4, 80, &[0][..], 4),
        ] {
            let mut rng = crate::util::rng(rows as u64, c1 as u64);
            let span = (rows - 1) * lda + taps.iter().max().unwrap() + c1;
            let a: Vec<f32> = (0..span).map(|_| rng.random_range(-1f32..1.0)).collect();
            let w: Vec<f32> = (0..2 * taps.len() * c1 * c2)
                .map(|_| rng.random_range(-1f32..1.0))
                .collect();
            let bias: Vec<f32> = (0..c2).map(|_| rng.random_range(-1f32..1.0)).collect();
            let u = Packed::new(&w, 2, taps.len() * c1, c2, Some(&bias));
            let mut first: Option<Vec<f32>> = None;
            for &(name, kernel) in &kernels {
                for (group, with_bias) in [(0, true), (1, false)] {
                    let mut c = vec![f32::NAN; rows * c2];
                    // SAFETY: the CPU has the level (`Kernel::all_here`); `a` spans every read.
                    let a_of = |r: usize| a.as_ptr().wrapping_add(r * lda);
                    let order = [Order::RowBlocks, Order::Panels(0..c2.div_ceil(NR))][group].clone();
                    unsafe {
                        sweep(
                            kernel,
                            &u,
                            group,
                            a_of,
                            taps,
                            rows,
                            (c.as_mut_ptr(), c2),
                            with_bias,
                            order,
                        )
                    };
                    for r in 0..rows {
                        for o in 0..c2 {
                            let mut want = if with_bias { bias[o] as f64 } else { 0.0 };
                            for (t, off) in taps.iter().enumerate() {
                                for i in 0..c1 {
                                    let wv = w[((group * taps.len() + t) * c1 + i) * c2 + o];
                                    want += a[r * lda + off + i] as f64 * wv as f64;
                                }
                            }
                            let got = c[r * c2 + o] as f64;
                            assert!(
                                (got - want).abs() <= 1e-5 * (taps.len() * c1) as f64,
                                "{name} {rows}x{c1}x{c2} at ({r},{o}): {got} vs {want}"
                            );
                        }
                    }
                    if group == 0 {
                        match &first {
                            None => first = Some(c),
                            Some(f) => assert!(
                                f.iter().zip(&c).all(|(x, y)| x.to_bits() == y.to_bits()),
                                "{name}: bits differ from portable"
                            ),
                        }
                    }
                }
            }
        }
    }

    /// Few rows: `matmul` runs panel by panel ([`Order::Panels`]) and gives the bits of the block
    /// order ([`sweep`] over all rows), with the SiLU, on one thread and a team of three.
    #[test]
    fn panel_order_gives_the_block_orders_bits() {
        let (rows, k, c2) = (97, 70, 40);
        assert!(
            rows > block_rows(k) && rows * k * 4 <= PANEL_OUTER_INPUT_BYTES,
            "the panel order"
        );
        let mut rng = crate::util::rng(5, 6);
        let a: Vec<f32> = (0..rows * k).map(|_| rng.random_range(-1f32..1.0)).collect();
        let w: Vec<f32> = (0..k * c2).map(|_| rng.random_range(-1f32..1.0)).collect();
        let bias: Vec<f32> = (0..c2).map(|_| rng.random_range(-1f32..1.0)).collect();
        let u = Packed::new(&w, 1, k, c2, Some(&bias));
        let kernel = Kernel::for_this_cpu();
        let mut want = vec![0f32; rows * c2];
        // SAFETY: `a` holds rows x k inputs and `want` rows x c2 outputs; the kernel is this CPU's.
        unsafe {
            sweep(
                kernel,
                &u,
                0,
                |r| a.as_ptr().add(r * k),
                &[0],
                rows,
                (want.as_mut_ptr(), c2),
                true,
                Order::RowBlocks,
            )
        };
        crate::seg::act::silu_slice(&mut want);
        for threads in [1, 3] {
            let mut got = vec![f32::NAN; rows * c2];
            matmul(kernel, &u, (&a, k), rows, &mut got, true, threads);
            assert!(
                got.iter().zip(&want).all(|(g, w)| g.to_bits() == w.to_bits()),
                "{threads} threads"
            );
        }
    }
}
