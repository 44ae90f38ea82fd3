//! `usview fit-priors` end to end: a small simulated standard-view dataset, fitted by the binary,
//! checked against an independent numpy implementation of the features and the fit
//! (tests/data/fit_priors_reference.py over the `/us/labels` images), plus the bad-input errors.
use std::path::Path;
use std::process::Command;
use usview::anatomy::{Entity, Priors};

mod common;
use common::usview;

fn simulate(out: &Path, views: &str, count: &str) {
    let st = usview()
        .args([
            "simulate",
            "--phantom-seeds",
            "1,2",
            "--views",
            views,
            "--count",
            count,
            "--size",
            "128",
        ])
        .args(["--spacing-mm", "2", "--seed", "5", "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "simulate failed: {}",
        String::from_utf8_lossy(&st.stderr)
    );
}

#[test]
fn fit_matches_independent_numpy_fit() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("a4c.mcap");
    simulate(&data, "a4c", "12");
    let out = dir.path().join("priors.toml");
    let st = usview()
        .args(["fit-priors", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "fit-priors failed: {}",
        String::from_utf8_lossy(&st.stderr)
    );
    let priors = Priors::load(&out).unwrap();
    assert_eq!(priors.provenance.n_views, Some(12));

    let Ok(py) = std::env::var("USVIEW_PYTHON") else {
        eprintln!("note: USVIEW_PYTHON unset (source scripts/env.sh); skipping the numpy cross-check");
        return;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fit_priors_reference.py");
    let o = Command::new(py).arg(script).arg(&data).output().unwrap();
    assert!(
        o.status.success(),
        "reference script failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["n_views"], 12);
    let close = |what: &str, got: (f64, f64, u64), want: &serde_json::Value| {
        let (mu, sigma, n) = (
            want[0].as_f64().unwrap(),
            want[1].as_f64().unwrap().max(1e-3),
            want[2].as_u64().unwrap(),
        );
        assert_eq!(got.2, n, "{what}: n");
        assert!((got.0 - mu).abs() < 1e-9, "{what}: mu {} vs numpy {mu}", got.0);
        assert!((got.1 - sigma).abs() < 1e-9, "{what}: sigma {} vs numpy {sigma}", got.1);
    };
    for (key, g) in [
        ("LV-RV", &priors.dtheta.lv_rv),
        ("LA-RA", &priors.dtheta.la_ra),
        ("LV-LA", &priors.dtheta.lv_la),
        ("RV-RA", &priors.dtheta.rv_ra),
    ] {
        close(&format!("dtheta.{key}"), (g.mu, g.sigma, g.n), &r["dtheta"][key]);
    }
    for (key, g) in [
        ("LV-RV", &priors.dr.lv_rv),
        ("LA-RA", &priors.dr.la_ra),
        ("LV-LA", &priors.dr.lv_la),
        ("RV-RA", &priors.dr.rv_ra),
    ] {
        close(&format!("dr.{key}"), (g.mu, g.sigma, g.n), &r["dr"][key]);
    }
    for e in [Entity::RV, Entity::LA, Entity::RA] {
        let g = priors.alpha.get(e).unwrap();
        close(&format!("alpha.{e}"), (g.mu, g.sigma, g.n), &r["alpha"][e.name()]);
    }
}

#[test]
fn bad_inputs_give_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"not an mcap file at all").unwrap();
    let out = dir.path().join("p.toml");
    let o = usview()
        .args(["fit-priors", "--data"])
        .arg(&garbage)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(!out.exists(), "nothing written on error");

    // A dataset with no standard view: a clear refusal.
    let data = dir.path().join("random.mcap");
    simulate(&data, "near-a4c", "3");
    let o = usview()
        .args(["fit-priors", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no standard views"));
    // With --all-views but only 3 views fitting still works or names the feature that lacks samples.
    let o = usview()
        .args(["fit-priors", "--all-views", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    if !o.status.success() {
        assert!(String::from_utf8_lossy(&o.stderr).contains("need at least 2"));
    }
    let o = usview()
        .args(["fit-priors", "--sigma-min", "0", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
}
