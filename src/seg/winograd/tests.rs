//! The Winograd path against an f64 direct convolution, ATen, and itself across instruction sets.
use super::transforms::portable;
#[cfg(target_arch = "x86_64")]
use super::transforms::{avx2, avx512};
use super::*;

/// Direct 3x3 convolution, padding 1, stride `st`, in f64: `(n, c1, h, w)` NCHW in, NCHW out
/// (`(n, c2, ho, wo)`).
fn reference(x: &[f32], wt: &[f32], bias: &[f32], [n, c1, c2, h, w]: [usize; 5], st: usize) -> Vec<f64> {
    let (ho, wo) = ((h - 1) / st + 1, (w - 1) / st + 1);
    let mut out = vec![0f64; n * c2 * ho * wo];
    for b in 0..n {
        for o in 0..c2 {
            for y in 0..ho {
                for xx in 0..wo {
                    let mut s = bias[o] as f64;
                    for i in 0..c1 {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (yy, xs) = (
                                    (y * st) as isize + ky as isize - 1,
                                    (xx * st) as isize + kx as isize - 1,
                                );
                                if yy < 0 || xs < 0 || yy >= h as isize || xs >= w as isize {
                                    continue;
                                }
                                let xv = x[((b * c1 + i) * h + yy as usize) * w + xs as usize] as f64;
                                s += xv * wt[((o * c1 + i) * 3 + ky) * 3 + kx] as f64;
                            }
                        }
                    }
                    out[((b * c2 + o) * ho + y) * wo + xx] = s;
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

/// The transforms of one form on one instruction set, against the f64 reference, for odd and
/// even sizes and channel counts (tails of every vector width) and batch 2.
///
/// # Safety
/// The kernels run on this CPU.
unsafe fn check_path(form: Form, name: &str, input: InputFn, output: OutputFn, threads: usize) -> Vec<Vec<f32>> {
    let _g = tch::no_grad_guard();
    let mut results = Vec::new();
    let st = form.stride();
    for &(n, c1, c2, h, w) in &[
        (1, 16, 16, 8, 8),
        (2, 3, 5, 7, 9),
        (1, 19, 33, 13, 6),
        (1, 8, 24, 1, 1),
        (1, 32, 16, 14, 14),
        (1, 16, 17, 18, 20),
    ] {
        // inputs from a local generator (libtorch's is shared with the tests running beside)
        let x = uniform(&[n, c1, h, w], 1, 2.0);
        let wt = uniform(&[c2, c1, 3, 3], 2, 0.5);
        let b = uniform(&[c2], 3, 1.0);
        let win = Winograd::new(form, &wt, Some(&b), false).expect("3x3 fp32 weights");
        let (xh, wh, bh) = (
            super::super::conv::host_f32(&x),
            super::super::conv::host_f32(&wt),
            super::super::conv::host_f32(&b),
        );
        let want = reference(&xh, &wh, &bh, [n, c1, c2, h, w], st);
        // the same steps as `forward`, with this path's transforms
        let nhwc = super::super::conv::host_f32(&x.permute([0, 2, 3, 1]).contiguous());
        let g = Geometry { n, h, w, px: c1, form };
        let (ho, wo, positions) = (g.ho(), g.wo(), form.positions());
        let tiles = g.tiles();
        let (sv, sm) = (position_stride(tiles, c1), position_stride(tiles, c2));
        let mut v = vec![0f32; positions * sv];
        run_input(
            input,
            &nhwc,
            g,
            c1,
            &mut v,
            Slots { first: 0, stride: sv },
            0..tiles,
            threads,
        );
        let mut m = vec![0f32; positions * sm];
        run_products(
            gemm::Kernel::for_this_cpu(),
            (&v, sv),
            &win.u,
            (&mut m, sm),
            tiles,
            threads,
        );
        let mut out = vec![0f32; n * ho * wo * c2];
        let slots = Slots { first: 0, stride: sm };
        let bands = 0..n * g.tiles_y();
        run_output(output, (&m, slots), g, c2, &win.bias, &mut out, bands, false, threads);
        let scale = want.iter().fold(0f64, |a, v| a.max(v.abs()));
        for b_ in 0..n {
            for o in 0..c2 {
                for y in 0..ho {
                    for xx in 0..wo {
                        let got = out[((b_ * ho + y) * wo + xx) * c2 + o] as f64;
                        let r = want[((b_ * c2 + o) * ho + y) * wo + xx];
                        assert!(
                            (got - r).abs() <= 2e-5 * scale,
                            "{form:?} {name} {n}x{c1}->{c2} {h}x{w} at ({b_},{o},{y},{xx}): {got} vs {r}"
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
fn passes_of_one_band_give_the_bits_of_one_pass() {
    let _g = tch::no_grad_guard();
    // batch 2, a map whose rows of tiles end in a partial tile, channels with a vector tail
    let x = uniform(&[2, 19, 41, 10], 4, 2.0);
    let wt = uniform(&[24, 19, 3, 3], 5, 0.5);
    let b = uniform(&[24], 6, 1.0);
    let win = Winograd::new(Form::Stride1, &wt, Some(&b), true).expect("3x3 fp32 weights");
    for threads in [1, 3] {
        let whole = win.in_passes(&x, threads, usize::MAX).expect("fp32 CPU input");
        // the fewest bands per pass (MIN_PASS_TILES, 3 tiles a band): 8, 8, 8, 2 of 2 x 11 bands
        assert_eq!(bands_per_pass(1, 3, Form::Stride1.positions(), 19 + 24), 8);
        let banded = win.in_passes(&x, threads, 1).expect("fp32 CPU input");
        let (a, b) = (
            super::super::conv::host_f32(&whole.contiguous()),
            super::super::conv::host_f32(&banded.contiguous()),
        );
        assert_eq!(a, b, "passes changed the bits on {threads} thread(s)");
    }
}

#[test]
fn position_strides_are_odd_multiples_of_64_bytes_and_hold_the_slots() {
    for (slots, c) in [(16, 128), (4, 256), (49, 64), (1, 3), (196, 64), (7, 19)] {
        let s = position_stride(slots, c);
        assert!(s >= slots * c, "{slots} x {c}: {s}");
        assert!(
            s.is_multiple_of(16) && !(s / 16).is_multiple_of(2),
            "{slots} x {c}: {s}"
        );
        assert!(s < slots * c + 32, "{slots} x {c}: {s} pads more than it needs");
    }
}

#[test]
fn every_path_matches_the_f64_reference_and_the_others_bit_for_bit() {
    use super::polyphase;
    for form in [Form::Stride1, Form::Stride2] {
        let mut paths: Vec<(&str, InputFn, OutputFn)> = Vec::new();
        match form {
            Form::Stride1 => paths.push(("portable", portable::input, portable::output)),
            Form::Stride2 => paths.push(("portable", polyphase::portable::input, polyphase::portable::output)),
        }
        #[cfg(target_arch = "x86_64")]
        {
            use crate::util::simd::{detected, Simd};
            if detected() >= Simd::Avx2 {
                paths.push(match form {
                    Form::Stride1 => ("avx2", avx2::input, avx2::output),
                    Form::Stride2 => ("avx2", polyphase::avx2::input, polyphase::avx2::output),
                });
            }
            if detected() >= Simd::Avx512 {
                paths.push(match form {
                    Form::Stride1 => ("avx512", avx512::input, avx512::output),
                    Form::Stride2 => ("avx512", polyphase::avx512::input, polyphase::avx512::output),
                });
            }
        }
        // SAFETY: plain scalar code.
        let portable = unsafe { check_path(form, "portable", paths[0].1, paths[0].2, 1) };
        for &(name, input, output) in &paths {
            // one thread and a team of three (parts that split batches and rows of tiles)
            for threads in [1, 3] {
                // SAFETY: the CPU has the level (checked above).
                let got = unsafe { check_path(form, name, input, output, threads) };
                assert_eq!(
                    got, portable,
                    "{form:?}: {name} on {threads} thread(s) and portable bits differ"
                );
            }
        }
    }
}

#[test]
fn stride2_forward_matches_aten_with_silu_and_declines_small_outputs() {
    let _g = tch::no_grad_guard();
    tch::manual_seed(4);
    let wt = Tensor::randn([40, 24, 3, 3], (Kind::Float, Device::Cpu)) * 0.2;
    let b = Tensor::randn([40], (Kind::Float, Device::Cpu));
    let win = Winograd::new(Form::Stride2, &wt, Some(&b), true).expect("3x3 fp32 weights");
    // odd and even sizes, partial tiles: 57x64 -> 29x32, 64x66 -> 32x33
    for (h, w) in [(57, 64), (64, 66)] {
        let x = Tensor::randn([2, 24, h, w], (Kind::Float, Device::Cpu));
        let want = x.conv2d(&wt, Some(&b), [2, 2], [1, 1], [1, 1], 1).silu();
        for input in [
            x.shallow_clone(),
            super::super::conv::to_channels_last(&x),
            super::super::nhwc::channels_of_a_wider_map(&x),
        ] {
            let got = win.forward_on(&input, 1).expect("an output of 28 or more");
            assert_eq!(got.size(), want.size());
            let err = (&got - &want).abs().max().double_value(&[]);
            assert!(err < 1e-4, "{h}x{w}: max error {err}");
        }
    }
    let small = Tensor::randn([1, 24, 54, 56], (Kind::Float, Device::Cpu));
    assert!(
        win.forward_on(&small, 1).is_none(),
        "a 27x28 output goes to the direct form"
    );
}

#[test]
fn forward_matches_aten_in_every_memory_format_with_silu() {
    let _g = tch::no_grad_guard();
    tch::manual_seed(3);
    let x = Tensor::randn([2, 24, 11, 10], (Kind::Float, Device::Cpu));
    let wt = Tensor::randn([40, 24, 3, 3], (Kind::Float, Device::Cpu)) * 0.2;
    let b = Tensor::randn([40], (Kind::Float, Device::Cpu));
    let want = x.conv2d(&wt, Some(&b), [1, 1], [1, 1], [1, 1], 1).silu();
    let win = Winograd::new(Form::Stride1, &wt, Some(&b), true).expect("3x3 fp32 weights");
    for input in [
        x.shallow_clone(),
        super::super::conv::to_channels_last(&x),
        x.slice(1, 0, 24, 1),
        super::super::nhwc::channels_of_a_wider_map(&x),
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
    assert!(Winograd::new(
        Form::Stride1,
        &Tensor::zeros([4, 4, 1, 1], (Kind::Float, Device::Cpu)),
        None,
        false
    )
    .is_none());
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
fn applies_only_to_dense_3x3_stride_1_or_2_fp32() {
    let spec = super::super::onednn::ConvSpec {
        stride: [1, 1],
        padding: [1, 1],
        groups: 1,
        silu: true,
    };
    let w = |c2: i64, c1: i64, k: i64, kind: Kind| Tensor::zeros([c2, c1, k, k], (kind, Device::Cpu));
    use super::super::onednn::ConvSpec;
    assert_eq!(applies(&w(32, 32, 3, Kind::Float), &spec), Some(Form::Stride1));
    assert_eq!(applies(&w(32, 32, 3, Kind::BFloat16), &spec), None);
    assert_eq!(applies(&w(32, 32, 1, Kind::Float), &spec), None);
    assert_eq!(
        applies(&w(8, 32, 3, Kind::Float), &spec),
        None,
        "too few output channels"
    );
    let s2 = ConvSpec { stride: [2, 2], ..spec };
    if stride2_enabled() {
        assert_eq!(applies(&w(32, 32, 3, Kind::Float), &s2), Some(Form::Stride2));
    }
    assert_eq!(applies(&w(32, 32, 3, Kind::BFloat16), &s2), None);
    assert_eq!(
        applies(&w(32, 32, 3, Kind::Float), &ConvSpec { stride: [3, 3], ..spec }),
        None
    );
    assert_eq!(
        applies(&w(32, 32, 3, Kind::Float), &ConvSpec { stride: [2, 1], ..spec }),
        None
    );
    assert_eq!(
        applies(&w(32, 1, 3, Kind::Float), &ConvSpec { groups: 32, ..spec }),
        None
    );
}
