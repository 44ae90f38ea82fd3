//! Behaviour of the anatomy module at its public boundary: priors files (exact round trip,
//! unknown keys, fitting limits), the shipped reward config, and features -> priors -> reward.

use std::path::Path;
use usview::anatomy::{
    self, a4c, Entity, FeatureConfig, FeatureExtractor, FitOptions, Gaussian, PairTable, Priors, PriorsError,
    Provenance, RatioTable, RewardConfig, ViewFeatures,
};
use usview::sim::SectorGeometry;

/// Deterministic pseudo-random f64s of every magnitude (SplitMix64 bits -> finite doubles).
fn awkward_values(n: usize) -> Vec<f64> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut out = vec![
        0.1,
        1.0 / 3.0,
        -2.0f64.sqrt(),
        1e-300,
        5e-324,
        1.7976931348623157e308,
        -0.0,
        123456789.0,
    ];
    while out.len() < n {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        let x = f64::from_bits(z);
        if x.is_finite() {
            out.push(x);
        }
    }
    out
}

fn priors_from(values: &[f64]) -> Priors {
    let mut it = values.iter().copied();
    let mut next = || {
        let mu = it.next().expect("enough values");
        let sigma = it.next().expect("enough values").abs().max(f64::MIN_POSITIVE);
        Gaussian { mu, sigma, n: 240 }
    };
    let dtheta = PairTable::from_array([next(), next(), next(), next()]);
    let dr = PairTable::from_array([next(), next(), next(), next()]);
    let alpha = RatioTable::from_array([next(), next(), next()]);
    let mut provenance = Provenance {
        sources: vec!["phantom seeds 1..12, reference A4C + 20 perturbations within 3 deg".into()],
        n_views: Some(240),
        volumes: (1..=12).map(|s| format!("phantom-{s}")).collect(),
        tool_version: Some("0.1.0".into()),
        sigma_min: Some(1e-3),
        ..Default::default()
    };
    provenance.stamp_created_now();
    provenance
        .extra
        .insert("notes".into(), toml::Value::String("free-form key".into()));
    Priors {
        provenance,
        dtheta,
        dr,
        alpha,
    }
}

#[test]
fn priors_toml_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let values = awkward_values(22 * 40);
    for (k, chunk) in values.chunks_exact(22).enumerate() {
        let p = priors_from(chunk);
        let path = dir.path().join(format!("priors-{k}.toml"));
        p.save(&path).unwrap();
        let back = Priors::load(&path).unwrap();
        assert_eq!(back, p, "priors {k}");
        // bit-exact, including -0.0 and subnormals
        for (a, b) in back.dtheta.as_array().iter().zip(p.dtheta.as_array()) {
            assert_eq!(a.mu.to_bits(), b.mu.to_bits());
            assert_eq!(a.sigma.to_bits(), b.sigma.to_bits());
        }
        assert_eq!(std::fs::read_to_string(&path).unwrap(), back.to_toml_string().unwrap());
    }
    // no temporary file left behind
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 40);
}

#[test]
fn priors_file_has_the_spec_layout() {
    let text = priors_from(&awkward_values(22)).to_toml_string().unwrap();
    for header in [
        "[provenance]",
        "[dtheta.LV-RV]",
        "[dtheta.RV-RA]",
        "[dr.LA-RA]",
        "[dr.LV-LA]",
        "[alpha.RV]",
        "[alpha.RA]",
    ] {
        assert!(text.contains(header), "missing {header} in\n{text}");
    }
    let hand = r#"
[provenance]
sources = ["hand-written"]
[dtheta.LV-RV]
mu = 0.31
sigma = 0.05
n = 240
[dtheta.LA-RA]
mu = 0.2
sigma = 0.05
n = 240
[dtheta.LV-LA]
mu = 0.01
sigma = 0.05
n = 240
[dtheta.RV-RA]
mu = -0.02
sigma = 0.05
n = 240
[dr.LV-RV]
mu = 0.0
sigma = 0.02
n = 240
[dr.LA-RA]
mu = 0.0
sigma = 0.02
n = 240
[dr.LV-LA]
mu = -0.3
sigma = 0.03
n = 240
[dr.RV-RA]
mu = -0.3
sigma = 0.03
n = 240
[alpha.RV]
mu = 0.7
sigma = 0.1
n = 240
[alpha.LA]
mu = 0.5
sigma = 0.1
n = 240
[alpha.RA]
mu = 0.5
sigma = 0.1
n = 240
"#;
    let p = Priors::from_toml_str(hand, Path::new("hand.toml")).unwrap();
    assert_eq!(p.dtheta.get((Entity::LV, Entity::RV)).unwrap().mu, 0.31);
    assert_eq!(p.alpha.get(Entity::LA).unwrap().sigma, 0.1);
    assert_eq!(p.provenance.sources, ["hand-written"]);
}

#[test]
fn priors_unknown_key_is_rejected_in_one_line() {
    let good = priors_from(&awkward_values(22)).to_toml_string().unwrap();
    for (what, bad) in [
        (
            "unknown field in a Gaussian",
            good.replacen("n = 240", "n = 240\nmean = 1.0", 1),
        ),
        ("unknown pair", good.replacen("[dtheta.LV-RV]", "[dtheta.LV-AO]", 1)),
        (
            "unknown table",
            format!("{good}\n[beta.RV]\nmu = 1.0\nsigma = 1.0\nn = 2\n"),
        ),
        ("misspelt key", good.replacen("sigma =", "sgima =", 1)),
    ] {
        let err = Priors::from_toml_str(&bad, Path::new("priors.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(
            matches!(err, PriorsError::File(usview::util::TomlFileError::Parse { .. })),
            "{what}: {msg}"
        );
        assert!(
            msg.starts_with("priors.toml:") && !msg.contains('\n'),
            "{what}: {msg:?}"
        );
        assert!(
            msg.contains("unknown field") || msg.contains("missing field"),
            "{what}: {msg}"
        );
    }
    let zero_sigma = good.replacen(
        &format!("sigma = {}", priors_from(&awkward_values(22)).dtheta.lv_rv.sigma),
        "sigma = 0.0",
        1,
    );
    let err = Priors::from_toml_str(&zero_sigma, Path::new("p.toml")).unwrap_err();
    assert!(err.to_string().contains("dtheta.LV-RV: sigma = 0"), "{err}");
    let err = Priors::load(Path::new("/nonexistent/priors.toml")).unwrap_err();
    assert!(err.to_string().starts_with("reading /nonexistent/priors.toml"));
}

/// A class map with the four chambers as rectangles, shifted by `(di, dj)` pixels.
fn four_chamber_map(g: &SectorGeometry, di: usize, dj: usize) -> Vec<u8> {
    let w = g.width;
    let mut map = vec![0u8; g.height * w];
    let mut fill = |i0: usize, i1: usize, j0: usize, j1: usize, code: u8| {
        for i in i0 + di..i1 + di {
            for j in j0 + dj..j1 + dj {
                map[i * w + j] = code;
            }
        }
    };
    fill(20, 60, 66, 90, Entity::LV.code());
    fill(25, 60, 40, 62, Entity::RV.code());
    fill(68, 95, 66, 88, Entity::LA.code());
    fill(68, 92, 42, 62, Entity::RA.code());
    fill(62, 66, 66, 88, Entity::MV.code());
    map
}

#[test]
fn fitting_refuses_fewer_than_two_samples() {
    let g = SectorGeometry::with_size(128, 128);
    let ex = FeatureExtractor::new(&g, &FeatureConfig::default()).unwrap();
    let one = ex.from_class_map(&four_chamber_map(&g, 0, 0)).unwrap();
    let err = Priors::fit(&[one], &FitOptions::default()).unwrap_err();
    assert!(
        matches!(&err, PriorsError::TooFewSamples { feature, n: 1, .. } if feature == "dtheta.LV-RV"),
        "{err}"
    );
    assert!(Priors::fit(&[], &FitOptions::default()).is_err());
    // two views, but RA hidden in one: the RA features have a single sample
    let mut no_ra = four_chamber_map(&g, 1, 0);
    no_ra
        .iter_mut()
        .filter(|c| **c == Entity::RA.code())
        .for_each(|c| *c = 0);
    let views = [one, ex.from_class_map(&no_ra).unwrap()];
    let err = Priors::fit(&views, &FitOptions::default()).unwrap_err();
    assert!(
        err.to_string().contains("dtheta.LA-RA: 1 sample(s) in 2 view(s)"),
        "{err}"
    );
}

#[test]
fn features_to_priors_to_reward() {
    let g = SectorGeometry::with_size(128, 128);
    let ex = FeatureExtractor::new(&g, &FeatureConfig::default()).unwrap();
    let views: Vec<ViewFeatures> = (0..3)
        .flat_map(|di| (0..3).map(move |dj| (di, dj)))
        .map(|(di, dj)| ex.from_class_map(&four_chamber_map(&g, di, dj)).unwrap())
        .collect();
    let (priors, report) = Priors::fit(&views, &FitOptions::default()).unwrap();
    assert_eq!(report.n_views, 9);
    assert!(report.features.iter().all(|f| f.n == 9));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("priors-a4c.toml");
    priors.save(&path).unwrap();
    let priors = Priors::load(&path).unwrap();
    let config = RewardConfig::default();
    let t = anatomy::reward(&views[4], &priors, &config);
    assert!(t.r_in > 0.9 && t.s_position > 0.5, "{t:?}");
    assert!((0.0..=1.0).contains(&t.s_position));
    let s = anatomy::state(&views[4], &priors, &config);
    assert_eq!(s[0], 1.0);
    assert_eq!(s[6], t.s_position as f32);
    // identical views: every sigma floored, the view at the means scores the closed-form maximum
    // less the centring penalty
    let same = [views[0], views[0]];
    let (p, report) = Priors::fit(&same, &FitOptions::default()).unwrap();
    assert_eq!(report.floored.len(), 11);
    let t = anatomy::reward(&views[0], &p, &config);
    assert_eq!((t.r_in, t.s_position, t.r_ex), (1.0, 1.0, 0.0));
    let phi = views[0].phi_all_rad.abs();
    assert!((t.total - (config.w1 + config.w4 - config.w3 * phi)).abs() < 1e-12);
    assert_eq!(views[0].pairs.len(), a4c::P_TAR.len());
}

#[test]
fn shipped_reward_config_is_the_paper_default() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/reward.toml");
    assert_eq!(RewardConfig::load(&path).unwrap(), RewardConfig::default());
    let err = RewardConfig::from_toml_str("[reward]\nw5 = 1.0\n", Path::new("r.toml")).unwrap_err();
    assert!(
        err.to_string().starts_with("r.toml:2:1:") && err.to_string().contains("unknown field"),
        "{err}"
    );
    let err = RewardConfig::from_toml_str("[reward]\nw3 = -1.0\n", Path::new("r.toml")).unwrap_err();
    assert!(err.to_string().contains("w3"), "{err}");
    let partial = RewardConfig::from_toml_str("[reward]\nw3 = 2.0\n", Path::new("r.toml")).unwrap();
    assert_eq!(
        partial,
        RewardConfig {
            w3: 2.0,
            ..Default::default()
        }
    );
}

/// Timing of the hot path (run with `--ignored --nocapture`; recorded in the report, not asserted).
#[test]
#[ignore]
fn bench_features_128() {
    let g = SectorGeometry::with_size(128, 128);
    let ex = FeatureExtractor::new(&g, &FeatureConfig::default()).unwrap();
    let priors = Priors::fit(
        &[
            ex.from_class_map(&four_chamber_map(&g, 0, 0)).unwrap(),
            ex.from_class_map(&four_chamber_map(&g, 1, 1)).unwrap(),
        ],
        &FitOptions::default(),
    )
    .unwrap()
    .0;
    let config = RewardConfig::default();
    let map = four_chamber_map(&g, 2, 1);
    let n = 20_000;
    let t0 = std::time::Instant::now();
    let mut acc = 0.0;
    for _ in 0..n {
        let f = ex.from_class_map(std::hint::black_box(&map)).unwrap();
        acc += anatomy::reward(&f, &priors, &config).total;
    }
    let per = t0.elapsed().as_secs_f64() / n as f64;
    println!(
        "features + reward, 128x128 class map: {:.2} us per call ({acc:.3})",
        per * 1e6
    );
    // worst case for run-length accumulation: a new code at every pixel
    let noisy: Vec<u8> = (0..128 * 128u32)
        .map(|p| (p.wrapping_mul(2_654_435_761) >> 29) as u8)
        .collect();
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        acc += ex.from_class_map(std::hint::black_box(&noisy)).unwrap().phi_all_rad;
    }
    println!(
        "features, 128x128 pixel-wise random codes: {:.2} us per call",
        t0.elapsed().as_secs_f64() / n as f64 * 1e6
    );
    // instance masks: 4 byte masks
    let mut ex = ex;
    let masks: Vec<(usize, Vec<u8>)> = a4c::C_IN
        .iter()
        .map(|e| (e.class_id(), map.iter().map(|&c| (c == e.code()) as u8).collect()))
        .collect();
    let inst: Vec<(usize, anatomy::MaskRef<'_>)> =
        masks.iter().map(|(c, m)| (*c, anatomy::MaskRef::Bytes(m))).collect();
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        acc += ex.from_instances(std::hint::black_box(&inst)).unwrap().phi_all_rad;
    }
    println!(
        "features, 4 instance masks 128x128: {:.2} us per call ({acc:.3})",
        t0.elapsed().as_secs_f64() / n as f64 * 1e6
    );
}
