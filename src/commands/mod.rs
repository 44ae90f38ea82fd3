//! One file per subcommand: each exposes `Args` (clap) and `run(args)`.
pub mod export_yolo;
pub mod phantom;
pub mod simulate;
