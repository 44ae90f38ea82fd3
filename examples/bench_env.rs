//! Environment throughput at 128x128 (and 64, 256): steps per second of one core (label slice +
//! features + reward + state per step, auto-reset included), 16 environments over the training
//! phantom of seed 1, random rotation actions. The per-core figure uses the thread's CPU time
//! (`/proc/thread-self/schedstat`), so waiting for a core on a shared machine is excluded; the
//! wall-clock figure is printed beside it, and a 2-thread `VecEnv` run for the parallel speed-up.
//!
//! `cargo run --release --example bench_env -- [STEPS_PER_ENV]`

use anyhow::Result;
use rand::RngExt;
use std::sync::Arc;
use std::time::Instant;
use usview::anatomy::Priors;
use usview::mdp::{bench_throughput, EnvVolume};
use usview::mdp::{EnvConfig, EpisodeMode, InitMode, ProbeEnv, VecEnv};
use usview::rl::{priors_from_volumes, StandardViews};
use usview::sim::Action;
use usview::util;
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;

fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn main() -> Result<()> {
    let steps: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(2000);
    let vol = EnvVolume::phantom(1, &PhantomConfig::default(), &ReferenceConfig::default())?;
    let vols: Arc<[EnvVolume]> = vec![vol].into();
    let priors: Arc<Priors> = Arc::new(priors_from_volumes(&vols, &StandardViews::default())?.0);
    println!("env throughput, phantom 1, 16 environments, {steps} steps each, random rotations");
    for size in [64usize, 128, 256] {
        let cfg = EnvConfig {
            image_size: size,
            ..Default::default()
        };
        let envs = (0..16)
            .map(|i| {
                ProbeEnv::new(
                    vols.clone(),
                    priors.clone(),
                    &cfg,
                    EpisodeMode::Train,
                    InitMode::Apex,
                    util::rng(1, i),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut venv = VecEnv::new(envs, 1)?;
        venv.reset()?;
        let mut rng = util::rng(2, 0);
        let actions: Vec<Vec<Action>> = (0..steps)
            .map(|_| (0..16).map(|_| Action(rng.random_range(0..6u8))).collect())
            .collect();
        let (w0, c0) = (Instant::now(), thread_cpu_ns());
        for a in &actions {
            venv.step(a)?;
        }
        let (wall, cpu) = (
            w0.elapsed().as_secs_f64(),
            thread_cpu_ns().zip(c0).map(|(b, a)| (b - a) as f64 * 1e-9),
        );
        let n = (steps * 16) as f64;
        let two = bench_throughput(1, size, 16, steps / 2, 2, priors.clone())?;
        println!(
            "{size:>4}x{size:<4} 1 core: {:>7.0} steps/s (CPU time), {:>7.0} steps/s (wall); 2 threads: {:>7.0} steps/s (wall)",
            cpu.map(|c| n / c).unwrap_or(f64::NAN),
            n / wall,
            two
        );
    }
    Ok(())
}
