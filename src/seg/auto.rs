//! `--precision auto`: which of this machine's fast paths a model runs in, measured once and
//! cached, not read off a CPU flag.
//!
//! On an AVX-512 CPU up to three paths can run a model, and their order is the core's, not the
//! flags': bf16 through oneDNN (where AVX-512 BF16 is native), fp32 through oneDNN's AVX-512
//! kernels, and fp32 on our own Winograd and NHWC kernels (`src/seg/winograd/`, `src/seg/nhwc.rs`),
//! which halved the frame on an AVX2-only Zen 3 and never ran on AVX-512 CPUs before. A Zen 4
//! runs 512-bit operations in two halves, a Zen 5 or a Xeon in one, AMX multiplies bf16 tiles: no
//! flag says which path wins on a given core (docs/seg.md, "Precision auto"). So where more than
//! one path applies, `auto` times them all on the model it loads, a few interleaved frames each,
//! keeps the fastest, and caches that choice in `auto-precision.toml` of the cache folder
//! ([`crate::util::cache_dir`]) under the CPU, the binary, the model's shape, the thread count and
//! the switches that change the paths. Where only one applies (an AVX2-only CPU: our kernels; no
//! AVX2: ATen's fp32; CUDA: bf16) nothing is timed and nothing is written.
//!
//! `USVIEW_AUTO=flags` skips the timing for the flag rule of [`Precision::layout`](super::Precision::layout),
//! `USVIEW_AUTO=fresh` times again and replaces the cached choice; `USVIEW_AUTO_PATHS` names the
//! candidates (`bf16,fp32-onednn,fp32-kernels`, any that run here) to compare them anywhere.
use super::conv::InferLayout;
use super::infer::Segmenter;
use super::weights::{load_model_config, WeightsError, WeightsPath};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;
use tch::{Device, Kind};

/// A fast path `auto` may pick: its name (as the cache, the logs and `bench seg` print it) and
/// the layout it prepares a model in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FastPath {
    pub name: &'static str,
    pub layout: InferLayout,
}

/// The names [`FastPath::named`] knows.
pub const PATH_NAMES: [&str; 4] = ["bf16", "fp32-onednn", "fp32-kernels", "fp32"];

impl FastPath {
    /// The path called `name` on `device`, where it runs here (`fp32-kernels` needs AVX2 + FMA;
    /// bf16 runs everywhere, emulated and slow without AVX-512 BF16; `fp32` is whatever fp32 layout
    /// the flag rule gives).
    pub fn named(name: &str, device: Device) -> Option<FastPath> {
        let name = PATH_NAMES.into_iter().find(|n| *n == name.trim())?;
        let layout = match name {
            "bf16" => InferLayout::channels_last(Kind::BFloat16, device),
            "fp32" => InferLayout::channels_last(Kind::Float, device),
            _ if device != Device::Cpu => return None,
            "fp32-kernels" => InferLayout::our_kernels()?,
            // where oneDNN runs AVX-512 this is fp32's flag path; below, forced, oneDNN's AVX2
            _ => InferLayout::channels_last(Kind::Float, device).with_prepacking(),
        };
        Some(FastPath { name, layout })
    }
}

/// The paths that apply on `device`, the flag rule's first: bf16 where it is native (or on
/// CUDA), fp32 through oneDNN where oneDNN runs AVX-512, fp32 on our kernels where the CPU has
/// AVX2 + FMA; ATen's fp32 where none of those does.
pub fn candidates(device: Device) -> Vec<FastPath> {
    if device != Device::Cpu {
        return FastPath::named("bf16", device).into_iter().collect();
    }
    let mut paths = Vec::new();
    if super::infer::cpu_has_native_bf16() {
        paths.extend(FastPath::named("bf16", device));
    }
    if super::onednn::profitable() {
        paths.extend(FastPath::named("fp32-onednn", device));
    }
    if let Some(k) = FastPath::named("fp32-kernels", device) {
        if !paths.iter().any(|p| p.layout == k.layout) {
            paths.push(k);
        }
    }
    if paths.is_empty() {
        paths.extend(FastPath::named("fp32", device));
    }
    paths
}

/// How a choice was reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// One path applies: nothing to time.
    Only,
    /// `USVIEW_AUTO=flags`: the flag rule, untimed.
    Flags,
    /// Timed in this process.
    Measured,
    /// Read from the cache (timed by an earlier run).
    Cached,
    /// The timing failed (reported on stderr): the flag rule.
    Fallback,
}

/// What `auto` picked for a model, and on what evidence.
#[derive(Debug, Clone, PartialEq)]
pub struct AutoChoice {
    pub path: FastPath,
    pub source: Source,
    /// Median ms a frame of each candidate, in candidate order (empty where nothing was timed).
    pub timings: Vec<(&'static str, f64)>,
    /// libtorch's thread count the choice holds for (the count when it was made: the paths'
    /// order can change with it, so a caller that changes the count asks again).
    pub threads: usize,
}

impl AutoChoice {
    /// One line for logs: `fp32-kernels (timed now at 1 thread: bf16 12.10 ms, fp32-kernels 9.80 ms a frame)`.
    pub fn summary(&self) -> String {
        let at = match self.threads {
            1 => "1 thread".to_string(),
            n => format!("{n} threads"),
        };
        let times = self
            .timings
            .iter()
            .map(|(n, ms)| format!("{n} {ms:.2} ms"))
            .collect::<Vec<_>>()
            .join(", ");
        match self.source {
            Source::Only => format!("{} (the one fast path here)", self.path.name),
            Source::Flags => format!("{} (USVIEW_AUTO=flags: the CPU-flag rule)", self.path.name),
            Source::Fallback => format!("{} (timing failed: the CPU-flag rule)", self.path.name),
            Source::Measured => format!("{} (timed now at {at}: {times} a frame)", self.path.name),
            Source::Cached => format!("{} (timed earlier at {at}, cached: {times} a frame)", self.path.name),
        }
    }
}

/// How [`choose`] treats the cache (`USVIEW_AUTO`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The cached choice where there is one, else time and cache (the default).
    Cached,
    /// Time again and replace the cached choice (`fresh`).
    Fresh,
    /// The flag rule, untimed (`flags`).
    Flags,
}

impl Mode {
    fn from_env() -> Mode {
        match std::env::var("USVIEW_AUTO").as_deref().map(str::trim) {
            Ok("fresh") => Mode::Fresh,
            Ok("flags") => Mode::Flags,
            Ok("" | "measure" | "cached") | Err(_) => Mode::Cached,
            Ok(other) => {
                warn_once(&format!(
                    "USVIEW_AUTO={other:?} is not flags, fresh or measure: measuring (cached)"
                ));
                Mode::Cached
            }
        }
    }
}

/// A challenger must be this much faster than the flag rule's path to replace it: a VM's
/// noise between two close paths would otherwise flip the choice from one machine to the next.
pub const MARGIN: f64 = 0.05;

/// Index of the path to keep among median `ms` a frame, the flag rule's (index 0) unless another
/// is more than [`MARGIN`] faster.
pub fn pick(ms: &[f64]) -> usize {
    let best = (0..ms.len()).min_by(|&a, &b| ms[a].total_cmp(&ms[b])).unwrap_or(0);
    if ms.is_empty() || ms[0] <= ms[best] * (1.0 + MARGIN) {
        0
    } else {
        best
    }
}

/// The path `--precision auto` runs `weights` in on `device`: the cached choice of this machine,
/// else measured now (a second or two, once; one stderr line says so). Timing failures fall back
/// to the flag rule with a warning; an unreadable or unwritable cache is reported and worked
/// around. Weights that do not load are an error.
pub fn choose(weights: &Path, device: Device) -> Result<AutoChoice, WeightsError> {
    let paths = match std::env::var("USVIEW_AUTO_PATHS") {
        Ok(names) if !names.trim().is_empty() => named_paths(&names, device),
        _ => candidates(device),
    };
    choose_among(weights, device, &paths, &cache_file(), Mode::from_env())
}

/// The paths a `USVIEW_AUTO_PATHS` list names, skipping (with a warning) names that are not
/// paths or do not run here; the default candidates if none is left.
fn named_paths(names: &str, device: Device) -> Vec<FastPath> {
    let mut paths: Vec<FastPath> = Vec::new();
    for n in names.split(',').filter(|n| !n.trim().is_empty()) {
        match FastPath::named(n, device) {
            Some(p) if !paths.contains(&p) => paths.push(p),
            Some(_) => {}
            None => warn_once(&format!(
                "USVIEW_AUTO_PATHS: {:?} is not a path that runs here (paths: {})",
                n.trim(),
                PATH_NAMES.join(", ")
            )),
        }
    }
    if paths.is_empty() {
        candidates(device)
    } else {
        paths
    }
}

/// [`choose`] with the candidates, the cache file and the mode given (tests, tools).
pub fn choose_among(
    weights: &Path,
    device: Device,
    paths: &[FastPath],
    cache: &Path,
    mode: Mode,
) -> Result<AutoChoice, WeightsError> {
    let threads = crate::util::threads();
    let Some(&first) = paths.first() else {
        // no candidate at all cannot come from `candidates`; the flag rule's fp32 then
        let path = FastPath::named("fp32", device).expect("fp32 runs everywhere");
        return Ok(AutoChoice {
            path,
            source: Source::Only,
            timings: Vec::new(),
            threads,
        });
    };
    let fixed = |source| AutoChoice {
        path: first,
        source,
        timings: Vec::new(),
        threads,
    };
    if paths.len() == 1 {
        return Ok(fixed(Source::Only));
    }
    if mode == Mode::Flags {
        return Ok(fixed(Source::Flags));
    }
    let key = Key::new(weights, paths, threads)?;
    // one process asks once per key: `bench seg` and `acquire` load a model more than once
    static SEEN: Mutex<Vec<(Key, PathBuf, AutoChoice)>> = Mutex::new(Vec::new());
    let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, _, c)) = seen.iter().find(|(k, f, _)| *k == key && f == cache) {
        return Ok(c.clone());
    }
    let cached = (mode == Mode::Cached)
        .then(|| read_cache(cache).into_iter().find(|e| e.key == key))
        .flatten()
        .and_then(|e| {
            let path = *paths.iter().find(|p| p.name == e.chosen)?;
            let timings = paths.iter().map(|p| p.name).zip(e.ms.iter().copied()).collect();
            Some(AutoChoice {
                path,
                source: Source::Cached,
                timings,
                threads,
            })
        });
    let choice = match cached {
        Some(c) => c,
        None => match measure(weights, device, paths)? {
            Ok(ms) => {
                let path = paths[pick(&ms)];
                let c = AutoChoice {
                    path,
                    source: Source::Measured,
                    timings: paths.iter().map(|p| p.name).zip(ms.iter().copied()).collect(),
                    threads,
                };
                match write_entry(cache, Entry::new(key.clone(), path.name, ms)) {
                    Ok(()) => eprintln!(
                        "usview: --precision auto on this machine: {} (cached in {})",
                        c.summary(),
                        cache.display()
                    ),
                    Err(e) => {
                        eprintln!("usview: --precision auto on this machine: {}", c.summary());
                        warn_once(&format!(
                            "--precision auto: cannot cache the choice in {} ({e:#}): it is timed again next time",
                            cache.display()
                        ))
                    }
                }
                c
            }
            Err(why) => {
                warn_once(&format!(
                    "--precision auto: timing the paths failed ({why}): the CPU-flag rule"
                ));
                fixed(Source::Fallback)
            }
        },
    };
    seen.push((key, cache.to_path_buf(), choice.clone()));
    Ok(choice)
}

/// Untimed frames of each path before timing.
const WARM_FRAMES: usize = 2;
/// Rounds of timed frames, every path once a round (interleaved: a VM's drift moves all alike).
const ROUNDS: usize = 4;
/// Timed frames of a path in a round, after one untimed frame (the previous path left the caches
/// holding its own weights).
const ROUND_FRAMES: usize = 3;

/// Median ms a frame of each path on a synthetic frame at the model's input size, or why the
/// timing failed (a path that does not run). Weights that do not load are the outer error.
fn measure(weights: &Path, device: Device, paths: &[FastPath]) -> Result<Result<Vec<f64>, String>, WeightsError> {
    let mut models = Vec::with_capacity(paths.len());
    for p in paths {
        models.push(Segmenter::load_in_layout(weights, device, Some(p.layout))?);
    }
    let size = models[0].config().imgsz;
    let frame = timing_frame(size);
    let mut times = vec![Vec::with_capacity(ROUNDS * ROUND_FRAMES); paths.len()];
    let run = |m: &Segmenter| m.predict(&frame, size, size).map(|_| ()).map_err(|e| e.to_string());
    let timed = (|| {
        for m in &models {
            for _ in 0..WARM_FRAMES {
                run(m)?;
            }
        }
        for _ in 0..ROUNDS {
            for (m, t) in models.iter().zip(times.iter_mut()) {
                run(m)?;
                for _ in 0..ROUND_FRAMES {
                    let start = Instant::now();
                    run(m)?;
                    t.push(start.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        Ok::<_, String>(())
    })();
    Ok(timed.map(|()| times.into_iter().map(crate::util::median).collect()))
}

/// A fixed grey frame with the look of a B-mode sector: speckle, four dark chambers, a bright
/// septum. Only its timing matters; it is the same bytes every run.
pub fn timing_frame(size: usize) -> Vec<u8> {
    use rand::RngExt;
    let mut rng = crate::util::rng(0xA070, 0);
    let s = size as f64;
    let chambers = [(0.38, 0.35), (0.62, 0.35), (0.38, 0.68), (0.62, 0.68)];
    let mut out = vec![0u8; size * size];
    for (i, px) in out.iter_mut().enumerate() {
        let (x, y) = ((i % size) as f64 / s, (i / size) as f64 / s);
        let in_sector = (x - 0.5).abs() < 0.1 + 0.45 * y;
        let dark = chambers
            .iter()
            .any(|&(cx, cy)| ((x - cx) / 0.1).powi(2) + ((y - cy) / 0.13).powi(2) < 1.0);
        let base = if !in_sector {
            0.0
        } else if dark {
            25.0
        } else if (x - 0.5).abs() < 0.02 {
            200.0
        } else {
            110.0
        };
        let speckle: f64 = rng.random_range(0.4..1.6);
        *px = (base * speckle).clamp(0.0, 255.0) as u8;
    }
    out
}

/// What a cached choice is valid for: the CPU, the binary, the model's shape, the thread count,
/// the switches that change the paths, and the candidates compared.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Key {
    cpu: String,
    binary: String,
    model: String,
    threads: i64,
    switches: String,
    candidates: Vec<String>,
}

/// Environment variables that change what a path runs (docs/seg.md).
const SWITCHES: [&str; 6] = [
    "ONEDNN_MAX_CPU_ISA",
    "USVIEW_MAX_SIMD",
    "USVIEW_WINOGRAD",
    "USVIEW_WINOGRAD_STRIDE2",
    "USVIEW_NHWC",
    "USVIEW_SRG_HOST",
];

impl Key {
    fn new(weights: &Path, paths: &[FastPath], threads: usize) -> Result<Key, WeightsError> {
        let config = load_model_config(&WeightsPath::resolve(weights)?.config)?;
        let shape = serde_json::to_string(&config).unwrap_or_default();
        let model = format!(
            "{:?}{} {} px, {} classes, {} channels in ({:016x})",
            config.scale,
            if config.srg.is_some() { " SRG" } else { "" },
            config.imgsz,
            config.num_classes,
            config.in_channels,
            fnv1a(shape.as_bytes())
        );
        let switches = SWITCHES
            .iter()
            .filter_map(|v| std::env::var(v).ok().map(|x| format!("{v}={x}")))
            .collect::<Vec<_>>()
            .join(" ");
        Ok(Key {
            cpu: crate::util::cpu_summary(),
            binary: binary_id(),
            model,
            threads: threads as i64,
            switches,
            candidates: paths.iter().map(|p| p.name.to_string()).collect(),
        })
    }
}

/// The running binary as its size and modification time: a rebuilt binary (other kernels,
/// perhaps another order) times again.
fn binary_id() -> String {
    let exe = std::env::current_exe().ok();
    let meta = exe.as_ref().and_then(|e| std::fs::metadata(e).ok());
    let modified = meta
        .as_ref()
        .and_then(|m| m.modified().ok())
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_secs());
    format!(
        "{} {} bytes, modified {modified}",
        exe.as_ref()
            .and_then(|e| e.file_name())
            .map_or("?".into(), |n| n.to_string_lossy()),
        meta.map_or(0, |m| m.len())
    )
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One cached choice.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Entry {
    #[serde(flatten)]
    key: Key,
    chosen: String,
    /// Median ms a frame of each candidate, in the key's order.
    ms: Vec<f64>,
    /// When it was timed (Unix seconds).
    measured_unix: u64,
}

impl Entry {
    fn new(key: Key, chosen: &str, ms: Vec<f64>) -> Entry {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        Entry {
            key,
            chosen: chosen.to_string(),
            ms,
            measured_unix: now,
        }
    }
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct CacheFile {
    #[serde(default)]
    choice: Vec<Entry>,
}

/// Entries kept: the newest, one per machine, binary and model shape in practice.
const MAX_ENTRIES: usize = 64;

/// `auto-precision.toml` in the cache folder.
pub fn cache_file() -> PathBuf {
    crate::util::cache_dir().join("auto-precision.toml")
}

fn read_cache(path: &Path) -> Vec<Entry> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Vec::new(),
        Err(e) => {
            warn_once(&format!(
                "--precision auto: cannot read {} ({e}): timing again",
                path.display()
            ));
            return Vec::new();
        }
    };
    match toml::from_str::<CacheFile>(&text) {
        Ok(c) => c.choice,
        Err(e) => {
            warn_once(&format!(
                "--precision auto: {} is not a cache this binary reads ({}): timing again and replacing it",
                path.display(),
                e.message()
            ));
            Vec::new()
        }
    }
}

fn write_entry(path: &Path, entry: Entry) -> anyhow::Result<()> {
    let mut entries: Vec<Entry> = read_cache(path).into_iter().filter(|e| e.key != entry.key).collect();
    entries.push(entry);
    let drop = entries.len().saturating_sub(MAX_ENTRIES);
    entries.drain(..drop);
    let body = toml::to_string(&CacheFile { choice: entries })?;
    let text = format!(
        "# usview --precision auto: the fast path timed fastest per CPU, binary, model shape and thread\n\
         # count (docs/seg.md, \"Precision auto\"). Delete this file, or set USVIEW_AUTO=fresh, to time again.\n\n{body}"
    );
    crate::util::write_atomic(path, text.as_bytes())
}

/// One warning per message per process, on stderr.
fn warn_once(msg: &str) {
    static SAID: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let mut said = SAID.lock().unwrap_or_else(|e| e.into_inner());
    if !said.iter().any(|m| m == msg) {
        eprintln!("usview: warning: {msg}");
        said.push(msg.to_string());
    }
}

#[cfg(test)]
mod tests;
