//! Golden tests of the factorised SRG module against a direct, unfactorised float64 PyTorch
//! implementation of the paper's equations (`tests/data/make_srg_golden.py`): same weights, same
//! inputs, outputs within 1e-5 relative error (max |ours - ref| / max |ref|), for the four ablation
//! variants (global on/off x local full/identity) and an MLP offset bias on a map smaller than the
//! node lattice.
//!
//! Regenerate the fixtures: `. scripts/env.sh && $USVIEW_PYTHON tests/data/make_srg_golden.py`.

use serde::Deserialize;
use std::path::{Path, PathBuf};
use tch::nn::{self, ModuleT};
use tch::{Device, Kind, Tensor};
use usview::seg::{LocalRelation, Srg, SrgConfig};

mod common;
use common::assert_close;

fn npy(name: &str) -> Tensor {
    common::npy("srg", name)
}

/// One entry of `cases.json`.
#[derive(Debug, Deserialize)]
struct Case {
    name: String,
    channels: i64,
    stride: i64,
    srg: SrgConfig,
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/srg").join(name)
}

fn cases() -> Vec<Case> {
    let path = data("cases.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {}: {e:#}", path.display()))
}

fn case(name: &str) -> Case {
    cases()
        .into_iter()
        .find(|c| c.name == name)
        .unwrap_or_else(|| panic!("no case {name} in cases.json"))
}

/// The module of `case` with the fixture weights; its variables and the file's `name.*` tensors
/// must be the same set of names.
fn load(case: &Case) -> (nn::VarStore, Srg) {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let module = Srg::new(&(vs.root() / case.name.as_str()), &case.srg, case.channels, case.stride);
    let path = data("weights.safetensors");
    vs.load(&path).expect("loading golden weights");
    let mut in_file: Vec<String> = Tensor::read_safetensors(&path)
        .expect("reading golden weights")
        .into_iter()
        .map(|(name, _)| name)
        .filter(|name| name.starts_with(&format!("{}.", case.name)))
        .collect();
    let mut ours: Vec<String> = vs.variables().into_keys().collect();
    in_file.sort();
    ours.sort();
    assert_eq!(
        ours, in_file,
        "{}: variable names differ from the PyTorch state dict",
        case.name
    );
    (vs, module)
}

fn check(name: &str) {
    let case = case(name);
    let (_vs, module) = load(&case);
    let x = npy(&format!("{name}_x"));
    let (_, _, h, w) = x.size4().expect("fixture input is (B, C, H, W)");
    assert_close(
        &format!("{name} node polar"),
        &module.node_polar_t((h, w)),
        &npy(&format!("{name}_polar")),
    );
    let y = tch::no_grad(|| module.forward_t(&x, false));
    assert_close(&format!("{name} output"), &y, &npy(&format!("{name}_y")));
    let attn = tch::no_grad(|| module.attention(&x));
    match case.srg.local {
        LocalRelation::Full => {
            let attn = attn.expect("local = full has an attention matrix");
            assert_close(&format!("{name} attention"), &attn, &npy(&format!("{name}_attn")));
        }
        LocalRelation::Identity => assert!(attn.is_none()),
    }
}

#[test]
fn global_on_local_full_matches_the_direct_equations() {
    check("g1_full");
}

#[test]
fn global_off_local_full_matches_the_direct_equations() {
    check("g0_full");
}

#[test]
fn global_on_local_identity_matches_the_direct_equations() {
    check("g1_id");
}

#[test]
fn global_off_local_identity_matches_the_direct_equations() {
    check("g0_id");
}

#[test]
fn mlp_bias_on_a_native_size_lattice_matches_the_direct_equations() {
    check("g1_full_mlp_native");
}

#[test]
fn every_fixture_case_is_tested() {
    let names: Vec<String> = cases().into_iter().map(|c| c.name).collect();
    assert_eq!(names, ["g1_full", "g0_full", "g1_id", "g0_id", "g1_full_mlp_native"]);
}

#[test]
fn train_mode_equals_eval_mode_and_gradients_reach_every_weight() {
    let case = case("g1_full");
    let (vs, module) = load(&case);
    let x = npy("g1_full_x");
    let y = module.forward_t(&x, true);
    assert_close("g1_full train-mode output", &y, &npy("g1_full_y"));
    y.square().sum(Kind::Float).backward();
    for (name, t) in vs.variables() {
        let g = t.grad();
        assert!(
            g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
            "{name}: no gradient"
        );
    }
}
