//! One file per subcommand: each exposes `Args` (clap) and `run(args)`.
pub mod acquire;
pub mod bench;
pub mod eval_rl;
pub mod eval_seg;
pub mod export_yolo;
pub mod fit_priors;
pub mod phantom;
pub mod plot_reward;
pub mod replay;
pub mod simulate;
pub mod train_rl;
pub mod train_seg;
