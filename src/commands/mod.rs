//! One file per subcommand: each exposes `Args` (clap) and `run(args)`.
pub mod bench;
pub mod eval_rl;
pub mod export_yolo;
pub mod fit_priors;
pub mod phantom;
pub mod plot_reward;
pub mod simulate;
pub mod train_rl;
