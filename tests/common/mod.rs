//! Helpers shared by the integration tests: each test file includes them with `mod common;`.
//! Every file uses a different subset, so unused ones are not dead code.
#![allow(dead_code)]

use rand::RngExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use tch::{Kind, Tensor};
use usview::seg::{AugmentConfig, InstanceImage, OptimizerChoice, SegDataset, SegModelConfig, SegTrainConfig};

/// The repository root.
pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The `usview` binary of this build.
pub fn usview() -> Command {
    Command::new(env!("CARGO_BIN_EXE_usview"))
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The shipped agent (`weights/dqn-a4c.safetensors`, its config beside it).
pub fn agent() -> PathBuf {
    root().join("weights/dqn-a4c.safetensors")
}

/// Relative tolerance of the golden tests against PyTorch (fp32 kernels, f64 comparison).
pub const TOL: f64 = 1e-5;

/// A golden tensor: `tests/data/{dir}/{name}.npy`.
pub fn npy(dir: &str, name: &str) -> Tensor {
    let path = root().join("tests/data").join(dir).join(format!("{name}.npy"));
    Tensor::read_npy(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// `max |got - want| / max |want|` in f64, after checking the shapes agree.
pub fn rel_err(got: &Tensor, want: &Tensor) -> f64 {
    assert_eq!(got.size(), want.size(), "shape mismatch");
    let (got, want) = (got.to_kind(Kind::Double), want.to_kind(Kind::Double));
    (&got - &want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]).max(1e-30)
}

/// Assert `got` matches `want` within [`TOL`] relative error, printing the error.
pub fn assert_close(what: &str, got: &Tensor, want: &Tensor) {
    let err = rel_err(got, want);
    eprintln!("{what}: relative error {err:.2e}");
    assert!(err < TOL, "{what}: relative error {err:e} >= {TOL:e}");
}

/// `n` grey 64x64 frames with 1-3 bright rectangles of classes 0-2 (codes 1-3) on speckle.
pub fn synthetic(n: usize, seed: u64) -> Vec<(Vec<u8>, Vec<u8>)> {
    let s = 64usize;
    (0..n)
        .map(|i| {
            let mut rng = usview::util::rng(seed, i as u64);
            let mut map = vec![0u8; s * s];
            let mut img: Vec<u8> = (0..s * s).map(|_| rng.random_range(10u8..50)).collect();
            for k in 0..rng.random_range(1..4usize) {
                let (w, h) = (rng.random_range(10..24usize), rng.random_range(10..24usize));
                let (x0, y0) = (rng.random_range(0..s - w), rng.random_range(0..s - h));
                let class = (i + k) % 3;
                for r in y0..y0 + h {
                    for c in x0..x0 + w {
                        map[r * s + c] = class as u8 + 1;
                        img[r * s + c] = 120 + 50 * class as u8 + rng.random_range(0u8..20);
                    }
                }
            }
            (img, map)
        })
        .collect()
}

pub fn tiny_dataset(n: usize, seed: u64) -> SegDataset {
    let items = synthetic(n, seed)
        .into_iter()
        .map(|(img, map)| InstanceImage::from_class_map(img, &map, 64, 64, 7, 4).unwrap())
        .collect();
    SegDataset {
        source: "synthetic".into(),
        artifact_tags: vec![vec![]; n],
        items,
    }
}

/// A fast training config: YOLO11n at 64 px, explicit AdamW, no warmup, no accumulation, light augmentation.
pub fn tiny_config(epochs: usize) -> SegTrainConfig {
    let mut cfg = SegTrainConfig::new(SegModelConfig::n(7).with_imgsz(64));
    cfg.seed = 3;
    cfg.train.epochs = epochs;
    cfg.train.batch = 4;
    cfg.train.nominal_batch = 4;
    cfg.train.optimizer = OptimizerChoice::Adamw;
    cfg.train.lr0 = 0.002;
    cfg.train.momentum = 0.9;
    cfg.train.warmup_epochs = 0.0;
    cfg.augment = AugmentConfig {
        translate: 0.05,
        scale: 0.1,
        close_mosaic: 0,
        mosaic: 0.5,
        ..AugmentConfig::default()
    };
    cfg.data.min_area_px = 4;
    cfg
}

/// A rendered reference A4C frame of test phantom 106 (256 x 256, speckle seed 7): the frame the
/// shipped segmenters' class maps are compared on.
pub fn reference_a4c_frame() -> Vec<u8> {
    use usview::sim::{RenderConfig, Renderer, SectorGeometry};
    use usview::volume::phantom::{generate, PhantomConfig};
    use usview::volume::reference::{reference_a4c, ReferenceConfig};
    let vol = generate(106, &PhantomConfig::default());
    let pose = reference_a4c(&vol, &ReferenceConfig::default()).unwrap().pose;
    let g = SectorGeometry::default();
    let mut r = Renderer::new(g, RenderConfig::default()).unwrap();
    let mut out = vec![0u8; g.height * g.width];
    r.render(&vol, &pose, 7, &mut out);
    out
}

/// The fraction of pixels where two class maps agree.
pub fn agreement(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len(), "class maps of one size");
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64
}
