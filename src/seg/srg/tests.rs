//! Behaviour of the SRG module: the factorised scorer equals the paper's direct form, shapes at
//! any batch and size in fp32 and bf16, the ablation switches, the initial state, the parameter
//! formula, and an SRG-YOLO11n-seg end to end.
use super::*;
use crate::seg::{count_parameters, SegModelConfig, YoloSeg};
use crate::sim::SectorGeometry;
use tch::nn::VarStore;

fn store() -> VarStore {
    VarStore::new(Device::Cpu)
}

fn build(cfg: &SrgConfig, c: i64, stride: i64) -> (VarStore, Srg) {
    let vs = store();
    let m = Srg::new(&vs.root(), cfg, c, stride);
    (vs, m)
}

/// The paper's scorer written out: the `(B, N, N, 2C + 2)` descriptor, then `W_a`.
fn direct_scores(xt: &Tensor, w_a: &Tensor, w_b: &Tensor, offsets: &Tensor) -> Tensor {
    let (b, n, c) = xt.size3().unwrap();
    let xp = xt.unsqueeze(2).expand([b, n, n, c], false);
    let xq = xt.unsqueeze(1).expand([b, n, n, c], false);
    let xi = Tensor::cat(&[xp, xq, offsets.unsqueeze(0).expand([b, n, n, 2], false)], 3); // [B, N, N, 2C+2]
    let h = xi.matmul(&w_a.tr());
    let leaky = h.maximum(&(&h * LEAKY_SLOPE));
    leaky.matmul(&w_b.tr()).squeeze_dim(-1)
}

fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-30)
}

#[test]
fn factorised_scores_equal_the_direct_descriptor_for_any_chunking() {
    tch::manual_seed(1);
    let opts = (Kind::Double, Device::Cpu);
    let (b, n, c, d) = (3, 20, 6, 3);
    let xt = Tensor::randn([b, n, c], opts);
    let w_a = Tensor::randn([d, 2 * c + 2], opts);
    let w_b = Tensor::randn([1, d], opts);
    let offsets = Tensor::randn([n, n, 2], opts);
    let slope = Tensor::from_slice(&[LEAKY_SLOPE]).to_kind(Kind::Double);
    let want = direct_scores(&xt, &w_a, &w_b, &offsets);
    for chunk in [1, b * 7 * n * d, PAIR_CHUNK_ELEMS] {
        let got = relation_scores(&xt, &w_a, &w_b, &offsets, &slope, chunk);
        assert_eq!(got.size(), vec![b, n, n]);
        assert!(rel_err(&got, &want) < 1e-12, "chunk {chunk}: {}", rel_err(&got, &want));
    }
}

#[test]
fn shapes_for_any_batch_and_size_in_fp32_and_bf16() {
    for (global, local) in [
        (GlobalEncoding::On, LocalRelation::Full),
        (GlobalEncoding::Off, LocalRelation::Full),
        (GlobalEncoding::On, LocalRelation::Identity),
        (GlobalEncoding::Off, LocalRelation::Identity),
    ] {
        let cfg = SrgConfig::with_switches(global, local);
        let (mut vs, m) = build(&cfg, 16, 8);
        for (b, h, w) in [(1, 32, 32), (3, 24, 32), (2, 5, 7), (1, 1, 1), (0, 8, 8)] {
            let x = Tensor::randn([b, 16, h, w], (Kind::Float, Device::Cpu));
            let y = tch::no_grad(|| m.forward_t(&x, false));
            assert_eq!(y.size(), vec![b, 16, h, w], "{global:?} {local:?}");
            assert!(y.isfinite().all().int64_value(&[]) == 1);
        }
        vs.bfloat16();
        let x = Tensor::randn([2, 16, 24, 32], (Kind::BFloat16, Device::Cpu));
        let y = tch::no_grad(|| m.forward_t(&x, false));
        assert_eq!((y.size(), y.kind()), (vec![2, 16, 24, 32], Kind::BFloat16));
        assert!(y.isfinite().all().int64_value(&[]) == 1);
    }
}

#[test]
fn bf16_follows_fp32() {
    tch::manual_seed(3);
    let (mut vs, m) = build(&SrgConfig::default(), 32, 8);
    let x = Tensor::randn([2, 32, 24, 20], (Kind::Float, Device::Cpu));
    let y32 = tch::no_grad(|| m.forward_t(&x, false));
    vs.bfloat16();
    let y16 = tch::no_grad(|| m.forward_t(&x.to_kind(Kind::BFloat16), false)).to_kind(Kind::Float);
    let err = rel_err(&y16, &y32);
    eprintln!("bf16 vs fp32: relative error {err:.2e}");
    assert!(err < 2e-2, "bf16 vs fp32 relative error {err}");
}

#[test]
fn attention_is_row_stochastic_and_absent_for_identity() {
    let (_vs, m) = build(&SrgConfig::default(), 8, 16);
    let x = Tensor::randn([2, 8, 20, 12], (Kind::Float, Device::Cpu));
    let a = tch::no_grad(|| m.attention(&x)).expect("full local relation has an attention matrix");
    assert_eq!(a.size(), vec![2, 16 * 12, 16 * 12]);
    let row_sums = a.sum_dim_intlist(-1, false, None::<Kind>);
    assert!((row_sums - 1.0).abs().max().double_value(&[]) < 1e-5);
    let (_vs, id) = build(
        &SrgConfig::with_switches(GlobalEncoding::On, LocalRelation::Identity),
        8,
        16,
    );
    assert!(id.attention(&x).is_none());
}

#[test]
fn switches_change_exactly_the_documented_variables() {
    let names = |cfg: &SrgConfig| {
        let (vs, _) = build(cfg, 8, 8);
        let mut v: Vec<(String, Vec<i64>)> = vs.variables().into_iter().map(|(k, t)| (k, t.size())).collect();
        v.sort();
        v
    };
    let full = names(&SrgConfig::default());
    let want: Vec<(String, Vec<i64>)> = [
        ("bias.table", vec![31, 31]),
        ("fuse.bias", vec![8]),
        ("fuse.weight", vec![8, 16, 1, 1]),
        ("res.bias", vec![8]),
        ("res.weight", vec![8, 8, 1, 1]),
        ("w_a.weight", vec![4, 18]),
        ("w_b.weight", vec![1, 4]),
        ("w_g.weight", vec![8, 10]),
        ("w_o.weight", vec![8, 8]),
        ("w_v.weight", vec![32, 8]),
    ]
    .into_iter()
    .map(|(k, s)| (k.to_string(), s))
    .collect();
    assert_eq!(full, want);
    let off_id = names(&SrgConfig::with_switches(GlobalEncoding::Off, LocalRelation::Identity));
    let keys: Vec<&str> = off_id.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "fuse.bias",
            "fuse.weight",
            "res.bias",
            "res.weight",
            "w_g.weight",
            "w_o.weight",
            "w_v.weight"
        ]
    );
    assert_eq!(off_id[4].1, vec![8, 8]);
    let mlp = names(&SrgConfig {
        bias: OffsetBias::Mlp { hidden: 5 },
        ..SrgConfig::default()
    });
    assert!(mlp.contains(&("bias.fc1.weight".to_string(), vec![5, 2])));
    assert!(mlp.contains(&("bias.fc2.weight".to_string(), vec![1, 5])));
}

#[test]
fn parameter_formula_matches_the_store() {
    for cfg in [
        SrgConfig::default(),
        SrgConfig::with_switches(GlobalEncoding::Off, LocalRelation::Full),
        SrgConfig::with_switches(GlobalEncoding::On, LocalRelation::Identity),
        SrgConfig {
            bias: OffsetBias::Mlp { hidden: 7 },
            heads: 2,
            ..SrgConfig::default()
        },
        SrgConfig {
            bias: OffsetBias::None,
            ..SrgConfig::default()
        },
    ] {
        for c in [8, 64, 13] {
            let (vs, _) = build(&cfg, c, 8);
            assert_eq!(count_parameters(&vs), srg_params(&cfg, c), "{cfg:?} C = {c}");
            assert_eq!(srg_cost(&cfg, c, (16, 16)).params, srg_params(&cfg, c));
        }
    }
}

#[test]
fn untrained_module_is_close_to_identity() {
    let (vs, m) = build(&SrgConfig::default(), 64, 8);
    let vars = vs.variables();
    let eye = Tensor::eye(64, (Kind::Float, Device::Cpu)).view([64, 64, 1, 1]);
    assert!(vars["res.weight"].equal(&eye));
    assert_eq!(vars["bias.table"].abs().sum(Kind::Float).double_value(&[]), 0.0);
    let bound = FUSE_INIT_GAIN / 128f64.sqrt();
    assert!(vars["fuse.weight"].abs().max().double_value(&[]) <= bound);
    let x = Tensor::randn([2, 64, 32, 32], (Kind::Float, Device::Cpu));
    let y = tch::no_grad(|| m.forward_t(&x, false));
    let err = rel_err(&y, &x);
    eprintln!("untrained SRG: relative change {err:.3}");
    assert!(err < 0.05, "untrained SRG moves the features by {err}");
}

#[test]
fn geometry_is_cached_per_size_and_follows_the_sector() {
    let (_vs, m) = build(&SrgConfig::default(), 8, 8);
    let p = m.node_polar_t((32, 32));
    assert_eq!(p.size(), vec![256, 2]);
    let want = node_polar(&SectorGeometry::default(), (32, 32), (16, 16), 8);
    assert!((p.double_value(&[17, 0]) - want[17].0).abs() < 1e-6);
    assert!((p.double_value(&[17, 1]) - want[17].1).abs() < 1e-6);
    assert_eq!(m.node_polar_t((24, 32)).size(), vec![256, 2]);
    assert_eq!(m.node_polar_t((4, 4)).size(), vec![16, 2]);
}

// ------------------------------------------------------------------------- SRG-YOLO11n-seg

#[test]
fn srg_yolo11n_seg_builds_runs_and_backpropagates_into_srg() {
    let plain = store();
    let _ = YoloSeg::new(&plain.root(), &SegModelConfig::n(7));
    let srg_cfg = SrgConfig::default();
    let cfg = SegModelConfig::n(7).with_srg(Some(srg_cfg.clone()));
    let vs = store();
    let model = YoloSeg::new(&vs.root(), &cfg);

    let levels = model.neck_levels();
    let delta: i64 = levels.iter().map(|l| srg_params(&srg_cfg, l.channels)).sum();
    assert_eq!(count_parameters(&vs) - count_parameters(&plain), delta);
    // plain names unchanged, SRG under srg.{0,1,2}
    let plain_names: Vec<String> = plain.variables().into_keys().collect();
    let vars = vs.variables();
    assert!(plain_names.iter().all(|k| vars.contains_key(k)));
    assert_eq!(vars["srg.2.w_g.weight"].size(), vec![256, 258]);

    for (b, h, w) in [(2, 256, 256), (1, 192, 256)] {
        let x = Tensor::rand([b, 3, h, w], (Kind::Float, Device::Cpu));
        let out = model.forward_t(&x, true);
        let a = (h / 8) * (w / 8) + (h / 16) * (w / 16) + (h / 32) * (w / 32);
        assert_eq!(out.cls_logits.size(), vec![b, 7, a]);
        assert_eq!(out.proto.size(), vec![b, 32, h / 4, w / 4]);
        if h == 256 {
            let loss = out.box_dist.square().mean(Kind::Float)
                + out.cls_logits.square().mean(Kind::Float)
                + out.mask_coeffs.square().mean(Kind::Float);
            loss.backward();
            for (name, t) in vars.iter().filter(|(k, _)| k.starts_with("srg.")) {
                let g = t.grad();
                assert!(g.defined(), "{name} has no gradient");
                assert!(
                    g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                    "{name} has a zero gradient"
                );
            }
        }
    }
}

/// Prints the cost table of `docs/srg.md` and indicative CPU timings:
/// `cargo test --release --lib seg::srg::tests::print_cost_table -- --ignored --nocapture`.
#[test]
#[ignore]
fn print_cost_table() {
    use crate::seg::Scale;
    let cfg = SrgConfig::default();
    let mib = |b: i64| format!("{:.2}", b as f64 / (1024.0 * 1024.0));
    let gf = |f: i64| format!("{:.4}", f as f64 / 1e9);
    println!("| scale | level | C | H x W | N | d | params | GFLOPs (matmul) | saved fp32 MiB B=1 / B=16 | created fp32 MiB B=1 | N^2 d fp32 MiB |");
    println!("|---|---|---|---|---|---|---:|---:|---:|---:|---:|");
    for scale in [Scale::N, Scale::S] {
        let vs = store();
        let model = YoloSeg::new(&vs.root(), &SegModelConfig::with_scale(scale, 7));
        let mut total = [0i64; 6];
        for (level, name) in model.neck_levels().iter().zip(["P3", "P4", "P5"]) {
            let side = 256 / level.stride;
            let k = srg_cost(&cfg, level.channels, (side, side));
            let row = [
                k.params,
                k.flops(1),
                k.matmul_flops(1),
                k.saved_bytes(1, 4),
                k.saved_bytes(16, 4),
                k.created_bytes(1, 4),
            ];
            total.iter_mut().zip(row).for_each(|(t, r)| *t += r);
            println!(
                "| {scale:?} | {name} | {} | {side} x {side} | {} | {} | {} | {} ({}) | {} / {} | {} | {} |",
                level.channels,
                k.nodes,
                k.width,
                row[0],
                gf(row[1]),
                gf(row[2]),
                mib(row[3]),
                mib(row[4]),
                mib(row[5]),
                mib(k.pair_elems * 4),
            );
        }
        println!(
            "| {scale:?} | all | | | | | {} | {} ({}) | {} / {} | {} | |",
            total[0],
            gf(total[1]),
            gf(total[2]),
            mib(total[3]),
            mib(total[4]),
            mib(total[5])
        );
        println!("plain YOLO11{scale:?}-seg (nc 7) parameters: {}", count_parameters(&vs));
    }
}

/// Indicative CPU timings of the SRG modules (no_grad, batch 1, 256 x 256, median of 15; noisy on
/// a shared machine): `cargo test --release --lib seg::srg::tests::time_srg -- --ignored --nocapture`.
#[test]
#[ignore]
fn time_srg() {
    use crate::seg::Scale;
    let cfg = SrgConfig::default();
    let time = |f: &dyn Fn()| {
        f();
        let mut t: Vec<f64> = (0..15)
            .map(|_| {
                let s = std::time::Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        t.sort_by(f64::total_cmp);
        t[t.len() / 2]
    };
    println!("threads {}", tch::get_num_threads());
    for scale in [Scale::N, Scale::S] {
        let plain_cfg = SegModelConfig::with_scale(scale, 7);
        let srg_cfg = plain_cfg.clone().with_srg(Some(cfg.clone()));
        for kind in [Kind::Float, Kind::BFloat16] {
            let (mut vp, mut vsrg) = (store(), store());
            let plain = YoloSeg::new(&vp.root(), &plain_cfg);
            let srg = YoloSeg::new(&vsrg.root(), &srg_cfg);
            if kind == Kind::BFloat16 {
                vp.bfloat16();
                vsrg.bfloat16();
            }
            let x = Tensor::rand([1, 3, 256, 256], (kind, Device::Cpu));
            let feats = tch::no_grad(|| srg.neck_t(&x, false));
            let t_plain = time(&|| drop(tch::no_grad(|| plain.forward_t(&x, false))));
            let t_srg = time(&|| drop(tch::no_grad(|| srg.forward_t(&x, false))));
            let t_mods = time(&|| {
                drop(tch::no_grad(|| {
                    srg.refine_t(
                        [
                            feats[0].shallow_clone(),
                            feats[1].shallow_clone(),
                            feats[2].shallow_clone(),
                        ],
                        false,
                    )
                }))
            });
            println!("{scale:?} {kind:?}: plain {t_plain:.1} ms, SRG model {t_srg:.1} ms, the three SRG modules {t_mods:.1} ms");
        }
    }
}

#[test]
fn frozen_scores_equal_the_direct_descriptor_for_any_chunking() {
    tch::manual_seed(2);
    let opts = (Kind::Double, Device::Cpu);
    let (b, n, c, d) = (2, 18, 5, 4);
    let xt = Tensor::randn([b, n, c], opts);
    let w_a = Tensor::randn([d, 2 * c + 2], opts);
    let w_b = Tensor::randn([1, d], opts);
    let offsets = Tensor::randn([n, n, 2], opts);
    let bias = Tensor::randn([n, n], opts);
    let want = direct_scores(&xt, &w_a, &w_b, &offsets) + &bias;
    let pos = offsets.matmul(&w_a.narrow(1, 2 * c, 2).tr());
    let constant = pos.matmul(&w_b.tr()).squeeze_dim(-1) * LEAKY_SLOPE + &bias;
    let frozen = FrozenPairs {
        pos,
        constant,
        w_a: w_a.shallow_clone(),
        w_b: w_b.shallow_clone(),
    };
    for chunk in [1, b * 5 * n * d, INFER_CHUNK_ELEMS] {
        let got = frozen_scores(&xt, &frozen, chunk);
        assert_eq!(got.size(), vec![b, n, n]);
        assert!(rel_err(&got, &want) < 1e-12, "chunk {chunk}: {}", rel_err(&got, &want));
    }
}

#[test]
fn a_frozen_module_gives_the_same_output_with_a_learned_table() {
    tch::manual_seed(3);
    let cfg = SrgConfig::default();
    let (vs, mut m) = build(&cfg, 16, 8);
    tch::no_grad(|| {
        for (_, mut v) in vs.variables() {
            let r = Tensor::randn_like(&v) * 0.3;
            v.copy_(&r);
        }
    });
    let x = Tensor::randn([2, 16, 24, 32], (Kind::Float, Device::Cpu));
    let want = tch::no_grad(|| m.forward_t(&x, false));
    m.prepare_inference(&crate::seg::InferLayout::FP32);
    for _ in 0..2 {
        // second pass: from the cache
        let got = tch::no_grad(|| m.forward_t(&x, false));
        assert!(
            rel_err(&got, &want) < 1e-5,
            "frozen vs trained: {}",
            rel_err(&got, &want)
        );
    }
}

/// The layout that sends a frozen module's graph branch to the host (`host.rs`).
fn host_layout() -> crate::seg::InferLayout {
    crate::seg::InferLayout {
        channels_last: true,
        nhwc: true,
        ..crate::seg::InferLayout::FP32
    }
}

#[test]
fn the_host_branch_equals_the_tensor_form_for_every_switch() {
    tch::manual_seed(5);
    let configs = [
        SrgConfig::default(),
        SrgConfig::with_switches(GlobalEncoding::Off, LocalRelation::Full),
        SrgConfig::with_switches(GlobalEncoding::On, LocalRelation::Identity),
        SrgConfig {
            bias: OffsetBias::Mlp { hidden: 8 },
            ..SrgConfig::default()
        },
        SrgConfig {
            bias: OffsetBias::None,
            ..SrgConfig::default()
        },
    ];
    for cfg in configs {
        let (vs, mut m) = build(&cfg, 16, 8);
        tch::no_grad(|| {
            for (_, mut v) in vs.variables() {
                let r = Tensor::randn_like(&v) * 0.3;
                v.copy_(&r);
            }
        });
        // pooled (24 x 32 -> 16 x 16 nodes) and not pooled, batch 1 and 2
        let inputs: Vec<Tensor> = [(2, 24, 32), (1, 8, 8), (2, 5, 7)]
            .iter()
            .map(|&(b, h, w)| Tensor::randn([b, 16, h, w], (Kind::Float, Device::Cpu)))
            .collect();
        let wants: Vec<Tensor> = inputs.iter().map(|x| tch::no_grad(|| m.forward_t(x, false))).collect();
        m.prepare_inference(&host_layout());
        for (x, want) in inputs.iter().zip(&wants) {
            for input in [x.shallow_clone(), crate::seg::to_channels_last(x)] {
                let got = tch::no_grad(|| m.forward_t(&input, false));
                let err = rel_err(&got, want);
                assert!(err < 1e-5, "{cfg:?} {:?}: host vs tensor form {err}", x.size());
            }
        }
        assert_eq!(m.host_stages.lock().unwrap().len(), 3, "{cfg:?}: the host branch ran");
    }
}

#[test]
fn separable_and_general_scores_give_the_same_host_branch() {
    tch::manual_seed(6);
    let (vs, m) = build(&SrgConfig::default(), 16, 8);
    tch::no_grad(|| {
        for (_, mut v) in vs.variables() {
            let r = Tensor::randn_like(&v) * 0.3;
            v.copy_(&r);
        }
    });
    let stage = m.host_stage((24, 32));
    assert_eq!(stage.separable(), Some(true), "the default sector's offsets separate");
    let geo = m.node_geometry((24, 32), Kind::Float, Device::Cpu);
    let c = 16;
    let scorer = m.scorer.as_ref().unwrap();
    let n = geo.polar.size()[0];
    let bias = scorer.bias.forward(&geo.offsets, geo.table_index.as_ref()).unwrap();
    let (w_g, polar, w_v, w_o) = (
        host_f32(&m.w_g.ws),
        host_f32(&geo.polar),
        host_f32(&m.w_v.ws),
        host_f32(&m.w_o.ws),
    );
    let (w_a, w_b, dtheta, dr, bias) = (
        host_f32(&scorer.w_a),
        host_f32(&scorer.w_b),
        host_f32(&geo.offsets.select(2, 0)),
        host_f32(&geo.offsets.select(2, 1)),
        host_f32(&bias),
    );
    let (fuse_w, fuse_b) = (host_f32(&m.fuse.conv.ws), host_f32(m.fuse.conv.bs.as_ref().unwrap()));
    let inputs = StageInputs {
        n: n as usize,
        c,
        heads: m.cfg.heads,
        w_g: &w_g,
        polar: &polar,
        scorer: Some(ScorerInputs {
            w_a: &w_a,
            w_b: &w_b,
            dtheta: &dtheta,
            dr: &dr,
            bias: &bias,
        }),
        w_v: &w_v,
        w_o: &w_o,
        fuse_w: &fuse_w,
        fuse_b: &fuse_b,
        residual: None,
    };
    let general = HostStage::new_general(&inputs);
    assert_eq!(general.separable(), Some(false));
    let g: Vec<f32> = host_f32(&Tensor::randn([2 * n * c as i64], (Kind::Float, Device::Cpu)));
    let run = |stage: &HostStage, threads| {
        let mut out = vec![0f32; g.len()];
        stage.forward(&g, 2, threads, &mut out);
        out
    };
    let (a, b) = (run(&HostStage::new(&inputs), 1), run(&general, 2));
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs()));
    let err = a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale;
    assert!(err < 1e-5, "separable vs general: {err}");
}

#[test]
fn the_shipped_lattices_take_the_separable_scores() {
    // SRG-YOLO11n-seg at 224 and 256 px: levels at strides 8, 16, 32
    for size in [224, 256] {
        for stride in [8, 16, 32] {
            let (_vs, m) = build(&SrgConfig::default(), 16, stride);
            let hw = size / stride;
            assert_eq!(
                m.host_stage((hw, hw)).separable(),
                Some(true),
                "{size} px, stride {stride}"
            );
        }
    }
}
