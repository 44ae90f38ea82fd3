//! Command-line interface: the clap types. Each subcommand's arguments live beside its
//! implementation in `commands/<cmd>.rs`.
use crate::commands;
use clap::{Parser, Subcommand};

/// usview: autonomous robotic cardiac ultrasound. Teaches a robot-held probe to find the apical
/// four-chamber (A4C) view from anatomical priors.
///
/// Pipeline: phantom/simulate (+ merge-data) → train-seg / fit-priors / train-rl → acquire --robot-sim → replay.
#[derive(Parser, Debug)]
#[command(name = "usview", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Generate one procedural adult heart label volume (MM-WHS label codes) as NIfTI.
    Phantom(commands::phantom::Args),
    /// Fit the Gaussian anatomical priors of the A4C features from standard views.
    FitPriors(commands::fit_priors::Args),
    /// Plot the reward landscape around the reference A4C pose for phantom seeds.
    PlotReward(commands::plot_reward::Args),
    /// Benchmark hot paths against baselines in the same run (slicer vs scipy/numpy, renderer,
    /// segmenter vs Ultralytics predict).
    Bench(commands::bench::Args),
    /// Render views (B-mode image + class map + pose) of phantoms or NIfTI volumes into a dataset MCAP.
    Simulate(commands::simulate::Args),
    /// Train the probe-adjustment agent (Double DQN) in the voxel-slicing simulator.
    TrainRl(commands::train_rl::Args),
    /// Evaluate a trained agent (success, steps, plane error, per deviation level) vs baselines.
    EvalRl(commands::eval_rl::Args),
    /// Train the YOLO11-seg baseline (or SRG-YOLO by config) on a dataset; writes a run folder.
    TrainSeg(commands::train_seg::Args),
    /// Evaluate segmentation weights: mask/box mAP50 and mAP50-95, precision, recall, mIoU, mDice.
    EvalSeg(commands::eval_seg::Args),
    /// Ground truth beside several segmenters on the same frames (PNG grid).
    SegFigure(commands::seg_figure::Args),
    /// Merge dataset MCAPs (simulated views, closed-loop run logs) into one, with provenance.
    MergeData(commands::merge_data::Args),
    /// Export a dataset MCAP as an Ultralytics YOLO-seg folder (data.yaml, images, polygon labels).
    ExportYolo(commands::export_yolo::Args),
    /// The closed loop: simulated robot, rendered frames, segmentation, features, the agent,
    /// until the stop rule; prints the results table and logs a run MCAP.
    Acquire(commands::acquire::Args),
    /// Summarise a run MCAP of `acquire`; draw its representative-acquisition figure; re-check it.
    Replay(commands::replay::Args),
}

/// Dispatch a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Phantom(a) => commands::phantom::run(a),
        Command::Bench(a) => commands::bench::run(a),
        Command::PlotReward(a) => commands::plot_reward::run(a),
        Command::FitPriors(a) => commands::fit_priors::run(a),
        Command::Simulate(a) => commands::simulate::run(a),
        Command::ExportYolo(a) => commands::export_yolo::run(a),
        Command::MergeData(a) => commands::merge_data::run(a),
        Command::TrainRl(a) => commands::train_rl::run(a),
        Command::EvalRl(a) => commands::eval_rl::run(a),
        Command::Acquire(a) => commands::acquire::run(a),
        Command::Replay(a) => commands::replay::run(a),
        Command::TrainSeg(a) => commands::train_seg::run(a),
        Command::EvalSeg(a) => commands::eval_seg::run(a),
        Command::SegFigure(a) => commands::seg_figure::run(a),
    }
}
