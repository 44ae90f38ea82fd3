//! Small shared utilities: seeded RNGs, seed ranges, atomic writes, Ctrl-C flag.
pub mod alloc;
pub mod checkpoint;
pub mod imaging;
pub(crate) mod omp;
pub mod plot;
pub mod simd;
pub mod toml_file;

use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

pub use toml_file::{load_toml, parse_toml, read_text, TomlFileError};

/// Write `value` as pretty JSON, atomically, with the keys of every object in alphabetical order:
/// it goes through `serde_json::Value`, whose maps sort their keys, so a `--json` file keeps the
/// layout it always had whatever the field order of the struct (and of the structs inside it).
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let v = serde_json::to_value(value).context("serialising to JSON")?;
    write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())
}

/// The one RNG type for every stochastic part (reproducible across rand versions).
pub type Rng = ChaCha8Rng;

/// Runs `f` right after `tch::manual_seed(seed)` while holding a process-wide lock, so that the
/// tensors `f` draws from libtorch's global RNG (network initialisation) depend on `seed` only,
/// even when other threads (tests running in parallel) seed and draw at the same time.
pub fn with_torch_seed<T>(seed: u64, f: impl FnOnce() -> T) -> T {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|p| p.into_inner());
    tch::manual_seed(seed as i64);
    f()
}

/// Uniform random unit vector (uniform `z` in [-1, 1] and azimuth: Archimedes' hat-box).
pub fn random_axis(rng: &mut Rng) -> nalgebra::Unit<nalgebra::Vector3<f64>> {
    use rand::RngExt;
    let z: f64 = rng.random_range(-1.0..=1.0);
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let s = (1.0 - z * z).max(0.0).sqrt();
    nalgebra::Unit::new_normalize(nalgebra::Vector3::new(s * phi.cos(), s * phi.sin(), z))
}

/// RNG for `seed`, decorrelated per `stream` (e.g. one stream per phantom part or per episode).
pub fn rng(seed: u64, stream: u64) -> Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Parse `A..B` (inclusive) or `A,B,C` or `N`.
pub fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let s = s.trim();
    if let Some((a, b)) = s.split_once("..") {
        let a: u64 = a
            .trim()
            .parse()
            .with_context(|| format!("bad seed range start in {s:?}"))?;
        let b: u64 = b
            .trim()
            .trim_start_matches('=')
            .parse()
            .with_context(|| format!("bad seed range end in {s:?}"))?;
        if b < a {
            bail!("empty seed range {s:?} (end before start)");
        }
        return Ok((a..=b).collect());
    }
    s.split(',')
        .map(|t| {
            t.trim()
                .parse::<u64>()
                .with_context(|| format!("bad seed {t:?} in {s:?}"))
        })
        .collect()
}

/// The path a file would have after resolving symbolic links: the file itself when it exists,
/// else its (resolved) folder joined with its name, so a not-yet-written output compares too.
pub(crate) fn resolved_path(p: &Path) -> PathBuf {
    if let Ok(c) = std::fs::canonicalize(p) {
        return c;
    }
    let dir = p
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    match (std::fs::canonicalize(dir), p.file_name()) {
        (Ok(d), Some(n)) => d.join(n),
        _ => p.to_path_buf(),
    }
}

/// Refuse an output path (`flag` names it in the message) that is one of `inputs`, symbolic
/// links resolved: writing it would destroy the input it is computed from.
pub(crate) fn refuse_output_onto_inputs<'a>(
    out: &Path,
    inputs: impl IntoIterator<Item = &'a Path>,
    flag: &str,
) -> Result<()> {
    let o = resolved_path(out);
    for i in inputs {
        if resolved_path(i) == o {
            anyhow::bail!(
                "{flag} {} is also an input ({}): refusing to overwrite it; choose another output path",
                out.display(),
                i.display()
            );
        }
    }
    Ok(())
}

/// Refuse a command's outputs (`(flag, path)`) when one is an input or two are the same file
/// (symbolic links resolved), before anything is written.
pub fn check_outputs(outputs: &[(&str, Option<&Path>)], inputs: &[PathBuf]) -> Result<()> {
    let outs: Vec<(&str, &Path)> = outputs.iter().filter_map(|(f, p)| p.map(|p| (*f, p))).collect();
    for (k, (flag, out)) in outs.iter().enumerate() {
        refuse_output_onto_inputs(out, inputs.iter().map(PathBuf::as_path), flag)?;
        for (other_flag, other) in &outs[..k] {
            if resolved_path(out) == resolved_path(other) {
                anyhow::bail!(
                    "{flag} {} is the same file as {other_flag} {}: give each output its own path",
                    out.display(),
                    other.display()
                );
            }
        }
    }
    Ok(())
}

/// A weights file and the config files that can sit beside it (same stem, `.toml` / `.json`):
/// the inputs a command reads when it is given `path`.
pub fn with_sidecars(path: &Path) -> Vec<PathBuf> {
    let mut v = vec![path.to_path_buf()];
    if path.is_dir() {
        // a run folder: its weights and configs
        if let Ok(rd) = std::fs::read_dir(path) {
            v.extend(rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()));
        }
    } else {
        v.push(path.with_extension("toml"));
        v.push(path.with_extension("json"));
    }
    v
}

/// This CPU for benchmark records: the `model name` of /proc/cpuinfo, its `cpu family` and `model`
/// (which tell, e.g., AMD's Zen 3, 4 and 5 apart under one name) and which of the SIMD extensions
/// that matter here it has (`avx2`, `fma`, `avx512f`, `avx512_bf16`, `amx_tile`).
pub fn cpu_summary() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let flags = field("flags").unwrap_or_default();
    let have: Vec<&str> = ["avx2", "fma", "avx512f", "avx512_bf16", "amx_tile"]
        .into_iter()
        .filter(|f| flags.split_whitespace().any(|x| x == *f))
        .collect();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let family = match (field("cpu family"), field("model\t")) {
        (Some(f), Some(m)) => format!("family {f} model {m}, "),
        _ => String::new(),
    };
    format!(
        "{model} ({family}{cores} cores; {})",
        if have.is_empty() {
            "no AVX2".into()
        } else {
            have.join(" ")
        }
    )
}

/// Which allocator serves libtorch's memory: `"mimalloc"` when a fresh tensor's storage lies in
/// mimalloc's heap (the binary's `override`, src/lib.rs), else `"system"` (a build where the
/// override did not take), so a benchmark record says what it ran on. An `LD_PRELOAD`ed allocator
/// does not displace it: the executable's own `malloc` comes first in the dynamic linker's scope.
pub fn libtorch_allocator() -> &'static str {
    let t = tch::Tensor::zeros([256], (tch::Kind::Float, tch::Device::Cpu));
    // SAFETY: a query on an address; mimalloc reads its own segment map, not the memory
    if unsafe { libmimalloc_sys::mi_is_in_heap_region(t.data_ptr()) } {
        "mimalloc"
    } else {
        "system"
    }
}

/// The most libtorch intra-op threads a command accepts (beyond this, thread stacks alone exhaust
/// memory, and no machine this runs on has the cores).
pub(crate) const MAX_THREADS: usize = 512;

/// The median of `v` (the upper one of an even count); NaN-safe ordering.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median wall time of `f` in milliseconds over `reps` calls, after `warmup` calls.
pub fn time_median_ms(warmup: usize, reps: usize, f: &dyn Fn()) -> f64 {
    for _ in 0..warmup {
        f();
    }
    median(
        (0..reps)
            .map(|_| {
                let t = std::time::Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// The message of a panic payload, first line only (libtorch appends a C++ backtrace to its
/// exceptions): for the one-line error of the panic hook and of a caught episode panic.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    let s = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("unknown panic");
    s.lines().next().unwrap_or(s).to_string()
}

/// libtorch's intra-op thread count now (at least 1).
pub fn threads() -> usize {
    usize::try_from(tch::get_num_threads()).unwrap_or(1).max(1)
}

/// Validate `--threads` (1..=`MAX_THREADS`) and give libtorch that many intra-op threads.
pub fn set_threads(n: usize) -> Result<()> {
    if !(1..=MAX_THREADS).contains(&n) {
        bail!("--threads must be in 1..={MAX_THREADS}, got {n}");
    }
    tch::set_num_threads(n as i32);
    Ok(())
}

/// Write a file atomically: temporary file in the same folder, then rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        std::process::id()
    ));
    let written = std::fs::write(&tmp, bytes)
        .with_context(|| format!("writing {}", path.display()))
        .and_then(|_| std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display())));
    if written.is_err() {
        // a full disk or a failed rename leaves no temporary file behind
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// The folder for what usview keeps between runs on this machine (`--precision auto`'s timings):
/// `$USVIEW_CACHE_DIR`, else `$XDG_CACHE_HOME/usview`, else `~/.cache/usview` (where
/// scripts/env.sh puts libtorch), else `usview-cache` in the temporary folder.
pub fn cache_dir() -> PathBuf {
    let var = |v: &str| std::env::var_os(v).filter(|x| !x.is_empty()).map(PathBuf::from);
    var("USVIEW_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("usview")))
        .or_else(|| var("HOME").map(|h| h.join(".cache/usview")))
        .unwrap_or_else(|| std::env::temp_dir().join("usview-cache"))
}

/// The Python of the project's environment (scipy, nibabel, mcap readers): `$USVIEW_PYTHON`, else
/// the default environment of scripts/env.sh when it exists, else `python3`.
pub fn python() -> String {
    if let Ok(p) = std::env::var("USVIEW_PYTHON") {
        return p;
    }
    if let Some(home) = std::env::var_os("HOME") {
        let p = std::path::Path::new(&home).join(".cache/usview/torch-2.13.0/bin/python3");
        if p.exists() {
            return p.to_string_lossy().into_owned();
        }
    }
    "python3".into()
}

/// The current UTC time from the system clock as `[year, month, day, hour, minute, second]`
/// (civil date from days since 1970-01-01, H. Hinnant's algorithm; no time-zone crate needed).
pub fn utc_now() -> [i64; 6] {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    utc_from_unix(secs)
}

/// `[year, month, day, hour, minute, second]` of a Unix time in seconds.
pub(crate) fn utc_from_unix(secs: i64) -> [i64; 6] {
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    [year, month, day, rem / 3600, rem % 3600 / 60, rem % 60]
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Files being written that are not in their place yet (the temporary files of MCAP writers):
/// named when a second signal ends the process before they are finished.
static PARTIAL_FILES: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Register a temporary file in progress ([`unregister_partial`] when it is renamed or removed).
pub fn register_partial(path: &Path) {
    if let Ok(mut v) = PARTIAL_FILES.lock() {
        v.push(path.to_path_buf());
    }
}

/// The temporary file is finished (renamed into place) or gone.
pub fn unregister_partial(path: &Path) {
    if let Ok(mut v) = PARTIAL_FILES.lock() {
        v.retain(|p| p != path);
    }
}

/// Install the interrupt handler once: Ctrl-C (SIGINT), SIGTERM (what `docker stop` and systemd
/// send) and SIGHUP set the flag that long jobs poll ([`interrupted`]): they stop at the next
/// safe point, finish their logs and checkpoints and exit 130. A second signal ends the process
/// at once, without running destructors on threads that are still working (that is what made a
/// plain `exit` from the handler thread crash), and names the temporary files left unfinished.
pub fn install_ctrlc() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = ctrlc::set_handler(|| {
            if INTERRUPTED.swap(true, Ordering::SeqCst) {
                let partial = PARTIAL_FILES.lock().map(|v| v.clone()).unwrap_or_default();
                let mut msg = String::from("\nusview: second interrupt, exiting now");
                for p in &partial {
                    msg.push_str(&format!(
                        "\nusview: {} is unfinished; its whole frames are readable (usview replay, fit-priors, train-seg)",
                        p.display()
                    ));
                }
                msg.push('\n');
                use std::io::Write;
                let mut err = std::io::stderr().lock();
                let _ = err.write_all(msg.as_bytes());
                let _ = err.flush();
                // SAFETY: `_exit` ends the process without running atexit handlers or
                // destructors, which other threads may still be using; nothing is freed or
                // touched after it.
                unsafe { libc::_exit(130) }
            }
            eprintln!("\nusview: interrupted, finishing logs and checkpoints (interrupt again to abort)");
        });
    });
}

/// True once an interrupt (SIGINT, SIGTERM, SIGHUP) arrived.
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// A progress bar with the house style (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>12} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {prefix}",
        )
        .unwrap()
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Runs the unit test `test` (its full path) alone in a child process of this test binary with
/// `env` set and `remove` unset, and asserts that it ran and passed: for settings a library reads
/// once per process (oneDNN's ISA cap, `USVIEW_MAX_SIMD`).
#[cfg(test)]
pub(crate) fn run_test_in_child(test: &str, env: &[(&str, &str)], remove: &[&str]) {
    let mut cmd = std::process::Command::new(std::env::current_exe().expect("the test binary"));
    cmd.args(["--exact", test, "--test-threads=1"]);
    for (k, v) in env {
        cmd.env(k, v);
    }
    for k in remove {
        cmd.env_remove(k);
    }
    let out = cmd.output().expect("the test binary runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("1 passed"),
        "{test} with {env:?}: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn civil_dates() {
        assert_eq!(utc_from_unix(0), [1970, 1, 1, 0, 0, 0]);
        assert_eq!(utc_from_unix(951_782_400), [2000, 2, 29, 0, 0, 0]);
        assert_eq!(utc_from_unix(1_797_076_799), [2026, 12, 12, 11, 59, 59]);
        assert_eq!(utc_from_unix(-1), [1969, 12, 31, 23, 59, 59]);
    }
    #[test]
    fn seeds() {
        assert_eq!(parse_seeds("1..3").unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_seeds("4, 7").unwrap(), vec![4, 7]);
        assert!(parse_seeds("3..1").is_err());
        assert!(parse_seeds("x").is_err());
    }
    #[test]
    fn rng_is_reproducible() {
        use rand::RngExt;
        let a: Vec<u32> = (0..4)
            .map({
                let mut r = rng(7, 1);
                move |_| r.random()
            })
            .collect();
        let b: Vec<u32> = (0..4)
            .map({
                let mut r = rng(7, 1);
                move |_| r.random()
            })
            .collect();
        let c: Vec<u32> = (0..4)
            .map({
                let mut r = rng(7, 2);
                move |_| r.random()
            })
            .collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
