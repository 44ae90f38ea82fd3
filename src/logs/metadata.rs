//! The `usview` metadata record: sector geometry, apex pixel, tool version and the generating
//! config, so that any reader can turn pixels into the polar coordinates of spec §2.

use super::{topics, LogError};
use crate::sim::SectorGeometry;
use std::collections::BTreeMap;

/// Format tag written under `format`; readers accept any `usview-mcap/1*`.
pub(super) const FORMAT: &str = "usview-mcap/1";

/// Contents of the `usview` MCAP metadata record (all values are strings in the file).
///
/// Keys: `format`, `tool_version`, `command`, `height`, `width`, `depth_mm`, `half_angle_deg`,
/// `apex_row`, `apex_col`, `sx_mm`, `sz_mm`, `classes`, `labels`, `frame_grouping`, `config`.
///
/// The apex pixel is the fractional (row, col) of the sector apex (probe origin) in the pixel
/// grid whose pixel centres sit at integer coordinates: for the spec §2 geometry this is
/// `(-0.5, W/2 - 0.5)`, i.e. the top edge of the image, horizontally centred.
#[derive(Debug, Clone, PartialEq)]
pub struct UsviewMetadata {
    pub geometry: SectorGeometry,
    /// Fractional `(row, col)` of the sector apex, pixel centres at integers.
    pub apex_px: (f64, f64),
    /// Version of the tool that wrote the file.
    pub tool_version: String,
    /// The subcommand that wrote the file (`simulate`, `acquire`, `train-rl`, ...).
    pub command: String,
    /// The generating config (command-line arguments and resolved configs) as JSON.
    pub config: serde_json::Value,
}

impl UsviewMetadata {
    /// Metadata for a file written by `command` with this geometry and config; the apex pixel is
    /// derived from the geometry and the version is this crate's.
    pub fn new(command: &str, geometry: SectorGeometry, config: serde_json::Value) -> Self {
        Self {
            apex_px: apex_pixel(&geometry),
            geometry,
            tool_version: env!("CARGO_PKG_VERSION").to_string(),
            command: command.to_string(),
            config,
        }
    }

    /// The record as written to the file.
    pub fn to_record(&self) -> mcap::records::Metadata {
        let g = &self.geometry;
        let classes: Vec<&str> = crate::anatomy::Entity::ALL.iter().map(|e| e.name()).collect();
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format", FORMAT.to_string());
        put("tool_version", self.tool_version.clone());
        put("command", self.command.clone());
        put("height", g.height.to_string());
        put("width", g.width.to_string());
        put("depth_mm", g.depth_mm.to_string());
        put("half_angle_deg", g.half_angle_deg.to_string());
        put("apex_row", self.apex_px.0.to_string());
        put("apex_col", self.apex_px.1.to_string());
        put("sx_mm", g.sx_mm().to_string());
        put("sz_mm", g.sz_mm().to_string());
        put("classes", classes.join(","));
        put("labels", "0 background, 1 + class id".to_string());
        put(
            "frame_grouping",
            "all messages of one sample share the MCAP sequence (= frame index) and log_time; \
             /dataset/sample is written last"
                .to_string(),
        );
        put("config", self.config.to_string());
        mcap::records::Metadata {
            name: topics::METADATA_NAME.to_string(),
            metadata: m,
        }
    }

    /// Parse and validate a `usview` record read from `path` (for messages).
    pub fn from_record(path: &str, rec: &mcap::records::Metadata) -> Result<Self, LogError> {
        let m = &rec.metadata;
        let bad = |key: &str, msg: String| LogError::BadMetadata {
            path: path.to_string(),
            key: key.to_string(),
            msg,
        };
        let get = |key: &str| m.get(key).ok_or_else(|| bad(key, "missing".to_string()));
        let num = |key: &str| -> Result<f64, LogError> {
            let s = get(key)?;
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(key, format!("not a number: {s:?}")))
        };
        let int = |key: &str| -> Result<usize, LogError> {
            let s = get(key)?;
            s.trim()
                .parse::<usize>()
                .map_err(|_| bad(key, format!("not a size: {s:?}")))
        };
        if let Some(f) = m.get("format") {
            if !f.starts_with(FORMAT) {
                return Err(bad("format", format!("unsupported format {f:?}, expected {FORMAT}")));
            }
        }
        let geometry = SectorGeometry {
            height: int("height")?,
            width: int("width")?,
            depth_mm: num("depth_mm")?,
            half_angle_deg: num("half_angle_deg")?,
        };
        geometry.validate().map_err(|source| LogError::BadGeometry {
            path: path.to_string(),
            source,
        })?;
        let default_apex = apex_pixel(&geometry);
        let apex_row = if m.contains_key("apex_row") {
            num("apex_row")?
        } else {
            default_apex.0
        };
        let apex_col = if m.contains_key("apex_col") {
            num("apex_col")?
        } else {
            default_apex.1
        };
        let config = match m.get("config") {
            Some(s) => serde_json::from_str(s).map_err(|source| LogError::MetadataJson {
                path: path.to_string(),
                key: "config",
                source,
            })?,
            None => serde_json::Value::Null,
        };
        Ok(Self {
            geometry,
            apex_px: (apex_row, apex_col),
            tool_version: m.get("tool_version").cloned().unwrap_or_default(),
            command: m.get("command").cloned().unwrap_or_default(),
            config,
        })
    }
}

/// Fractional `(row, col)` of the sector apex for the spec §2 geometry: `(-0.5, W/2 - 0.5)`.
pub(super) fn apex_pixel(g: &SectorGeometry) -> (f64, f64) {
    g.probe_to_pixel(0.0, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn record_round_trip() {
        let g = SectorGeometry::with_size(128, 96);
        let md = UsviewMetadata::new("simulate", g, serde_json::json!({"count": 3}));
        assert_eq!(md.apex_px, (-0.5, 47.5));
        let rec = md.to_record();
        assert_eq!(rec.name, "usview");
        let back = UsviewMetadata::from_record("x.mcap", &rec).unwrap();
        assert_eq!(back, md);
        let mut broken = rec.clone();
        broken.metadata.insert("depth_mm".into(), "deep".into());
        let e = UsviewMetadata::from_record("x.mcap", &broken).unwrap_err().to_string();
        assert!(e.contains("depth_mm") && !e.contains('\n'), "{e}");
    }
}
