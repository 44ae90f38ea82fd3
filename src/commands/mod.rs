//! One file per subcommand: each exposes `Args` (clap) and `run(args)`; the argument groups
//! several commands share live in [`args`].
pub mod acquire;
pub mod args;
pub mod bench;
pub mod eval_rl;
pub mod eval_seg;
pub mod export_yolo;
pub mod fit_priors;
pub mod merge_data;
pub mod phantom;
pub mod plot_reward;
pub mod replay;
pub mod seg_figure;
pub mod simulate;
pub mod train_rl;
pub mod train_seg;

pub use args::StartArgs;
