//! The cardiac entities of the A4C view, their segmentation class ids and internal label codes.
//!
//! Label volumes store one compact `u8` code per voxel (see [`code`]): `1 + class id` for the seven
//! segmented entities, then the unsegmented structures and the tissue classes used by the renderer.
//! A label slice therefore *is* the `/us/labels` class map (0 background, 1 + class id).

use serde::{Deserialize, Serialize};

/// A segmented entity; the discriminant is the segmentation class id (spec §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Entity {
    RV = 0,
    LV = 1,
    RA = 2,
    LA = 3,
    MV = 4,
    TV = 5,
    AO = 6,
}

/// Number of segmentation classes (RV, LV, RA, LA, MV, TV, AO).
pub const NUM_CLASSES: usize = 7;

impl Entity {
    pub const ALL: [Entity; NUM_CLASSES] = [
        Entity::RV,
        Entity::LV,
        Entity::RA,
        Entity::LA,
        Entity::MV,
        Entity::TV,
        Entity::AO,
    ];
    /// Segmentation class id (0..7).
    pub fn class_id(self) -> usize {
        self as usize
    }
    /// Compact label code in volumes and class maps (`1 + class id`).
    pub fn code(self) -> u8 {
        self as u8 + 1
    }
    pub fn from_class_id(id: usize) -> Option<Entity> {
        Entity::ALL.get(id).copied()
    }
    /// Entity of a compact label code, if the code is a segmented entity.
    pub fn from_code(code: u8) -> Option<Entity> {
        if (1..=NUM_CLASSES as u8).contains(&code) {
            Some(Entity::ALL[(code - 1) as usize])
        } else {
            None
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Entity::RV => "RV",
            Entity::LV => "LV",
            Entity::RA => "RA",
            Entity::LA => "LA",
            Entity::MV => "MV",
            Entity::TV => "TV",
            Entity::AO => "AO",
        }
    }
    pub fn from_name(name: &str) -> Option<Entity> {
        Entity::ALL
            .iter()
            .copied()
            .find(|e| e.name().eq_ignore_ascii_case(name))
    }
    /// MM-WHS 2017 label value (valves are derived and use internal codes 421 / 551).
    pub fn mmwhs_label(self) -> u16 {
        match self {
            Entity::RV => 600,
            Entity::LV => 500,
            Entity::RA => 550,
            Entity::LA => 420,
            Entity::MV => 421,
            Entity::TV => 551,
            Entity::AO => 820,
        }
    }
}

impl std::fmt::Display for Entity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Class map of a label slice in place: the segmented entities' codes (1 + class id) kept,
/// everything else (myocardium, pericardium, lung, ...) 0.
pub fn to_class_map(labels: &mut [u8]) {
    for c in labels.iter_mut() {
        if *c as usize > NUM_CLASSES {
            *c = code::BACKGROUND;
        }
    }
}

/// Compact `u8` label codes used inside label volumes and label slices.
pub mod code {
    pub const BACKGROUND: u8 = 0;
    pub const RV: u8 = 1;
    pub const LV: u8 = 2;
    pub const RA: u8 = 3;
    pub const LA: u8 = 4;
    pub const MV: u8 = 5;
    pub const TV: u8 = 6;
    pub const AO: u8 = 7;
    /// LV myocardium (MM-WHS 205), not segmented.
    pub const MYO: u8 = 8;
    /// Pulmonary artery (MM-WHS 850), not segmented.
    pub const PA: u8 = 9;
    /// Tissue codes below are not MM-WHS labels: only generated phantoms carry them; the renderer
    /// uses them for echogenicity. Real volumes have background (0) there.
    /// Non-LV cardiac wall: RV free wall, atrial walls, interatrial septum, vessel walls.
    pub const CARDIAC_WALL: u8 = 20;
    /// Pericardium and epicardial fat.
    pub const PERICARDIUM: u8 = 21;
    /// Chest wall: skin, subcutaneous fat, intercostal muscle.
    pub const CHEST_WALL: u8 = 22;
    /// Lung (air: total reflection, shadow behind).
    pub const LUNG: u8 = 23;
    /// Other soft tissue (mediastinum, liver, diaphragm).
    pub const SOFT_TISSUE: u8 = 24;
    /// Rib (bone: strong reflection, acoustic shadow).
    pub const RIB: u8 = 25;
    /// First code that is tissue rather than heart.
    pub const FIRST_TISSUE: u8 = 20;

    /// MM-WHS 2017 label value to compact code (`None` for unknown values).
    pub(crate) fn from_mmwhs(label: i64) -> Option<u8> {
        Some(match label {
            0 => BACKGROUND,
            600 => RV,
            500 => LV,
            550 => RA,
            420 => LA,
            421 => MV,
            551 => TV,
            820 => AO,
            205 => MYO,
            850 => PA,
            _ => return None,
        })
    }
    /// Compact code to the label value written in NIfTI files (MM-WHS codes; tissue codes are
    /// written as 1000 + code so they never collide with MM-WHS values).
    pub fn to_mmwhs(code: u8) -> u16 {
        match code {
            RV => 600,
            LV => 500,
            RA => 550,
            LA => 420,
            MV => 421,
            TV => 551,
            AO => 820,
            MYO => 205,
            PA => 850,
            BACKGROUND => 0,
            other => 1000 + other as u16,
        }
    }
    /// Inverse of [`to_mmwhs`] including the phantom tissue codes.
    pub fn from_file_label(label: i64) -> Option<u8> {
        if let Some(c) = from_mmwhs(label) {
            return Some(c);
        }
        if (1020..=1025).contains(&label) {
            return Some((label - 1000) as u8);
        }
        None
    }
}

/// The A4C view sets of the paper (Sec. II-B): target entities, excluded entities, target pairs.
pub mod a4c {
    use super::Entity;
    pub const C_IN: [Entity; 4] = [Entity::LV, Entity::RV, Entity::LA, Entity::RA];
    pub(crate) const C_EX: [Entity; 1] = [Entity::AO];
    pub const P_TAR: [(Entity, Entity); 4] = [
        (Entity::LV, Entity::RV),
        (Entity::LA, Entity::RA),
        (Entity::LV, Entity::LA),
        (Entity::RV, Entity::RA),
    ];
    /// Pair key used in priors files (`LV-RV`, ...).
    pub fn pair_key(pair: (Entity, Entity)) -> String {
        format!("{}-{}", pair.0.name(), pair.1.name())
    }
}

/// Display colours of the segmentation classes (RV, LV, RA, LA, MV, TV, AO), RGB in [0, 1].
const CLASS_RGB: [[f64; 3]; 7] = [
    [0.20, 0.45, 0.95],
    [0.90, 0.20, 0.20],
    [0.30, 0.80, 0.95],
    [0.95, 0.60, 0.20],
    [0.95, 0.95, 0.30],
    [0.60, 0.95, 0.40],
    [0.80, 0.40, 0.95],
];

/// Display colour of segmentation class `class_id` (RV, LV, RA, LA, MV, TV, AO), RGB in [0, 1];
/// white for any other id. One palette for the Foxglove annotations, the colour label images and
/// the figures.
pub fn class_rgb(class_id: usize) -> [f64; 3] {
    CLASS_RGB.get(class_id).copied().unwrap_or([1.0, 1.0, 1.0])
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn codes_round_trip() {
        for e in Entity::ALL {
            assert_eq!(Entity::from_code(e.code()), Some(e));
            assert_eq!(Entity::from_class_id(e.class_id()), Some(e));
            assert_eq!(Entity::from_name(e.name()), Some(e));
            assert_eq!(code::from_mmwhs(e.mmwhs_label() as i64), Some(e.code()));
        }
        for c in [code::MYO, code::PA, code::LUNG, code::RIB] {
            assert_eq!(code::from_file_label(code::to_mmwhs(c) as i64), Some(c));
        }
        assert_eq!(code::from_mmwhs(7), None);
    }
}
