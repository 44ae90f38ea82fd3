//! The slot between the neck and the Segment head: one optional module per neck level (P3, P4,
//! P5), such as the SRG module. Its own file so that the model and the modules it can hold
//! depend on it, not on each other.
use super::conv::InferLayout;
use tch::nn::ModuleT;

/// One neck output as seen by a per-level module: index 0..3 (P3, P4, P5), its channels and
/// its stride in input pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NeckLevel {
    pub index: usize,
    pub channels: i64,
    pub stride: i64,
}

/// A module applied to one neck output before the head; it must keep `(B, C, H, W)`.
pub(super) type NeckModule = Box<dyn NeckOp>;

/// What a neck module must be: a module, told when the model becomes an inference model (after
/// which its weights no longer change, so weight-only products may be cached).
pub trait NeckOp: ModuleT {
    /// Called by `YoloSeg::prepare_inference` after the weights were converted to `layout`.
    fn prepare_inference(&mut self, _layout: &InferLayout) {}
}
