//! One file per subcommand: each exposes `Args` (clap) and `run(args)`.
pub mod bench;
pub mod export_yolo;
pub mod fit_priors;
pub mod phantom;
pub mod simulate;
