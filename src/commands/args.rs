//! Argument groups shared by several commands, each flattened into their `Args` and applied or
//! loaded in one place: `--threads`, `--device`, the start distribution and the render config.

use anyhow::{bail, Result};
use std::path::Path;

/// `--threads` of the inference and RL commands: 1 by default.
#[derive(clap::Args, Debug, Clone, Copy, serde::Serialize)]
pub struct Threads {
    /// libtorch intra-op threads. 1 by default: where another job shares the cores, a second
    /// intra-op thread waits for a core and makes each step many times slower.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

impl Threads {
    /// Validate the count and give libtorch that many intra-op threads.
    pub fn apply(self) -> Result<()> {
        crate::util::set_threads(self.threads)
    }
}

/// `--threads` of `acquire`: a count, or `auto`.
#[derive(clap::Args, Debug, Clone, Copy, serde::Serialize)]
pub struct LoopThreads {
    /// libtorch intra-op threads: a count, or `auto` (default): the segmenter is timed on a test
    /// frame at 1 thread and at one per core (up to 4), in alternating blocks, before the first episode, and
    /// the faster count is kept (1 unless the other is at least 5 % faster, so a core busy with
    /// another job keeps the loop on one thread); a sustained slowdown later times them again. The
    /// count sets the speed: the episodes came out the same at 1 and 2 threads where compared
    /// (docs/acquire.md).
    #[arg(long, default_value = "auto", value_parser = parse_thread_choice)]
    pub threads: ThreadChoice,
}

impl LoopThreads {
    /// Give libtorch the count asked for; `auto` starts at 1 (the segmenter's timing may raise it).
    pub fn apply(self) -> Result<()> {
        match self.threads {
            ThreadChoice::Fixed(n) => crate::util::set_threads(n),
            ThreadChoice::Auto => crate::util::set_threads(1),
        }
    }
}

/// The most threads `--threads auto` tries: the 256-px network gains little beyond this, and on a
/// many-core machine a smaller team is the one that wins.
pub const AUTO_MAX_THREADS: usize = 4;

/// A thread count given on the command line, or `auto` (measured).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ThreadChoice {
    Auto,
    Fixed(usize),
}

impl serde::Serialize for ThreadChoice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Self::Auto => s.serialize_str("auto"),
            Self::Fixed(n) => s.serialize_u64(*n as u64),
        }
    }
}

fn parse_thread_choice(s: &str) -> std::result::Result<ThreadChoice, String> {
    if s.eq_ignore_ascii_case("auto") {
        return Ok(ThreadChoice::Auto);
    }
    // the range is checked where the count is applied, with the other commands' message
    s.parse::<usize>()
        .map(ThreadChoice::Fixed)
        .map_err(|_| format!("expected `auto` or a count in 1..={}", crate::util::MAX_THREADS))
}

/// `--threads` of the training and evaluation commands: libtorch's choice (one per core) unless given.
#[derive(clap::Args, Debug, Clone, Copy, serde::Serialize)]
pub struct TorchThreads {
    /// libtorch intra-op threads (default: libtorch's choice, one per core).
    #[arg(long)]
    pub threads: Option<usize>,
}

impl TorchThreads {
    /// Validate and apply the count when given; leave libtorch's default otherwise.
    pub fn apply(self) -> Result<()> {
        match self.threads {
            Some(n) => crate::util::set_threads(n),
            None => Ok(()),
        }
    }
}

/// `--device` of the segmenter: `cpu`, `cuda` or `cuda:N`.
#[derive(clap::Args, Debug, Clone, serde::Serialize)]
pub struct DeviceArg {
    /// libtorch device: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_parser = device_name)]
    pub device: String,
}

/// The `--device` value as given; a CUDA one loads libtorch's CUDA backend right here, while the
/// arguments are read and before any command calls libtorch (libtorch looks up its CUDA hooks at
/// the first CUDA query, seeding included, and keeps what it found for the process's life). The
/// value is checked in [`DeviceArg::resolve`], which reports a failed load.
fn device_name(s: &str) -> Result<String, String> {
    if s.starts_with("cuda") {
        let _ = crate::seg::load_cuda_backend();
    }
    Ok(s.to_string())
}

impl DeviceArg {
    /// The libtorch device named, or a one-line error.
    pub fn resolve(&self) -> Result<tch::Device> {
        Ok(crate::seg::parse_device(&self.device)?)
    }
}

/// The simulator config at `path` (its `[render]` table), with every special-case artifact on
/// when `special`. The default path may be missing (a binary run outside the repository): then the
/// built-in defaults, with a note from `command`; any other missing path is an error.
pub fn load_render_config(path: &Path, special: bool, command: &str) -> Result<crate::sim::RenderConfig> {
    let cfg = if path.exists() {
        crate::sim::RenderConfig::load(path)?
    } else if path == Path::new("configs/sim.toml") {
        eprintln!("{command}: note: configs/sim.toml not found here, using the built-in renderer defaults");
        crate::sim::RenderConfig::default()
    } else {
        bail!("{}: no such config file", path.display());
    };
    Ok(if special { cfg.with_special_case(true) } else { cfg })
}

/// Initial poses beyond the agent's training distribution (`eval-rl`, `acquire`).
#[derive(clap::Args, Debug, Clone, Default, serde::Serialize)]
pub struct StartArgs {
    /// Largest initial rotation from the reference A4C pose (deg; default: the agent's
    /// `init_max_deg`, 30). Wider starts leave more of the heart out of view.
    #[arg(long)]
    pub init_max_deg: Option<f64>,
    /// Keep only initial views of this deviation level (each episode redraws until it has one).
    #[arg(long, value_enum, conflicts_with = "start_mix")]
    pub start_level: Option<crate::anatomy::DeviationLevel>,
    /// Deviation levels of the starts: `paper` = the paper's 15 phantom trials (mild, moderate and
    /// severe as 2 : 7 : 6, stratified: 15 episodes give exactly 2, 7 and 6), `spec` = as the
    /// agent's initial-pose distribution draws them (about half mild, half moderate). Default:
    /// paper for `acquire`, spec for `eval-rl`.
    #[arg(long, value_enum)]
    pub start_mix: Option<crate::rl::StartMix>,
}

impl StartArgs {
    /// The filter, with `default_mix` when `--start-mix` is not given.
    pub fn filter(&self, default_mix: crate::rl::StartMix) -> anyhow::Result<crate::rl::StartFilter> {
        if let Some(m) = self.init_max_deg {
            if !(m.is_finite() && m > 0.0 && m <= 180.0) {
                anyhow::bail!("--init-max-deg must be in (0, 180], got {m}");
            }
        }
        Ok(crate::rl::StartFilter {
            max_deg: self.init_max_deg,
            level: self.start_level,
            mix: self.start_mix.unwrap_or(default_mix),
        })
    }
}
