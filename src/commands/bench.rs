//! `usview bench`: the hot paths against baselines measured in the same run (ratios, not lone
//! absolute times). Run on an idle machine; every figure in docs/benchmarks.md names this command.
use crate::sim::{ProbePose, SectorGeometry, Slicer};
use crate::volume::phantom::{generate, PhantomConfig};
use crate::volume::reference::{reference_a4c, ReferenceConfig};
use crate::volume::{axis_aligned_affine, LabelVolume};
use anyhow::{bail, Context, Result};
use nalgebra::Point3;
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

/// Benchmark the slicer (vs scipy / numpy), the renderer, and more as they land.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// What to measure.
    #[arg(value_enum, default_value = "all")]
    pub what: Which,
    /// Repetitions per measurement (median reported).
    #[arg(long, default_value_t = 300)]
    pub repeats: usize,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// `seg`: segmenter weights to time (repeatable; default: the shipped ones that exist).
    #[arg(long = "seg-weights")]
    pub seg_weights: Vec<PathBuf>,
    #[command(flatten)]
    pub threads: super::args::Threads,
    /// `seg`: where the segmenters run (cuda: the three precisions on the GPU, against
    /// Ultralytics `predict` on the same GPU).
    #[command(flatten)]
    pub device: super::args::DeviceArg,
    /// `seg`: Python of an Ultralytics environment for the baseline (default
    /// $USVIEW_ULTRALYTICS_PYTHON, else ~/.cache/usview/ultralytics/bin/python; skipped if absent).
    #[arg(long)]
    pub ultralytics_python: Option<PathBuf>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum Which {
    All,
    Slice,
    Render,
    /// Segmenter end to end (letterbox → model → NMS → masks → class map) per precision, on frames
    /// at each model's input size, against Ultralytics `predict` of the plain model's weights on
    /// its frames, timed before and after ours.
    Seg,
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--json", a.json.as_deref())],
        &a.seg_weights
            .iter()
            .flat_map(|w| crate::util::with_sidecars(w))
            .collect::<Vec<_>>(),
    )?;
    if a.repeats == 0 {
        bail!("--repeats must be >= 1");
    }
    let mut out = serde_json::Map::new();
    if matches!(a.what, Which::All | Which::Slice) {
        out.insert("slice".into(), bench_slice(a.repeats)?);
    }
    if matches!(a.what, Which::All | Which::Render) {
        out.insert("render".into(), bench_render(a.repeats.min(200))?);
    }
    if matches!(a.what, Which::All | Which::Seg) {
        out.insert("seg".into(), bench_seg(&a)?);
    }
    if let Some(p) = &a.json {
        crate::util::write_atomic(p, serde_json::to_string_pretty(&out)?.as_bytes())?;
    }
    Ok(())
}

/// A 160³ u8 volume: phantom seed 1 resampled at 1.4 mm around the heart, and its reference pose
/// (oblique to the voxel axes).
pub fn bench_volume() -> Result<(LabelVolume, ProbePose)> {
    let src = generate(1, &PhantomConfig::default());
    let pose = reference_a4c(&src, &ReferenceConfig::default())?.pose;
    let n = 160usize;
    let s = 1.4;
    let c = src.voxel_to_world(&Point3::new(
        src.dims[0] as f64 / 2.0,
        src.dims[1] as f64 / 2.0,
        src.dims[2] as f64 / 2.0,
    ));
    let origin = [
        c.x - s * n as f64 / 2.0,
        c.y - s * n as f64 / 2.0,
        c.z - s * n as f64 / 2.0,
    ];
    let aff = axis_aligned_affine([s; 3], origin);
    let mut data = vec![0u8; n * n * n];
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let w = aff.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                data[i + n * (j + n * k)] = src.sample_world(&w);
            }
        }
    }
    Ok((LabelVolume::new([n; 3], data, aff)?, pose))
}

fn bench_slice(repeats: usize) -> Result<serde_json::Value> {
    tch::set_num_threads(1);
    let (vol, pose) = bench_volume()?;
    let dir = tempfile_dir()?;
    let vol_path = dir.join("vol.raw");
    std::fs::write(&vol_path, &vol.data)?;
    let mut results = Vec::new();
    for size in [256usize, 128] {
        let g = SectorGeometry::with_size(size, size);
        let slicer = Slicer::new(g);
        let mut buf = vec![0u8; size * size];
        for _ in 0..20 {
            slicer.slice_into(&vol, &pose, &mut buf);
        }
        let ts: Vec<f64> = (0..repeats)
            .map(|_| {
                let t = Instant::now();
                slicer.slice_into(&vol, &pose, &mut buf);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        let ours = crate::util::median(ts);
        let checksum: u64 = buf.iter().map(|&v| v as u64).sum();
        // Same plane, voxel coordinates per pixel for the Python baselines.
        let m = vol.voxel_from_world * pose.world_from_probe.to_homogeneous();
        let mut coords = Vec::with_capacity(size * size * 3);
        for i in 0..size {
            for j in 0..size {
                let (x, z) = g.pixel_to_probe(i, j);
                let v = m.transform_point(&Point3::new(x, 0.0, z));
                let inside = g.inside_probe(x, z);
                for a in 0..3 {
                    coords.push(if inside { v[a] } else { f64::NAN });
                }
            }
        }
        let coords_path = dir.join(format!("coords{size}.f64"));
        std::fs::write(
            &coords_path,
            coords.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>(),
        )?;
        let py = crate::util::python();
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/bench_slice.py");
        let o = std::process::Command::new(&py)
            .args([script, vol_path.to_str().unwrap_or_default(), "160", "160", "160"])
            .arg(&coords_path)
            .args([size.to_string(), size.to_string(), repeats.to_string()])
            .env("OMP_NUM_THREADS", "1")
            .env("OPENBLAS_NUM_THREADS", "1")
            .output()
            .with_context(|| format!("running {py} {script}"))?;
        let baseline: Option<serde_json::Value> = if o.status.success() {
            serde_json::from_slice(&o.stdout).ok()
        } else {
            None
        };
        let take_coords = baseline
            .as_ref()
            .and_then(|b| b["numpy_take_coords"]["median_ms"].as_f64());
        let (scipy, take) = match &baseline {
            Some(b) => {
                for k in ["scipy_map_coordinates", "numpy_take"] {
                    let cs = b[k]["checksum"].as_u64().unwrap_or(0);
                    if cs != checksum {
                        eprintln!("warning: {k} checksum {cs} differs from ours {checksum} (boundary rounding)");
                    }
                }
                (
                    b["scipy_map_coordinates"]["median_ms"].as_f64(),
                    b["numpy_take"]["median_ms"].as_f64(),
                )
            }
            None => {
                eprintln!(
                    "warning: Python baselines unavailable ({}); source scripts/env.sh first",
                    String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("no output")
                );
                (None, None)
            }
        };
        println!(
            "slice {size}x{size} (160^3 u8, oblique plane, 1 thread): usview {:.4} ms | scipy map_coordinates {} | \
             numpy take, flat indices {} | numpy take, integer coordinates {}",
            ours,
            scipy
                .map(|s| format!("{s:.4} ms ({:.1}x ours)", s / ours))
                .unwrap_or("n/a".into()),
            take.map(|s| format!("{s:.4} ms ({:.2}x ours)", s / ours))
                .unwrap_or("n/a".into()),
            take_coords
                .map(|s| format!("{s:.4} ms ({:.2}x ours)", s / ours))
                .unwrap_or("n/a".into()),
        );
        results.push(
            json!({"size": size, "usview_ms": ours, "scipy_ms": scipy, "numpy_take_ms": take,
            "numpy_take_coords_ms": take_coords,
            "speedup_vs_scipy": scipy.map(|s| s / ours), "speedup_vs_numpy_take": take.map(|s| s / ours),
            "speedup_vs_numpy_take_coords": take_coords.map(|s| s / ours)}),
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(json!(results))
}

fn bench_render(frames: usize) -> Result<serde_json::Value> {
    use crate::sim::{Action, RenderConfig, Renderer};
    let vol = generate(1, &PhantomConfig::default());
    let pose0 = reference_a4c(&vol, &ReferenceConfig::default())?.pose;
    let g = SectorGeometry::default();
    let slicer = Slicer::new(g);
    let mut r = Renderer::new(g, RenderConfig::default())?;
    let mut out = vec![0u8; g.height * g.width];
    let poses: Vec<_> = (0..frames)
        .map(|k| pose0.apply(Action((k % 6) as u8), (k % 5) as f64 * 0.2f64.to_radians()))
        .collect();
    for p in poses.iter().take(10) {
        r.render(&vol, p, 1, &mut out);
    }
    let ts: Vec<f64> = poses
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let t = Instant::now();
            r.render(&vol, p, k as u64, &mut out);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let ms = crate::util::median(ts);
    // Baseline in the same run: the label slice alone at the same size.
    let ts: Vec<f64> = poses
        .iter()
        .map(|p| {
            let t = Instant::now();
            slicer.slice_into(&vol, p, &mut out);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let slice_ms = crate::util::median(ts);
    println!(
        "render 256x256 B-mode (1 thread): {ms:.3} ms median over {frames} frames (target <= 10 ms); label slice alone {slice_ms:.4} ms"
    );
    Ok(json!({"size": 256, "render_ms": ms, "label_slice_ms": slice_ms, "frames": frames}))
}

/// `n` test-like B-mode frames at `size` x `size`: phantom 106 (a test seed) around its reference
/// view, rotated by up to 20 deg (a mix of complete and partial views, as the closed loop sees);
/// the same views at every size (the same seeds, the sector scaled with the frame).
fn seg_bench_frames(n: usize, size: usize) -> Result<Vec<u8>> {
    use crate::sim::{RenderConfig, Renderer};
    use nalgebra::UnitQuaternion;
    use rand::RngExt;
    let vol = generate(106, &PhantomConfig::default());
    let pose0 = reference_a4c(&vol, &ReferenceConfig::default())?.pose;
    let g = SectorGeometry::with_size(size, size);
    let mut r = Renderer::new(g, RenderConfig::default())?;
    let mut rng = crate::util::rng(5, 0);
    let mut frames = vec![0u8; n * g.height * g.width];
    for (k, out) in frames.chunks_mut(g.height * g.width).enumerate() {
        let axis = crate::util::random_axis(&mut rng);
        let mut iso = pose0.world_from_probe;
        iso.rotation *= UnitQuaternion::from_axis_angle(&axis, rng.random_range(0.0f64..20.0).to_radians());
        r.render(&vol, &ProbePose::new(iso), k as u64, out);
    }
    Ok(frames)
}

fn ultralytics_python(a: &Args) -> PathBuf {
    a.ultralytics_python
        .clone()
        .or_else(|| std::env::var_os("USVIEW_ULTRALYTICS_PYTHON").map(PathBuf::from))
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/usview/ultralytics/bin/python")))
        .unwrap_or_else(|| PathBuf::from("python3"))
}

/// Ultralytics `predict` on the frames (scripts/seg_parity.py predict-bench); `None` with a
/// warning when that environment is missing or fails.
fn ultralytics_predict_ms(
    a: &Args,
    device: tch::Device,
    weights: &std::path::Path,
    frames: &std::path::Path,
    scale: &str,
    nc: usize,
) -> Option<f64> {
    let py = ultralytics_python(a);
    // the checkout it was built in, else ./scripts (a binary built elsewhere, run from a copy of
    // the repository: scripts/device_check.sh)
    let built = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/seg_parity.py"));
    let script = if built.is_file() {
        built
    } else {
        std::path::Path::new("scripts/seg_parity.py")
    };
    let o = std::process::Command::new(&py)
        .arg(script)
        .args(["predict-bench", "--weights"])
        .arg(weights)
        .arg("--frames")
        .arg(frames)
        .args([
            "--threads",
            &a.threads.threads.to_string(),
            "--scale",
            scale,
            "--nc",
            &nc.to_string(),
            "--device",
            &match device {
                tch::Device::Cuda(i) => format!("cuda:{i}"),
                _ => "cpu".into(),
            },
        ])
        .output();
    match o {
        Ok(o) if o.status.success() => {
            // the last JSON line (Ultralytics may print notices on stdout before it)
            let out = String::from_utf8_lossy(&o.stdout);
            let v = out
                .lines()
                .rev()
                .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok());
            if v.is_none() {
                eprintln!("warning: Ultralytics baseline printed no result ({})", py.display());
            }
            v?["median_ms"].as_f64()
        }
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr);
            eprintln!(
                "warning: Ultralytics baseline failed ({}): {}",
                py.display(),
                err.lines().last().unwrap_or("")
            );
            None
        }
        Err(e) => {
            eprintln!("warning: Ultralytics baseline unavailable ({}: {e})", py.display());
            None
        }
    }
}

fn bench_seg(a: &Args) -> Result<serde_json::Value> {
    use crate::seg::{Precision, Segmenter};
    let device = a.device.resolve()?;
    a.threads.apply()?;
    let weights: Vec<PathBuf> = if a.seg_weights.is_empty() {
        crate::acquire::DEFAULT_SEG_WEIGHTS
            .iter()
            .map(PathBuf::from)
            .filter(|p| p.is_file())
            .collect()
    } else {
        a.seg_weights.clone()
    };
    if weights.is_empty() {
        if a.what == Which::All {
            eprintln!("bench: no segmenter weights: seg skipped");
            return Ok(serde_json::Value::Null);
        }
        bail!("bench seg: no segmenter weights (pass --seg-weights)");
    }
    let n = a.repeats.clamp(10, 100);
    // the machine's facts, read once: printed here and recorded in every row
    let cpu = crate::util::cpu_summary();
    let (simd, allocator) = (crate::util::simd::level().name(), crate::util::libtorch_allocator());
    let purge_ms = crate::util::alloc::purge_delay_ms();
    if device != tch::Device::Cpu {
        println!("seg: on {device:?} ({} CUDA device(s) seen)", tch::Cuda::device_count());
    }
    println!(
        "seg: CPU {cpu}; our kernels (SiLU, SRG pair loop, Winograd, NHWC convolutions): {simd}; libtorch's allocator: {allocator} (purge delay {purge_ms} ms)"
    );
    let dir = tempfile_dir()?;
    let mut rows = Vec::new();
    // The baseline in the same run: Ultralytics `predict` on the first plain model's weights (only
    // a plain model loads into Ultralytics' graph), on frames at that model's size, timed before
    // and again after ours; ratios are to the mean of the two, so a VM whose speed drifts during
    // the run moves the baseline with it. SRG models are compared with it too (issue 13: SRG at
    // half of Ultralytics' plain model). Each of our models gets frames at its own input size,
    // as `acquire` renders them: a model trained at 224 px is timed on 224-px frames.
    let configs: Vec<_> = weights
        .iter()
        .map(|w| {
            Ok((
                w,
                crate::seg::load_model_config(&crate::seg::WeightsPath::resolve(w)?.config)?,
            ))
        })
        .collect::<Result<_, crate::seg::WeightsError>>()?;
    // what `--precision auto` runs each model in here (timed once per machine and cached)
    let autos: Vec<crate::seg::auto::AutoChoice> = configs
        .iter()
        .map(|(w, _)| crate::seg::auto::choose(w, device))
        .collect::<Result<_, _>>()?;
    for ((w, _), c) in configs.iter().zip(&autos) {
        println!(
            "seg: --precision auto runs {} in {} here: {}",
            w.display(),
            c.path.name,
            crate::seg::describe_layout(Some(c.path.layout))
        );
        if c.source != crate::seg::auto::Source::Measured {
            // a timing done now has printed its own line
            println!("    {}", c.summary());
        }
    }
    // each input size's frames rendered once (and written for the Ultralytics baseline)
    let mut frames_at: std::collections::BTreeMap<usize, (Vec<u8>, PathBuf)> = Default::default();
    for (_, c) in &configs {
        if let std::collections::btree_map::Entry::Vacant(e) = frames_at.entry(c.imgsz) {
            let frames = seg_bench_frames(n, c.imgsz)?;
            let path = dir.join(format!("frames-{}.u8", c.imgsz));
            std::fs::write(&path, &frames)?;
            e.insert((frames, path));
        }
    }
    let plain = configs.iter().find(|(_, c)| c.srg.is_none());
    let run_baseline = |when: &str| -> Option<f64> {
        let (w, c) = plain?;
        let (_, path) = &frames_at[&c.imgsz];
        let scale = format!("{:?}", c.scale).to_lowercase();
        let ms = ultralytics_predict_ms(a, device, w, path, &scale, c.num_classes)?;
        println!(
            "seg: Ultralytics predict of {} ({} px frames, {when}): {ms:.2} ms/frame",
            w.display(),
            c.imgsz
        );
        Some(ms)
    };
    let before = run_baseline("before ours");
    // every (model, variant) loaded first, then timed in rounds of a few frames each, round-robin:
    // a VM whose speed drifts for tens of seconds at a time moves them all alike, and all of them
    // span the window the two baseline runs bracket (session 34: one-after-the-other runs of the
    // same binary moved the default path's ratio by 0.2 on an AMD EPYC Zen 5 held to AVX2)
    struct Variant {
        model: usize,
        name: String,
        seg: Segmenter,
        times: Vec<f64>,
        instances: usize,
    }
    let mut variants: Vec<Variant> = Vec::new();
    for (model, (w, _)) in configs.iter().enumerate() {
        // each precision as `--precision` runs it, and with the other convolution path where this
        // libtorch has both: "-aten" (ATen's conv2d) where it picks oneDNN's prepacked path,
        // "-prepacked" where it does not, "-direct" (no Winograd) where it runs the 3x3
        // convolutions in Winograd form, and "-kept" (oneDNN's kept primitives where our NHWC
        // kernels run): the choice checked in every run. Those are CPU paths: on a GPU the three
        // precisions alone.
        let mut layouts: Vec<(String, Option<crate::seg::InferLayout>)> = Vec::new();
        for p in [Precision::Exact, Precision::Fp32, Precision::Bf16] {
            let layout = p.layout(device);
            if let Some(l) = layout.filter(|_| device == tch::Device::Cpu) {
                let other = if l.prepacked {
                    l.without_prepacking()
                } else {
                    l.with_prepacking()
                };
                if other != l {
                    let suffix = if l.prepacked { "aten" } else { "prepacked" };
                    layouts.push((format!("{}-{suffix}", p.name()), Some(other)));
                }
                if l.winograd {
                    layouts.push((format!("{}-direct", p.name()), Some(l.without_winograd())));
                }
                if l.nhwc {
                    layouts.push((format!("{}-kept", p.name()), Some(l.without_nhwc())));
                }
                // where oneDNN's AVX-512 path is fp32's, our kernels beside it (what `auto` times)
                if let Some(k) = crate::seg::InferLayout::our_kernels().filter(|k| k.kind == l.kind && *k != l) {
                    layouts.push((format!("{}-kernels", p.name()), Some(k)));
                }
            }
            layouts.push((p.name().to_string(), layout));
        }
        for (name, layout) in layouts {
            variants.push(Variant {
                model,
                name,
                seg: Segmenter::load_in_layout(w, device, layout)?,
                times: Vec::with_capacity(n),
                instances: 0,
            });
        }
    }
    const ROUND_FRAMES: usize = 5;
    println!(
        "seg: {} variants of {} model(s), {n} frames each, interleaved in rounds of {ROUND_FRAMES} timed frames after an untimed one",
        variants.len(),
        configs.len()
    );
    // frame `k` of a variant's model (`size` x `size` grey pixels) and that size
    let frame_of = |v: &Variant, k: usize| {
        let size = configs[v.model].1.imgsz;
        (&frames_at[&size].0[k * size * size..(k + 1) * size * size], size)
    };
    for v in &variants {
        for k in 0..5.min(n) {
            let (frame, size) = frame_of(v, k);
            v.seg.predict(frame, size, size)?;
        }
    }
    for round in 0..n.div_ceil(ROUND_FRAMES) {
        for v in variants.iter_mut() {
            // one untimed frame first: the variant before left the caches holding its own
            // weights, where in the loop a frame follows a frame of the same model (a round's
            // first frame ran 0.8-1.0 ms slower than the other four on a Zen 3, session 37;
            // Ultralytics' frames likewise follow each other after its warm-up)
            let (frame, size) = frame_of(v, round * ROUND_FRAMES);
            v.seg.predict(frame, size, size)?;
            for k in round * ROUND_FRAMES..((round + 1) * ROUND_FRAMES).min(n) {
                let (frame, size) = frame_of(v, k);
                let t = Instant::now();
                let s = v.seg.predict(frame, size, size)?;
                v.times.push(t.elapsed().as_secs_f64() * 1e3);
                v.instances += s.instances.len();
            }
        }
    }
    let mut timed: Vec<(&PathBuf, _, Vec<_>)> = configs.iter().map(|(w, c)| (*w, c, Vec::new())).collect();
    for mut v in variants {
        let size = configs[v.model].1.imgsz;
        let w = configs[v.model].0;
        let ms = crate::util::median(std::mem::take(&mut v.times));
        // stage split, in a separate pass so the timer calls do not touch the median above
        let mut stages = crate::seg::StageTimes::default();
        for k in 0..n {
            v.seg.predict_timed(frame_of(&v, k).0, size, size, Some(&mut stages))?;
        }
        let stages = stages.per_call(n);
        let name = v.name;
        println!(
            "seg {} {name:>14}: {ms:7.2} ms/frame median over {n} frames ({size} px, {} thread(s); {}; {:.1} instances/frame)",
            w.display(),
            a.threads.threads,
            v.seg.layout_description(),
            v.instances as f64 / n as f64,
        );
        println!(
            "    mean split: letterbox {:.2} ms, forward {:.2} ms, NMS + masks {:.2} ms, to source + class map {:.2} ms",
            stages.letterbox_ms, stages.forward_ms, stages.nms_masks_ms, stages.to_source_ms
        );
        timed[v.model].2.push((
            name,
            v.seg.layout_description(),
            ms,
            v.instances as f64 / n as f64,
            stages,
        ));
    }
    let after = run_baseline("after ours");
    // the mean of the two runs, and the stricter reading: the faster of them (Ultralytics' own
    // run-to-run spread on a VM is often larger than the margin to a target; docs/benchmarks.md,
    // session 37)
    let runs: Vec<f64> = [before, after].into_iter().flatten().collect();
    let baseline = (!runs.is_empty()).then(|| runs.iter().sum::<f64>() / runs.len() as f64);
    let fastest = runs.iter().copied().reduce(f64::min);
    if let Some((b, f)) = baseline.zip(fastest) {
        println!(
            "seg: ratios to Ultralytics predict ({b:.2} ms/frame, the mean of the two runs; in brackets to the faster run, {f:.2} ms):"
        );
    }
    for ((w, cfg, per), auto) in timed.into_iter().zip(&autos) {
        // the variant `auto` runs as: the one in the same layout
        let auto_variant = per
            .iter()
            .find(|(_, layout, ..)| *layout == crate::seg::describe_layout(Some(auto.path.layout)))
            .map(|(name, ..)| name.clone());
        if let Some(v) = &auto_variant {
            println!("    {} auto = {v}", w.display());
        }
        let mut by_precision = serde_json::Map::new();
        for (name, layout, ms, instances, stages) in per {
            if let Some((b, f)) = baseline.zip(fastest) {
                println!(
                    "    {} {name:>14} ({} px): {:.2}x ({:.2}x)",
                    w.display(),
                    cfg.imgsz,
                    ms / b,
                    ms / f
                );
            }
            by_precision.insert(
                name,
                json!({"ms": ms, "layout": layout, "instances_per_frame": instances,
                       "ratio_to_ultralytics": baseline.map(|b| ms / b),
                       "ratio_to_faster_ultralytics_run": fastest.map(|f| ms / f), "mean_stage_ms": stages}),
            );
        }
        rows.push(
            json!({"weights": w, "srg": cfg.srg.is_some(), "imgsz": cfg.imgsz, "threads": a.threads.threads,
                         "device": a.device.device,
                         "frames": n, "cpu": cpu, "simd": simd, "allocator": allocator,
                         "auto": crate::seg::describe_layout(Some(auto.path.layout)),
                         "auto_path": auto.path.name, "auto_variant": auto_variant,
                         "auto_source": auto.source, "auto_timings_ms": auto.timings,
                         "allocator_purge_delay_ms": purge_ms,
                         "ultralytics_predict_ms": baseline, "ultralytics_predict_ms_before": before,
                         "ultralytics_predict_ms_after": after,
                         "ultralytics_imgsz": plain.as_ref().map(|(_, c)| c.imgsz), "usview": by_precision}),
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(json!(rows))
}

fn tempfile_dir() -> Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("usview-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}
