//! Decoding of raw head outputs: anchor points, the DFL expectation, distances → boxes, and the
//! inference tensor `(B, 4 + nc + 32, A)` (xywh in input pixels, sigmoid scores, raw coefficients).
use super::head::{SegOutput, REG_MAX};
use tch::{Device, Kind, Tensor};

/// Anchor points (cell centres, `x + 0.5`, `y + 0.5`, in grid cells of their level) and their
/// strides, levels concatenated P3 first, row-major: `((A, 2) [x, y], (A, 1))`.
pub(super) fn anchor_points(
    feature_sizes: &[(i64, i64)],
    strides: &[i64],
    kind: Kind,
    device: Device,
) -> (Tensor, Tensor) {
    let mut points = Vec::with_capacity(feature_sizes.len());
    let mut stride_col = Vec::with_capacity(feature_sizes.len());
    for (&(h, w), &s) in feature_sizes.iter().zip(strides) {
        let sx = Tensor::arange(w, (kind, device)) + 0.5;
        let sy = Tensor::arange(h, (kind, device)) + 0.5;
        let grid = Tensor::meshgrid_indexing(&[&sy, &sx], "ij"); // [sy (h,w), sx (h,w)]
        points.push(Tensor::stack(&[&grid[1], &grid[0]], -1).view([h * w, 2]));
        stride_col.push(Tensor::full([h * w, 1], s as f64, (kind, device)));
    }
    (Tensor::cat(&points, 0), Tensor::cat(&stride_col, 0))
}

/// Expected distance per side from DFL logits: `(B, 4*REG_MAX, A) → (B, 4, A)` in grid cells,
/// `sum_bin softmax(logits)_bin * bin` (the same as the frozen [`super::Dfl`] conv).
pub fn dfl_expectation(box_dist: &Tensor) -> Tensor {
    let (b, _, a) = box_dist.size3().expect("box_dist must be (B, 4*REG_MAX, A)");
    let bins = Tensor::arange(REG_MAX, (box_dist.kind(), box_dist.device())).view([1, 1, REG_MAX, 1]);
    (box_dist.view([b, 4, REG_MAX, a]).softmax(2, box_dist.kind()) * bins).sum_dim_intlist(2, false, None)
}

/// Distances `(B, 4, A)` [l, t, r, b] around anchors `(A, 2)` → boxes `(B, 4, A)` [x1, y1, x2, y2],
/// in the anchors' units.
pub(super) fn dist_to_xyxy(ltrb: &Tensor, anchors: &Tensor) -> Tensor {
    let a = anchors.transpose(0, 1).unsqueeze(0); // [1, 2, A]
    let lt = ltrb.narrow(1, 0, 2);
    let rb = ltrb.narrow(1, 2, 2);
    Tensor::cat(&[&a - lt, &a + rb], 1)
}

/// Boxes `(B, 4, A)` [x1, y1, x2, y2] → [cx, cy, w, h].
pub(super) fn xyxy_to_xywh(xyxy: &Tensor) -> Tensor {
    let p1 = xyxy.narrow(1, 0, 2);
    let p2 = xyxy.narrow(1, 2, 2);
    Tensor::cat(&[(&p1 + &p2) / 2.0, &p2 - &p1], 1)
}

/// Inference form of the model outputs, as Ultralytics' eval-mode Segment returns it:
/// `(B, 4 + nc + 32, A)` with rows `[cx, cy, w, h]` in input pixels, `nc` sigmoid class
/// scores, and 32 raw mask coefficients. The prototypes stay in `out.proto`.
///
/// Always computed and returned in fp32, whatever the model's dtype (bf16 cannot hold
/// pixel coordinates of large grids exactly).
pub fn decode_predictions(out: &SegOutput) -> Tensor {
    let device = out.box_dist.device();
    let (anchors, strides) = anchor_points(&out.feature_sizes, &out.strides, Kind::Float, device);
    let box_dist = out.box_dist.to_kind(Kind::Float);
    let xyxy = dist_to_xyxy(&dfl_expectation(&box_dist), &anchors);
    let xywh_px = xyxy_to_xywh(&xyxy) * strides.transpose(0, 1).unsqueeze(0); // [B, 4, A]
    let scores = out.cls_logits.to_kind(Kind::Float).sigmoid();
    Tensor::cat(&[xywh_px, scores, out.mask_coeffs.to_kind(Kind::Float)], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seg::STRIDES;

    #[test]
    fn anchors_are_cell_centres_row_major() {
        let (pts, st) = anchor_points(&[(2, 3), (1, 2), (1, 1)], &STRIDES, Kind::Float, Device::Cpu);
        assert_eq!(pts.size(), vec![6 + 2 + 1, 2]);
        let v: Vec<f32> = pts.flatten(0, 1).try_into().unwrap();
        assert_eq!(&v[..12], &[0.5, 0.5, 1.5, 0.5, 2.5, 0.5, 0.5, 1.5, 1.5, 1.5, 2.5, 1.5]);
        let s: Vec<f32> = st.flatten(0, 1).try_into().unwrap();
        assert_eq!(s, vec![8., 8., 8., 8., 8., 8., 16., 16., 32.]);
    }

    #[test]
    fn decode_peaked_distributions_gives_pixel_boxes() {
        // One P3 cell at (col 1, row 0) of a 1x2 P3, 1x1 P4, 1x1 P5 grid; distances l,t,r,b = 1,2,3,4
        // cells as sharply peaked DFL logits.
        let sizes = [(1, 2), (1, 1), (1, 1)];
        let a = 4;
        let box_dist = Tensor::full([1, 4 * REG_MAX, a], -50.0, (Kind::Float, Device::Cpu));
        for (side, bin) in [1i64, 2, 3, 4].iter().enumerate() {
            let _ = box_dist.get(0).get(side as i64 * REG_MAX + bin).fill_(50.0);
        }
        let out = SegOutput {
            box_dist,
            cls_logits: Tensor::zeros([1, 2, a], (Kind::Float, Device::Cpu)),
            mask_coeffs: Tensor::ones([1, 32, a], (Kind::Float, Device::Cpu)),
            proto: Tensor::zeros([1, 32, 2, 4], (Kind::Float, Device::Cpu)),
            feature_sizes: sizes,
            strides: STRIDES,
        };
        let y = decode_predictions(&out);
        assert_eq!(y.size(), vec![1, 4 + 2 + 32, a]);
        let cell1: Vec<f32> = y.get(0).select(1, 1).try_into().unwrap();
        // anchor (1.5, 0.5): x1 = 0.5, y1 = -1.5, x2 = 4.5, y2 = 4.5 cells → ×8 px
        let expect = [2.5 * 8.0, 1.5 * 8.0, 4.0 * 8.0, 6.0 * 8.0];
        for (got, want) in cell1[..4].iter().zip(expect) {
            assert!((got - want).abs() < 1e-3, "{cell1:?}");
        }
        assert!((cell1[4] - 0.5).abs() < 1e-6 && (cell1[6] - 1.0).abs() < 1e-6);
        // P5 anchor (0.5, 0.5) at stride 32, distances 1,2,3,4 cells.
        let p5: Vec<f32> = y.get(0).select(1, 3).try_into().unwrap();
        let expect = [(0.5 + 1.0) * 32.0, (0.5 + 1.0) * 32.0, 4.0 * 32.0, 6.0 * 32.0];
        for (got, want) in p5[..4].iter().zip(expect) {
            assert!((got - want).abs() < 1e-2, "{p5:?}");
        }
    }
}
