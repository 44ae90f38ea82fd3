//! One file per subcommand: each exposes `Args` (clap) and `run(args)`.
pub mod acquire;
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
