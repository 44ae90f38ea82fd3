//! The learnable offset bias `b_pq` over the pairwise (dtheta, dr) node offsets: a binned
//! table (default) or a small MLP. Both start at zero, so an untrained bias leaves `A` unchanged.
use super::config::OffsetBias;
use crate::seg::conv::TORCH_CONV_WEIGHT_INIT;
use tch::nn::{self, Init};
use tch::Tensor;

/// `b_pq` as configured by [`OffsetBias`]. Paths: `table` (`bins x bins`, rows dtheta, columns
/// dr), or `fc1.{weight,bias}` (`hidden x 2`, `hidden`) and `fc2.weight` (`1 x hidden`).
#[derive(Debug)]
pub(crate) enum OffsetBiasModule {
    Table { table: Tensor },
    Mlp { fc1: nn::Linear, fc2: nn::Linear },
    None,
}

impl OffsetBiasModule {
    pub(crate) fn new(p: &nn::Path, cfg: OffsetBias) -> Self {
        match cfg {
            OffsetBias::Table { bins } => {
                let n = bins as i64;
                Self::Table {
                    table: p.var("table", &[n, n], Init::Const(0.0)),
                }
            }
            OffsetBias::Mlp { hidden } => {
                let h = hidden as i64;
                let bound = 1.0 / 2f64.sqrt(); // PyTorch nn.Linear default, fan_in = 2
                let fc1_cfg = nn::LinearConfig {
                    ws_init: TORCH_CONV_WEIGHT_INIT,
                    bs_init: Some(Init::Uniform { lo: -bound, up: bound }),
                    bias: true,
                };
                let fc2_cfg = nn::LinearConfig {
                    ws_init: Init::Const(0.0),
                    bs_init: None,
                    bias: false,
                };
                Self::Mlp {
                    fc1: nn::linear(p / "fc1", 2, h, fc1_cfg),
                    fc2: nn::linear(p / "fc2", h, 1, fc2_cfg),
                }
            }
            OffsetBias::None => Self::None,
        }
    }

    /// Number of parameters `cfg` creates (`bins^2`, `4 hidden` or 0).
    #[cfg(test)]
    pub(crate) fn num_params(cfg: OffsetBias) -> i64 {
        match cfg {
            OffsetBias::Table { bins } => (bins * bins) as i64,
            OffsetBias::Mlp { hidden } => 4 * hidden as i64,
            OffsetBias::None => 0,
        }
    }

    /// `(N, N)` bias from the pair offsets `(N, N, 2)` or, for the table, the precomputed flat
    /// bin index `(N, N)` (see [`super::geometry::table_index`]); `None` without a bias.
    pub(crate) fn forward(&self, offsets: &Tensor, table_index: Option<&Tensor>) -> Option<Tensor> {
        match self {
            Self::Table { table } => {
                let index = table_index.expect("a table bias needs the bin index (built with the node geometry)");
                Some(table.flatten(0, 1).take(index)) // [N, N]
            }
            Self::Mlp { fc1, fc2 } => Some(offsets.apply(fc1).relu().apply(fc2).squeeze_dim(-1)), // [N, N]
            Self::None => None,
        }
    }
}
