//! The segmentation model's configuration (scale, classes, input size): small, serde, validated,
//! saved beside the weights.
use super::srg::{SrgConfig, SrgConfigError};
use serde::{Deserialize, Serialize};

/// YOLO11 model scale, with Ultralytics' `[depth, width, max_channels]` multiples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scale {
    N,
    S,
    M,
    L,
    X,
}

/// Compound-scaling multiples of one [`Scale`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Multiples {
    pub depth: f64,
    pub width: f64,
    pub max_channels: i64,
}

impl Multiples {
    /// Channels of a layer whose yaml width is `c`: `ceil(min(c, max_channels) * width / 8) * 8`.
    pub fn channels(&self, c: i64) -> i64 {
        let x = c.min(self.max_channels) as f64 * self.width;
        ((x / 8.0).ceil() as i64) * 8
    }

    /// Repeats of a block whose yaml repeat count is `n`: `max(round(n * depth), 1)` when `n > 1`.
    pub fn repeats(&self, n: i64) -> i64 {
        if n > 1 {
            ((n as f64 * self.depth).round() as i64).max(1)
        } else {
            n
        }
    }
}

impl Scale {
    pub fn multiples(self) -> Multiples {
        let (depth, width, max_channels) = match self {
            Scale::N => (0.50, 0.25, 1024),
            Scale::S => (0.50, 0.50, 1024),
            Scale::M => (0.50, 1.00, 512),
            Scale::L => (1.00, 1.00, 512),
            Scale::X => (1.00, 1.50, 512),
        };
        Multiples {
            depth,
            width,
            max_channels,
        }
    }

    /// m, l and x use C3k inner blocks in every C3k2 (Ultralytics forces `c3k = True`).
    pub fn forces_c3k(self) -> bool {
        matches!(self, Scale::M | Scale::L | Scale::X)
    }
}

/// Invalid model configuration values.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SegConfigError {
    #[error("num_classes must be at least 1, got {0}")]
    NoClasses(usize),
    #[error("imgsz must be a positive multiple of 32 (the largest stride), got {0}")]
    BadImgsz(usize),
    #[error("in_channels must be at least 1, got {0}")]
    NoInputChannels(usize),
    #[error(transparent)]
    Srg(#[from] SrgConfigError),
}

/// Configuration of a YOLO11-seg model. Every field changes the weights or what they expect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegModelConfig {
    /// Model scale, `n` or `s` (also `m`, `l`, `x`).
    pub scale: Scale,
    /// Number of segmentation classes (7 for usview: RV, LV, RA, LA, MV, TV, AO).
    pub num_classes: usize,
    /// Square network input side in pixels (letterbox target), a multiple of 32.
    pub imgsz: usize,
    /// Input image channels: 3 as in Ultralytics (grey frames replicated, COCO weights usable),
    /// or 1 to feed mono8 B-mode frames directly.
    #[serde(default = "default_in_channels")]
    pub in_channels: usize,
    /// The SRG module between neck and head (docs/spec.md Sec. 8); absent: plain YOLO11-seg.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub srg: Option<SrgConfig>,
}

fn default_in_channels() -> usize {
    3
}

/// Default network input: the simulator's 256 x 256 sector image (docs/spec.md Sec. 2).
pub(super) const DEFAULT_IMGSZ: usize = 256;

impl SegModelConfig {
    /// YOLO11n-seg with `num_classes` classes at the default input size.
    pub fn n(num_classes: usize) -> Self {
        Self::with_scale(Scale::N, num_classes)
    }

    /// YOLO11s-seg with `num_classes` classes at the default input size.
    pub fn s(num_classes: usize) -> Self {
        Self::with_scale(Scale::S, num_classes)
    }

    pub fn with_scale(scale: Scale, num_classes: usize) -> Self {
        Self {
            scale,
            num_classes,
            imgsz: DEFAULT_IMGSZ,
            in_channels: default_in_channels(),
            srg: None,
        }
    }

    /// The same configuration at another input size.
    pub fn with_imgsz(self, imgsz: usize) -> Self {
        Self { imgsz, ..self }
    }

    /// The same configuration with the SRG module `srg` (or without, for `None`).
    pub fn with_srg(self, srg: Option<SrgConfig>) -> Self {
        Self { srg, ..self }
    }

    pub fn validate(&self) -> Result<(), SegConfigError> {
        if self.num_classes == 0 {
            return Err(SegConfigError::NoClasses(self.num_classes));
        }
        if self.imgsz == 0 || !self.imgsz.is_multiple_of(32) {
            return Err(SegConfigError::BadImgsz(self.imgsz));
        }
        if self.in_channels == 0 {
            return Err(SegConfigError::NoInputChannels(self.in_channels));
        }
        if let Some(srg) = &self.srg {
            srg.validate()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_and_repeats_follow_ultralytics() {
        let n = Scale::N.multiples();
        assert_eq!([n.channels(64), n.channels(256), n.channels(1024)], [16, 64, 256]);
        assert_eq!(n.repeats(2), 1);
        let m = Scale::M.multiples();
        assert_eq!(m.channels(1024), 512);
        assert_eq!(Scale::L.multiples().repeats(2), 2);
        assert_eq!(Scale::X.multiples().channels(1024), 768);
    }

    #[test]
    fn toml_round_trip_and_unknown_keys_rejected() {
        let cfg = SegModelConfig::s(7).with_imgsz(320);
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(toml::from_str::<SegModelConfig>(&text).unwrap(), cfg);
        let minimal: SegModelConfig = toml::from_str("scale = \"n\"\nnum_classes = 7\nimgsz = 256\n").unwrap();
        assert_eq!(minimal, SegModelConfig::n(7));
        assert!(toml::from_str::<SegModelConfig>("scale = \"n\"\nnum_classes = 7\nimgsz = 256\nsrg = 1\n").is_err());
        assert!(toml::from_str::<SegModelConfig>("scale = \"q\"\nnum_classes = 7\nimgsz = 256\n").is_err());
    }

    #[test]
    fn validate_rejects_bad_values() {
        assert_eq!(SegModelConfig::n(7).validate(), Ok(()));
        assert_eq!(SegModelConfig::n(0).validate(), Err(SegConfigError::NoClasses(0)));
        assert_eq!(
            SegModelConfig::n(7).with_imgsz(250).validate(),
            Err(SegConfigError::BadImgsz(250))
        );
        let grey = SegModelConfig {
            in_channels: 0,
            ..SegModelConfig::n(7)
        };
        assert_eq!(grey.validate(), Err(SegConfigError::NoInputChannels(0)));
        let srg = SrgConfig {
            heads: 0,
            ..SrgConfig::default()
        };
        let bad = SegModelConfig::n(7).with_srg(Some(srg));
        assert_eq!(bad.validate(), Err(SegConfigError::Srg(SrgConfigError::NoHeads(0))));
    }

    #[test]
    fn srg_section_is_optional_and_round_trips() {
        use crate::seg::{GlobalEncoding, LocalRelation};
        let plain: SegModelConfig = toml::from_str("scale = \"n\"\nnum_classes = 7\nimgsz = 256\n").unwrap();
        assert_eq!(plain.srg, None);
        assert!(!toml::to_string(&plain).unwrap().contains("srg"));
        let text = "scale = \"s\"\nnum_classes = 7\nimgsz = 256\n[srg]\nglobal = \"off\"\nlocal = \"identity\"\n";
        let cfg: SegModelConfig = toml::from_str(text).unwrap();
        let srg = SrgConfig::with_switches(GlobalEncoding::Off, LocalRelation::Identity);
        assert_eq!(cfg, SegModelConfig::s(7).with_srg(Some(srg)));
        assert_eq!(
            toml::from_str::<SegModelConfig>(&toml::to_string(&cfg).unwrap()).unwrap(),
            cfg
        );
        assert!(toml::from_str::<SegModelConfig>(&format!("{text}glob = 1\n")).is_err());
    }
}
