use super::*;
use crate::seg::{Precision, SegModelConfig, YoloSeg};
use tch::nn::VarStore;

/// A randomly initialised 64-px YOLO11n-seg with its config beside it.
fn tiny_model(dir: &Path) -> PathBuf {
    let cfg = SegModelConfig::n(3).with_imgsz(64);
    let vs = VarStore::new(Device::Cpu);
    let _m = YoloSeg::new(&vs.root(), &cfg);
    let w = dir.join("m.safetensors");
    crate::seg::save_atomic(&vs, &w).unwrap();
    std::fs::write(
        dir.join("m.toml"),
        "[model]\nscale = \"n\"\nnum_classes = 3\nimgsz = 64\n",
    )
    .unwrap();
    w
}

#[test]
fn the_flag_rule_keeps_a_tie_and_a_clear_winner_replaces_it() {
    assert_eq!(pick(&[10.0]), 0);
    assert_eq!(pick(&[10.0, 9.6]), 0, "4 % faster is within the margin");
    assert_eq!(pick(&[10.0, 9.0]), 1);
    assert_eq!(pick(&[10.0, 12.0, 8.0]), 2);
    assert_eq!(pick(&[8.0, 12.0, 9.0]), 0);
    assert_eq!(pick(&[]), 0);
}

#[test]
fn candidates_start_with_the_flag_rule_and_name_distinct_layouts() {
    let paths = candidates(Device::Cpu);
    assert!(!paths.is_empty());
    assert_eq!(
        Some(paths[0].layout),
        Precision::Auto.layout(Device::Cpu),
        "the flag rule's path first"
    );
    for (i, a) in paths.iter().enumerate() {
        assert!(PATH_NAMES.contains(&a.name));
        assert!(
            paths[i + 1..].iter().all(|b| b.layout != a.layout && b.name != a.name),
            "{paths:?}"
        );
    }
    let kernels = FastPath::named("fp32-kernels", Device::Cpu);
    if crate::util::simd::level() >= crate::util::simd::Simd::Avx2 && super::super::winograd::enabled() {
        let k = kernels.expect("AVX2 + FMA run our kernels");
        assert!(k.layout.winograd && k.layout.kind == Kind::Float);
        assert!(
            paths.contains(&k),
            "our kernels are a candidate wherever they run: {paths:?}"
        );
        if !super::super::onednn::profitable() {
            assert_eq!(paths.len(), 1 + super::super::infer::cpu_has_native_bf16() as usize);
        }
    } else {
        assert!(kernels.is_none());
    }
    let onednn = FastPath::named("fp32-onednn", Device::Cpu).unwrap();
    assert!(!onednn.layout.winograd && !onednn.layout.nhwc && onednn.layout.kind == Kind::Float);
    assert_eq!(
        FastPath::named("bf16", Device::Cpu).unwrap().layout.kind,
        Kind::BFloat16
    );
    assert!(FastPath::named("fp16", Device::Cpu).is_none());
    assert!(FastPath::named("fp32-kernels", Device::Cuda(0)).is_none(), "a CPU path");
}

#[test]
fn one_path_is_not_timed_and_flags_are_not_either() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("auto.toml");
    let one = [FastPath::named("fp32", Device::Cpu).unwrap()];
    let c = choose_among(Path::new("/no/such/weights"), Device::Cpu, &one, &cache, Mode::Cached).unwrap();
    assert_eq!((c.path, c.source), (one[0], Source::Only));
    let two = [
        FastPath::named("fp32-onednn", Device::Cpu).unwrap(),
        FastPath::named("bf16", Device::Cpu).unwrap(),
    ];
    let c = choose_among(Path::new("/no/such/weights"), Device::Cpu, &two, &cache, Mode::Flags).unwrap();
    assert_eq!((c.path, c.source), (two[0], Source::Flags));
    assert!(
        c.timings.is_empty() && !cache.exists(),
        "nothing timed, nothing written"
    );
    let err = choose_among(Path::new("/no/such/weights"), Device::Cpu, &two, &cache, Mode::Cached).unwrap_err();
    assert!(err.to_string().contains("no such weights"), "{err}");
}

#[test]
fn two_paths_are_timed_once_cached_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let w = tiny_model(dir.path());
    let paths = [
        FastPath::named("fp32-onednn", Device::Cpu).unwrap(),
        FastPath::named("bf16", Device::Cpu).unwrap(),
    ];
    let cache = dir.path().join("cache/auto.toml");
    let c = choose_among(&w, Device::Cpu, &paths, &cache, Mode::Fresh).unwrap();
    assert_eq!(c.source, Source::Measured);
    assert_eq!(
        c.timings.iter().map(|t| t.0).collect::<Vec<_>>(),
        ["fp32-onednn", "bf16"]
    );
    assert!(c.timings.iter().all(|t| t.1 > 0.0 && t.1.is_finite()), "{c:?}");
    let ms: Vec<f64> = c.timings.iter().map(|t| t.1).collect();
    assert_eq!(c.path, paths[pick(&ms)]);
    let entries = read_cache(&cache);
    assert_eq!(entries.len(), 1);
    assert_eq!((entries[0].chosen.as_str(), &entries[0].ms), (c.path.name, &ms));
    assert!(
        c.summary().contains("timed now") && c.summary().contains("bf16"),
        "{}",
        c.summary()
    );

    // another process reads it back (the in-process memo is per cache file: a copy stands in)
    let copy = dir.path().join("copy.toml");
    std::fs::copy(&cache, &copy).unwrap();
    let again = choose_among(&w, Device::Cpu, &paths, &copy, Mode::Cached).unwrap();
    assert_eq!((again.path, again.source), (c.path, Source::Cached));
    assert_eq!(again.timings, c.timings);

    // the candidates are part of the key: the same model with the order turned is timed anew
    let turned = [paths[1], paths[0]];
    let other = choose_among(&w, Device::Cpu, &turned, &copy, Mode::Cached).unwrap();
    assert_eq!(other.source, Source::Measured);
    assert_eq!(read_cache(&copy).len(), 2, "both entries kept");

    // a damaged cache is timed around and replaced by a readable one
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "choice = 3\n[[").unwrap();
    let fixed = choose_among(&w, Device::Cpu, &paths, &bad, Mode::Cached).unwrap();
    assert_eq!(fixed.source, Source::Measured);
    assert_eq!(read_cache(&bad).len(), 1);
}

#[test]
fn a_choice_made_at_another_thread_count_is_asked_again_and_followed() {
    let dir = tempfile::tempdir().unwrap();
    let w = tiny_model(dir.path());
    let paths = [
        FastPath::named("fp32-onednn", Device::Cpu).unwrap(),
        FastPath::named("bf16", Device::Cpu).unwrap(),
    ];
    let cache = dir.path().join("auto.toml");
    let ask = |w: &Path, d: Device| choose_among(w, d, &paths, &cache, Mode::Cached);
    // the choice at this count, cached; the count is libtorch's, which this test leaves alone
    let here = ask(&w, Device::Cpu).unwrap();
    assert_eq!(here.source, Source::Measured);
    let now = here.threads;
    let other = *paths.iter().find(|p| **p != here.path).unwrap();
    let stale = |path: FastPath| AutoChoice {
        path,
        threads: now + 1,
        ..here.clone()
    };
    let load = |path: FastPath| {
        let mut seg = Segmenter::load_in_layout(&w, Device::Cpu, Some(path.layout)).unwrap();
        seg.nms.conf_threshold = 0.125;
        seg
    };

    // made at another count for the other path: reloaded in this count's winner, settings kept
    let mut seg = load(other).with_auto_choice(stale(other));
    assert_eq!(seg.follow_thread_count_with(ask).unwrap(), Some(other.name));
    let c = seg.auto_choice().unwrap();
    // (the process's memo answers the second ask: the evidence is the first one's)
    assert_eq!((c.path, c.threads, &c.timings), (here.path, now, &here.timings));
    assert_eq!(seg.model().inference_layout(), Some(here.path.layout));
    assert_eq!(seg.nms.conf_threshold, 0.125);
    // at its own count now: nothing to ask (a chooser that fails shows it is not called)
    let never = |_: &Path, _: Device| -> Result<AutoChoice, WeightsError> { panic!("asked again") };
    assert_eq!(seg.follow_thread_count_with(never).unwrap(), None);

    // the same winner at both counts: the model stays, the evidence is this count's
    let mut seg = load(here.path).with_auto_choice(stale(here.path));
    assert_eq!(seg.follow_thread_count_with(ask).unwrap(), None);
    assert_eq!(seg.auto_choice().unwrap().threads, now);

    // one path, or the flag rule: nothing was timed, so nothing is asked
    for source in [Source::Only, Source::Flags, Source::Fallback] {
        let mut seg = load(other).with_auto_choice(AutoChoice { source, ..stale(other) });
        assert_eq!(seg.follow_thread_count_with(never).unwrap(), None);
        assert_eq!(seg.model().inference_layout(), Some(other.layout));
    }
}

#[test]
fn the_timing_frame_is_fixed() {
    let a = timing_frame(64);
    assert_eq!(a.len(), 64 * 64);
    assert_eq!(a, timing_frame(64));
    let mean = a.iter().map(|&v| v as f64).sum::<f64>() / a.len() as f64;
    assert!((20.0..150.0).contains(&mean), "a grey sector image, not blank: {mean}");
}
