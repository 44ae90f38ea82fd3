//! Configuration of the SRG module (docs/spec.md Sec. 8): the paper's two ablation switches, heads,
//! node lattice, the offset-bias form and the sector geometry that gives the nodes their polar
//! coordinates. Nested in [`SegModelConfig`](crate::seg::SegModelConfig) as `srg`.
use crate::sim::SectorGeometry;
use serde::{Deserialize, Serialize};

/// Global encoding switch (paper Table "Ablation", column "Global").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GlobalEncoding {
    /// `X~ = ReLU([G || P_g] W_g)`, `W_g: (C+2) x C`: node polar coordinates join the features.
    #[default]
    On,
    /// `X~ = ReLU(G W_g)`, `W_g: C x C`: no polar concatenation.
    Off,
}

/// Local relation switch (paper Table "Ablation", column "Local").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocalRelation {
    /// The local relation scorer and offset bias: `A = softmax(s + b)`.
    #[default]
    Full,
    /// `A = I`: every node aggregates only itself (no `W_a`, `w_b`, `b_pq` parameters).
    Identity,
}

/// Form of the learnable offset bias `b_pq` added to the scores before the softmax.
///
/// TOML: `bias = { kind = "table", bins = 31 }`, `bias = { kind = "mlp", hidden = 16 }` or
/// `bias = { kind = "none" }`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum OffsetBias {
    /// A learned `bins x bins` table over the (dtheta, dr) offsets, binned uniformly and clamped:
    /// dtheta over `[-2 theta_h, 2 theta_h]` (twice the sector's half angle: the whole opening),
    /// dr over `[-1, 1]`; `bins` odd so that a zero offset falls in the centre bin.
    Table {
        #[serde(default = "default_bins")]
        bins: usize,
    },
    /// `b_pq = w_2^T ReLU(W_1 [dtheta, dr] + c_1)` with `hidden` units (no output bias: a
    /// constant cancels in the row softmax).
    Mlp {
        #[serde(default = "default_hidden")]
        hidden: usize,
    },
    /// No bias: `A = softmax(s)`.
    None,
}

impl Default for OffsetBias {
    fn default() -> Self {
        OffsetBias::Table { bins: default_bins() }
    }
}

fn default_bins() -> usize {
    31
}

fn default_hidden() -> usize {
    16
}

fn default_heads() -> usize {
    4
}

fn default_nodes_hw() -> usize {
    16
}

/// Largest accepted offset-table side (the table has `bins^2` entries).
pub(crate) const MAX_BIAS_BINS: usize = 255;

/// Configuration of the SRG module, one per neck level (P3, P4, P5; weights not shared).
///
/// Every field has a default, so `[srg]` alone in a model config turns on the paper's module.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SrgConfig {
    /// `on` (default) or `off`.
    #[serde(default)]
    pub global: GlobalEncoding,
    /// `full` (default) or `identity`.
    #[serde(default)]
    pub local: LocalRelation,
    /// Number of value heads `H` sharing the attention matrix (default 4).
    #[serde(default = "default_heads")]
    pub heads: usize,
    /// Side of the node lattice `H' x W'` = `min(nodes_hw, H) x min(nodes_hw, W)` (default 16).
    #[serde(default = "default_nodes_hw")]
    pub nodes_hw: usize,
    /// The offset bias `b_pq` (default: 31 x 31 table).
    #[serde(default)]
    pub bias: OffsetBias,
    /// Geometry of the *source* image (before letterboxing into the network input) that gives the
    /// node centres their polar coordinates (docs/spec.md Sec. 2; default: the simulator's 256 x 256,
    /// 160 mm, 40 deg sector).
    #[serde(default)]
    pub sector: SectorGeometry,
}

impl Default for SrgConfig {
    fn default() -> Self {
        Self {
            global: GlobalEncoding::default(),
            local: LocalRelation::default(),
            heads: default_heads(),
            nodes_hw: default_nodes_hw(),
            bias: OffsetBias::default(),
            sector: SectorGeometry::default(),
        }
    }
}

/// Invalid SRG configuration values.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum SrgConfigError {
    #[error("srg.heads must be at least 1, got {0}")]
    NoHeads(usize),
    #[error("srg.nodes_hw must be at least 1, got {0}")]
    NoNodes(usize),
    #[error("srg.bias.bins must be odd and in 1..={MAX_BIAS_BINS}, got {0}")]
    BadBins(usize),
    #[error("srg.bias.hidden must be at least 1, got {0}")]
    NoHidden(usize),
    #[error("srg.sector")]
    Sector(#[source] crate::sim::GeometryError),
}

impl SrgConfig {
    /// The paper's four ablation variants differ only in these two switches.
    pub fn with_switches(global: GlobalEncoding, local: LocalRelation) -> Self {
        Self {
            global,
            local,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), SrgConfigError> {
        if self.heads == 0 {
            return Err(SrgConfigError::NoHeads(self.heads));
        }
        if self.nodes_hw == 0 {
            return Err(SrgConfigError::NoNodes(self.nodes_hw));
        }
        match self.bias {
            OffsetBias::Table { bins } if bins % 2 == 0 || bins > MAX_BIAS_BINS => {
                return Err(SrgConfigError::BadBins(bins))
            }
            OffsetBias::Mlp { hidden: 0 } => return Err(SrgConfigError::NoHidden(0)),
            _ => {}
        }
        self.sector.validate().map_err(SrgConfigError::Sector)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_table_is_the_paper_default() {
        let cfg: SrgConfig = toml::from_str("").unwrap();
        assert_eq!(cfg, SrgConfig::default());
        assert_eq!(
            (cfg.global, cfg.local, cfg.heads, cfg.nodes_hw),
            (GlobalEncoding::On, LocalRelation::Full, 4, 16)
        );
        assert_eq!(cfg.bias, OffsetBias::Table { bins: 31 });
        assert_eq!(cfg.validate(), Ok(()));
    }

    #[test]
    fn switches_and_bias_parse_and_round_trip() {
        let text = "global = \"off\"\nlocal = \"identity\"\nheads = 2\nbias = { kind = \"mlp\", hidden = 8 }\n";
        let cfg: SrgConfig = toml::from_str(text).unwrap();
        assert_eq!(cfg.global, GlobalEncoding::Off);
        assert_eq!(cfg.local, LocalRelation::Identity);
        assert_eq!(cfg.bias, OffsetBias::Mlp { hidden: 8 });
        assert_eq!(
            toml::from_str::<SrgConfig>(&toml::to_string(&cfg).unwrap()).unwrap(),
            cfg
        );
        let none: SrgConfig = toml::from_str("bias = { kind = \"none\" }").unwrap();
        assert_eq!(none.bias, OffsetBias::None);
        let table: SrgConfig = toml::from_str("bias = { kind = \"table\" }").unwrap();
        assert_eq!(table.bias, OffsetBias::Table { bins: 31 });
    }

    #[test]
    fn unknown_keys_and_values_rejected() {
        for bad in [
            "globl = \"on\"",
            "global = \"yes\"",
            "local = \"none\"",
            "bias = { kind = \"table\", hidden = 3 }",
            "bias = { kind = \"cubic\" }",
            "sector = { height = 256, width = 256, depth_mm = 160.0, half_angle_deg = 40.0, apex = 0 }",
        ] {
            assert!(toml::from_str::<SrgConfig>(bad).is_err(), "accepted {bad}");
        }
    }

    #[test]
    fn validate_rejects_bad_values() {
        let bad = |f: fn(&mut SrgConfig)| {
            let mut c = SrgConfig::default();
            f(&mut c);
            c.validate()
        };
        assert_eq!(bad(|c| c.heads = 0), Err(SrgConfigError::NoHeads(0)));
        assert_eq!(bad(|c| c.nodes_hw = 0), Err(SrgConfigError::NoNodes(0)));
        assert_eq!(
            bad(|c| c.bias = OffsetBias::Table { bins: 30 }),
            Err(SrgConfigError::BadBins(30))
        );
        assert_eq!(
            bad(|c| c.bias = OffsetBias::Mlp { hidden: 0 }),
            Err(SrgConfigError::NoHidden(0))
        );
        assert!(matches!(
            bad(|c| c.sector.depth_mm = -1.0),
            Err(SrgConfigError::Sector(_))
        ));
    }
}
