//! Helpers shared by the integration tests: each test file includes them with `mod common;`.
//! Every file uses a different subset, so unused ones are not dead code.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use tch::{Kind, Tensor};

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
