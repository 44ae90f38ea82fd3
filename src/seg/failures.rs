//! The paper's three segmentation failure modes (Sec. III-A, "Special Case" set), counted per GT
//! structure on the confident detections (score >= the semantic threshold, what the closed loop
//! uses):
//!
//! - **missed structure**: no confident detection of any class covers the GT instance
//!   (mask IoU >= [`FAILURE_IOU`]), e.g. the RV under a lung shadow;
//! - **wrong class**: no detection of its class covers it, but one of another class does (low
//!   inter-class contrast: an atrium labelled as the other);
//! - **duplicate instance**: a class detected more often than it has GT instances (at least
//!   twice), e.g. a chamber split in two by speckle or dropout; each extra detection counts once.
use serde::{Deserialize, Serialize};

/// Mask IoU at which a detection "covers" a GT instance.
pub const FAILURE_IOU: f32 = 0.5;

/// Failure-mode counts over a set of images (totals and per class, `[missed, wrong, duplicate]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FailureCounts {
    pub images: usize,
    pub gt_instances: usize,
    pub missed_structure: usize,
    pub wrong_class: usize,
    pub duplicate_instance: usize,
    /// Images with at least one failure of any kind.
    pub images_with_failure: usize,
    /// Per class id: `[missed, wrong class, duplicate]`.
    pub per_class: Vec<[usize; 3]>,
}

impl FailureCounts {
    pub fn new(num_classes: usize) -> Self {
        Self {
            per_class: vec![[0; 3]; num_classes],
            ..Self::default()
        }
    }

    /// Adds one image: GT classes (`M`), confident detection classes (`N`) and their mask IoU,
    /// `(M, N)` row-major with GT rows. Class ids outside `0..num_classes` are ignored.
    pub fn add_image(&mut self, gt_classes: &[i64], pred_classes: &[i64], iou: &[f32]) {
        let (m, n) = (gt_classes.len(), pred_classes.len());
        assert_eq!(iou.len(), m * n, "iou must be M x N");
        let nc = self.per_class.len();
        let before = self.missed_structure + self.wrong_class + self.duplicate_instance;
        self.images += 1;
        self.gt_instances += m;
        for (g, &gc) in gt_classes.iter().enumerate() {
            let row = &iou[g * n..(g + 1) * n];
            let same = row
                .iter()
                .zip(pred_classes)
                .any(|(&v, &pc)| pc == gc && v >= FAILURE_IOU);
            let other = row
                .iter()
                .zip(pred_classes)
                .any(|(&v, &pc)| pc != gc && v >= FAILURE_IOU);
            let k = match (same, other) {
                (true, _) => continue,
                (false, true) => 1,
                (false, false) => 0,
            };
            if k == 0 {
                self.missed_structure += 1;
            } else {
                self.wrong_class += 1;
            }
            if let Some(c) = usize::try_from(gc).ok().filter(|&c| c < nc) {
                self.per_class[c][k] += 1;
            }
        }
        for c in 0..nc as i64 {
            let np = pred_classes.iter().filter(|&&p| p == c).count();
            let ng = gt_classes.iter().filter(|&&g| g == c).count();
            if np >= 2 && np > ng.max(1) {
                let extra = np - ng.max(1);
                self.duplicate_instance += extra;
                self.per_class[c as usize][2] += extra;
            }
        }
        if self.missed_structure + self.wrong_class + self.duplicate_instance > before {
            self.images_with_failure += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_mode_on_a_hand_made_image() {
        let mut f = FailureCounts::new(4);
        // GT: RV(0), LV(1), RA(2). Three LV detections: one covers the LV, one covers the RA
        // (wrong class), one covers nothing; nothing covers the RV (missed). Three LV
        // detections for one LV: two duplicates.
        let gt = [0, 1, 2];
        let pred = [1, 1, 1];
        #[rustfmt::skip]
        let iou = [
            0.0, 0.0, 0.1,  // RV: nothing >= 0.5 -> missed
            0.9, 0.0, 0.3,  // LV: covered by its class
            0.0, 0.7, 0.0,  // RA: covered by an LV detection -> wrong class
        ];
        f.add_image(&gt, &pred, &iou);
        assert_eq!((f.missed_structure, f.wrong_class, f.duplicate_instance), (1, 1, 2));
        assert_eq!(f.per_class[0], [1, 0, 0]);
        assert_eq!(f.per_class[2], [0, 1, 0]);
        assert_eq!(f.per_class[1], [0, 0, 2]);
        assert_eq!((f.images, f.gt_instances, f.images_with_failure), (1, 3, 1));
    }

    #[test]
    fn a_clean_image_and_split_gt() {
        let mut f = FailureCounts::new(3);
        // Two GT fragments of class 1 and two detections of class 1: not a duplicate.
        f.add_image(&[1, 1], &[1, 1], &[0.8, 0.1, 0.0, 0.6]);
        // No GT, no detections.
        f.add_image(&[], &[], &[]);
        // No GT of class 2 but one detection: a false positive, not a duplicate.
        f.add_image(&[], &[2], &[]);
        assert_eq!((f.missed_structure, f.wrong_class, f.duplicate_instance), (0, 0, 0));
        assert_eq!((f.images, f.images_with_failure), (3, 0));
    }
}
