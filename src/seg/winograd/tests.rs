//! The Winograd path against an f64 direct convolution, ATen, and itself across instruction sets.
use super::transforms::portable;
#[cfg(target_arch = "x86_64")]
use super::transforms::{avx2, avx512};
use super::*;

/// Direct 3x3 convolution, padding 1, in f64: `(n, c1, h, w)` NCHW in, NCHW out.
fn reference(x: &[f32], wt: &[f32], bias: &[f32], [n, c1, c2, h, w]: [usize; 5]) -> Vec<f64> {
    let mut out = vec![0f64; n * c2 * h * w];
    for b in 0..n {
        for o in 0..c2 {
            for y in 0..h {
                for xx in 0..w {
                    let mut s = bias[o] as f64;
                    for i in 0..c1 {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (yy, xs) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                                if yy < 0 || xs < 0 || yy >= h as isize || xs >= w as isize {
                                    continue;
                                }
                                let xv = x[((b * c1 + i) * h + yy as usize) * w + xs as usize] as f64;
                                s += xv * wt[((o * c1 + i) * 3 + ky) * 3 + kx] as f64;
                            }
                        }
                    }
                    out[((b * c2 + o) * h + y) * w + xx] = s;
                }
            }
        }
    }
    out
}

/// A tensor of `size` with values uniform in `[-scale, scale)`, from a seeded generator.
fn uniform(size: &[usize], seed: u64, scale: f32) -> Tensor {
    use rand::RngExt;
    let mut rng = crate::util::rng(seed, 0);
    let data: Vec<f32> = (0..size.iter().product())
        .map(|_| rng.random_range(-scale..scale))
        .collect();
    Tensor::from_slice(&data).view(size.iter().map(|&s| s as i64).collect::<Vec<_>>().as_slice())
}

/// The transforms on one instruction set, against the f64 reference, for odd sizes and
/// channel counts (tails of every vector width) and batch 2.
///
/// # Safety
/// The kernels run on this CPU.
unsafe fn check_path(name: &str, input: InputFn, output: OutputFn, threads: usize) -> Vec<Vec<f32>> {
    let _g = tch::no_grad_guard();
    let mut results = Vec::new();
    for &(n, c1, c2, h, w) in &[
        (1, 16, 16, 8, 8),
        (2, 3, 5, 7, 9),
        (1, 19, 33, 13, 6),
        (1, 8, 24, 1, 1),
        (1, 32, 16, 14, 14),
    ] {
        // inputs from a local generator (libtorch's is shared with the tests running beside)
        let x = uniform(&[n, c1, h, w], 1, 2.0);
        let wt = uniform(&[c2, c1, 3, 3], 2, 0.5);
        let b = uniform(&[c2], 3, 1.0);
        let win = Winograd::new(&wt, Some(&b), false).expect("3x3 fp32 weights");
        let (xh, wh, bh) = (
            super::super::conv::host_f32(&x),
            super::super::conv::host_f32(&wt),
            super::super::conv::host_f32(&b),
        );
        let want = reference(&xh, &wh, &bh, [n, c1, c2, h, w]);
        // the same steps as `forward`, with this path's transforms
        let nhwc = super::super::conv::host_f32(&x.permute([0, 2, 3, 1]).contiguous());
        let g = Geometry { n, h, w };
        let mut v = vec![0f32; P * g.tiles() * c1];
        run_input(input, &nhwc, g, c1, &mut v, threads);
        let mut m = vec![0f32; P * g.tiles() * c2];
        run_products(gemm::Kernel::for_this_cpu(), &v, &win.u, &mut m, g.tiles(), threads);
        let mut out = vec![0f32; n * h * w * c2];
        run_output(output, &m, g, c2, &win.bias, &mut out, false, threads);
        let scale = want.iter().fold(0f64, |a, v| a.max(v.abs()));
        for b_ in 0..n {
            for o in 0..c2 {
                for y in 0..h {
                    for xx in 0..w {
                        let got = out[((b_ * h + y) * w + xx) * c2 + o] as f64;
                        let r = want[((b_ * c2 + o) * h + y) * w + xx];
                        assert!(
                            (got - r).abs() <= 2e-5 * scale,
                            "{name} {n}x{c1}->{c2} {h}x{w} at ({b_},{o},{y},{xx}): {got} vs {r}"
                        );
                    }
                }
            }
        }
        results.push(out);
    }
    results
}

#[test]
fn every_path_matches_the_f64_reference_and_the_others_bit_for_bit() {
    // SAFETY: plain scalar code.
    let portable = unsafe { check_path("portable", portable::input, portable::output, 1) };
    let mut paths: Vec<(&str, InputFn, OutputFn)> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        use crate::util::simd::{detected, Simd};
        if detected() >= Simd::Avx2 {
            paths.push(("avx2", avx2::input, avx2::output));
        }
        if detected() >= Simd::Avx512 {
            paths.push(("avx512", avx512::input, avx512::output));
        }
    }
    paths.push(("portable", portable::input, portable::output));
    for (name, input, output) in paths {
        // one thread and a team of three (parts that split batches and rows of tiles)
        for threads in [1, 3] {
            // SAFETY: the CPU has the level (checked above).
            let got = unsafe { check_path(name, input, output, threads) };
            assert_eq!(got, portable, "{name} on {threads} thread(s) and portable bits differ");
        }
    }
}

#[test]
fn forward_matches_aten_in_every_memory_format_with_silu() {
    let _g = tch::no_grad_guard();
    tch::manual_seed(3);
    let x = Tensor::randn([2, 24, 11, 10], (Kind::Float, Device::Cpu));
    let wt = Tensor::randn([40, 24, 3, 3], (Kind::Float, Device::Cpu)) * 0.2;
    let b = Tensor::randn([40], (Kind::Float, Device::Cpu));
    let want = x.conv2d(&wt, Some(&b), [1, 1], [1, 1], [1, 1], 1).silu();
    let win = Winograd::new(&wt, Some(&b), true).expect("3x3 fp32 weights");
    for input in [
        x.shallow_clone(),
        super::super::conv::to_channels_last(&x),
        x.slice(1, 0, 24, 1),
    ] {
        let got = win.forward_on(&input, 1).expect("fp32 CPU input");
        assert_eq!(got.size(), want.size());
        let err = (&got - &want).abs().max().double_value(&[]);
        assert!(err < 1e-4, "max error {err}");
        assert_eq!(got.stride()[1], 1, "channels-last out");
    }
    assert!(
        win.forward_on(&x.to_kind(Kind::BFloat16), 1).is_none(),
        "bf16 is refused"
    );
    assert!(
        win.forward_on(&Tensor::zeros([0, 24, 11, 10], (Kind::Float, Device::Cpu)), 1)
            .is_none(),
        "an empty batch goes to the direct form"
    );
    assert!(
        win.forward_on(&x, 2).is_none(),
        "small work on two threads goes to the direct form"
    );
    // enough work for two threads: the transforms split over libtorch's team
    let big = Tensor::randn([1, 24, 100, 120], (Kind::Float, Device::Cpu));
    let want = big.conv2d(&wt, Some(&b), [1, 1], [1, 1], [1, 1], 1).silu();
    let got = win.forward_on(&big, 2).expect("above the parallel threshold");
    assert!((&got - &want).abs().max().double_value(&[]) < 1e-4);
    assert!(
        win.forward_on(&x.slice(1, 0, 20, 1), 1).is_none(),
        "the wrong channel count is refused"
    );
    assert!(Winograd::new(&Tensor::zeros([4, 4, 1, 1], (Kind::Float, Device::Cpu)), None, false).is_none());
}

/// Set in the child process of [`held_to_avx2_layouts_and_model_take_winograd`].
const CHILD: &str = "USVIEW_WINOGRAD_AVX2_CHILD";

#[test]
fn layouts_take_winograd_where_onednn_runs_below_avx512() {
    use super::super::conv::InferLayout;
    use super::super::onednn;
    let fp32 = InferLayout::channels_last(Kind::Float, Device::Cpu);
    let avx512 = onednn::profitable();
    assert_eq!(fp32.winograd, !avx512 && available(Kind::Float));
    if fp32.winograd {
        assert_eq!(
            fp32.prepacked,
            onednn::primitives(Kind::Float),
            "kept primitives beside Winograd"
        );
    }
    if avx512 {
        assert_eq!(fp32.prepacked, onednn::available(Kind::Float));
    }
    assert_eq!(
        fp32.nhwc,
        fp32.winograd && super::super::nhwc::enabled(),
        "our NHWC kernels go with Winograd"
    );
    if std::env::var_os(CHILD).is_some() {
        assert!(!avx512 && fp32.winograd, "held to AVX2, fp32 takes Winograd");
        assert!(fp32.nhwc, "and our NHWC kernels (unless USVIEW_NHWC=0)");
    }
    assert!(
        !InferLayout::channels_last(Kind::BFloat16, Device::Cpu).winograd,
        "fp32 only"
    );
    assert!(!fp32.with_prepacking().winograd && !fp32.with_prepacking().nhwc);
    assert!(!fp32.without_prepacking().nhwc && !fp32.without_nhwc().nhwc);
    assert_eq!(fp32.without_prepacking().winograd, available(Kind::Float));
    assert!(!fp32.without_prepacking().without_winograd().winograd);
}

/// With oneDNN, ATen and our kernels held to AVX2 (child processes: the caps are read once per
/// process), an AVX-512 machine takes the layout an AVX2-only CPU takes, and the prepared
/// model in it (Winograd beside the kept primitives) still matches the unfolded one.
#[test]
#[cfg(target_arch = "x86_64")]
fn held_to_avx2_layouts_and_model_take_winograd() {
    if std::env::var_os(CHILD).is_some() || crate::util::simd::detected() < crate::util::simd::Simd::Avx2 {
        return;
    }
    for test in [
        "seg::winograd::tests::layouts_take_winograd_where_onednn_runs_below_avx512",
        "seg::model::tests::folded_inference_matches_the_trained_model_plain_and_srg",
    ] {
        crate::util::run_test_in_child(
            test,
            &[
                ("ONEDNN_MAX_CPU_ISA", "AVX2"),
                ("ATEN_CPU_CAPABILITY", "avx2"),
                ("USVIEW_MAX_SIMD", "avx2"),
                (CHILD, "1"),
            ],
            &["USVIEW_WINOGRAD", "USVIEW_NHWC"],
        );
    }
}

#[test]
fn applies_only_to_dense_3x3_stride_1_fp32() {
    let spec = super::super::onednn::ConvSpec {
        stride: [1, 1],
        padding: [1, 1],
        groups: 1,
        silu: true,
    };
    let w = |c2: i64, c1: i64, k: i64, kind: Kind| Tensor::zeros([c2, c1, k, k], (kind, Device::Cpu));
    assert!(applies(&w(32, 32, 3, Kind::Float), &spec));
    assert!(!applies(&w(32, 32, 3, Kind::BFloat16), &spec));
    assert!(!applies(&w(32, 32, 1, Kind::Float), &spec));
    assert!(!applies(&w(8, 32, 3, Kind::Float), &spec), "too few output channels");
    assert!(!applies(
        &w(32, 32, 3, Kind::Float),
        &super::super::onednn::ConvSpec { stride: [2, 2], ..spec }
    ));
    assert!(!applies(
        &w(32, 1, 3, Kind::Float),
        &super::super::onednn::ConvSpec { groups: 32, ..spec }
    ));
}
