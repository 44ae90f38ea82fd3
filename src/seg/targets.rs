//! Ground truth of a training batch as the segmentation loss reads it: per-image instances
//! (class, xyxy box in input pixels) and one overlap label map per image at mask resolution.
//!
//! **Overlap label map** (Ultralytics `overlap_mask=True`, the default): a `(H/4, W/4)` Int64 map,
//! 0 background and `k + 1` where instance `k` of that image is. Instances are ordered by mask area,
//! largest first, and painted in that order, so smaller instances lie on top where masks overlap;
//! the instance list must use the same order ([`overlap_label_map`] returns it).
use tch::{Kind, Tensor};

/// One ground-truth instance of an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtInstance {
    /// Segmentation class id, `0..nc`.
    pub class_id: usize,
    /// Box `[x1, y1, x2, y2]` in network-input pixels (after letterbox / augmentation).
    pub box_xyxy_px: [f32; 4],
}

/// Ground truth of a batch of `B` images.
#[derive(Debug)]
pub struct SegTargets {
    /// Per image, its instances in overlap-map order (instance `k` is painted `k + 1`).
    pub instances: Vec<Vec<GtInstance>>,
    /// `(B, H/4, W/4)` integer overlap label maps, the prototype resolution of the model.
    pub overlap_masks: Tensor,
}

/// Overlap label map of one image from per-instance masks `(N, H, W)` (any kind, nonzero = inside).
///
/// Returns `(map (H, W) Int64, order)`: instances sorted by area, largest first (stable for equal
/// areas, where Ultralytics' `np.argsort` is not), painted `k + 1` in that order; `order[k]` is the
/// input index of label `k + 1`, so reorder the instance list with it.
///
/// # Panics
/// If `masks` is not 3-dimensional.
pub fn overlap_label_map(masks: &Tensor) -> (Tensor, Vec<usize>) {
    let (n, h, w) = masks.size3().expect("masks must be (N, H, W)");
    let binary = masks.ne(0);
    let areas = Vec::<i64>::try_from(
        binary
            .sum_dim_intlist([1, 2].as_slice(), false, Kind::Int64)
            .to_device(tch::Device::Cpu),
    )
    .expect("a 1-D Int64 tensor converts to Vec<i64>");
    let mut order: Vec<usize> = (0..n as usize).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(areas[i]));
    let mut map = Tensor::zeros([h, w], (Kind::Int64, masks.device()));
    for (k, &i) in order.iter().enumerate() {
        let _ = map.masked_fill_(&binary.get(i as i64), k as i64 + 1);
    }
    (map, order)
}

/// Per-instance Bool masks `(n, H, W)` from an overlap label map `(H, W)`: mask `k` is `map == k + 1`
/// (what Ultralytics' validator compares predictions with).
pub(super) fn masks_from_overlap(map: &Tensor, n: i64) -> Tensor {
    let index = Tensor::arange_start(1, n + 1, (Kind::Int64, map.device())).view([n, 1, 1]);
    map.to_kind(Kind::Int64).unsqueeze(0).eq_tensor(&index)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn small_instances_are_painted_on_top_and_order_is_returned() {
        let masks = Tensor::zeros([2, 4, 4], (Kind::Uint8, Device::Cpu));
        let _ = masks.get(0).narrow(0, 1, 1).narrow(1, 1, 1).fill_(1); // small, listed first
        let _ = masks.get(1).narrow(0, 0, 3).narrow(1, 0, 3).fill_(1); // large
        let (map, order) = overlap_label_map(&masks);
        assert_eq!(order, vec![1, 0]);
        assert_eq!(map.int64_value(&[1, 1]), 2, "small instance on top");
        assert_eq!(map.int64_value(&[0, 0]), 1);
        assert_eq!(map.int64_value(&[3, 3]), 0);
        let back = masks_from_overlap(&map, 2);
        assert_eq!(back.size(), vec![2, 4, 4]);
        assert_eq!(
            back.get(0).sum(Kind::Int64).int64_value(&[]),
            8,
            "large minus the covered pixel"
        );
        assert_eq!(back.get(1).sum(Kind::Int64).int64_value(&[]), 1);
    }
}
