//! `usview train-rl`: Double DQN in the voxel-slicing simulator (label slices → features →
//! reward), on the training phantoms, validated on the validation phantoms; writes a run folder.
use crate::anatomy::Priors;
use crate::rl::{self, RlConfig, StandardViews, TrainOptions};
use crate::util;
use crate::volume::phantom::PhantomConfig;
use crate::volume::reference::ReferenceConfig;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Train the probe-adjustment agent (Double DQN, spec §5-6).
///
/// The run folder gets: config.toml, priors.toml, best.safetensors/.toml (best validation success,
/// then fewest steps), last.safetensors/.toml, checkpoint/ (every `train.checkpoint_every`
/// transitions and on exit), train.mcap (/rl/step sampled, /episode per episode), curve.json,
/// curves.png and summary.json. Ctrl-C finishes the log and writes a checkpoint; `--resume`
/// continues exactly where it stopped.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// RL config (TOML; unknown keys rejected).
    #[arg(long, default_value = "configs/rl.toml")]
    pub config: PathBuf,
    /// Anatomical priors (TOML, spec §4). Without it, priors are fitted on the standard views
    /// of the training phantoms (reference A4C + 19 perturbations within 3 deg each).
    #[arg(long)]
    pub priors: Option<PathBuf>,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the run folder's checkpoint (same config required).
    #[arg(long)]
    pub resume: bool,
    /// Override the config's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override `train.total_steps`.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Train on a beating heart at this rate (bpm; `env.heart_rate_bpm`): one step per frame of
    /// `env.frame_rate_hz` (30 Hz), every view at the phase of its time.
    #[arg(long)]
    pub heart_rate: Option<f64>,
    /// Threads for libtorch and for stepping the environments.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Device: the Q-network is tiny, so only `cpu` is supported.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Write the training summary here as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// A fresh run never replaces an earlier one; `--resume` continues only with the run's priors
/// (its config is compared by the trainer).
fn check_run_folder(a: &Args, priors: &Priors) -> Result<()> {
    let saved_priors = a.out.join("priors.toml");
    if !a.resume {
        for f in ["config.toml", "checkpoint", "best.safetensors", "last.safetensors"] {
            if a.out.join(f).exists() {
                bail!(
                    "{} already holds a training run ({f}): pass --resume to continue it, or another --out",
                    a.out.display()
                );
            }
        }
        return Ok(());
    }
    if saved_priors.exists() {
        let saved = Priors::load(&saved_priors)?;
        if saved.to_toml_string()? != priors.to_toml_string()? {
            bail!(
                "--resume: the priors differ from the run's ({}){}",
                saved_priors.display(),
                match &a.priors {
                    Some(p) => format!("; --priors {} is another file's", p.display()),
                    None => "; it was trained with --priors: pass the same file".into(),
                }
            );
        }
    }
    Ok(())
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--json", a.json.as_deref())],
        &std::iter::once(a.config.clone())
            .chain(a.priors.clone())
            .collect::<Vec<_>>(),
    )?;
    if a.device != "cpu" {
        bail!(
            "--device {}: train-rl runs on the CPU only (a 7-input MLP gains nothing from a GPU)",
            a.device
        );
    }
    let mut cfg = if a.config.is_file() || a.config != Path::new("configs/rl.toml") {
        RlConfig::load(&a.config)?
    } else {
        RlConfig::default()
    };
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(b) = a.heart_rate {
        cfg.env.heart_rate_bpm = Some(b);
    }
    if let Some(n) = a.steps {
        if n == 0 {
            bail!("--steps must be >= 1 (0 would write untrained weights)");
        }
        cfg.train.total_steps = n;
    }
    cfg.validate()?;
    crate::util::set_threads(a.threads)?;
    let priors = match &a.priors {
        Some(p) => Priors::load(p)?,
        None => {
            let seeds = cfg.train_seed_list()?;
            let opts = StandardViews {
                image_size: cfg.env.image_size,
                features: cfg.env.features,
                ..Default::default()
            };
            let (priors, report) =
                rl::priors_from_phantoms(&seeds, &PhantomConfig::default(), &ReferenceConfig::default(), &opts)
                    .context("fitting priors from the training phantoms")?;
            eprintln!("{report}");
            priors
        }
    };
    check_run_folder(&a, &priors)?;
    util::install_ctrlc();
    let opts = TrainOptions {
        out: a.out.clone(),
        resume: a.resume,
        threads: a.threads,
        progress: true,
        stop_after: None,
    };
    let s = rl::train(&cfg, &priors, &opts)?;
    let best = s.best.as_ref().map(|b| {
        format!(
            "best at {} transitions: val success {:.3}, mean steps {:.1}",
            b.step, b.success_rate, b.mean_steps
        )
    });
    println!(
        "train-rl: {} transitions, {} updates, {} episodes in {:.0} s ({:.0} transitions/s); {}; training success (last 100) {:.3} -> {}",
        s.steps,
        s.updates,
        s.episodes,
        s.wall_secs,
        s.steps_per_sec,
        best.unwrap_or_else(|| "no validation".into()),
        s.train_success_last100,
        a.out.display()
    );
    if let Some(p) = &a.json {
        util::write_atomic(p, serde_json::to_string_pretty(&s)?.as_bytes())?;
    }
    if s.interrupted {
        bail!(
            "interrupted at {} transitions: log finished, checkpoint written; continue with --resume",
            s.steps
        );
    }
    Ok(())
}
