//! What trained SRG modules do, per level, on the frames of a dataset (exact fp32, batch 1):
//! - attention entropy as a fraction of `ln N` (1 = uniform over the nodes) and its exponential
//!   (the effective number of nodes a node attends to), the mass of the top node;
//! - row diversity: mean total-variation distance of a node's attention row from the frame's mean
//!   row (0 = every node attends the same way, i.e. the graph is a weighted global pooling);
//! - the logit spread: standard deviation over `q` of `s_pq + b_pq` (from `ln A`), mean over rows;
//!   below ~0.5 a softmax over hundreds of nodes stays close to uniform;
//! - the graph branch `Up(Z)` against the residual path (`||Up(Z)|| / ||Conv1x1(X)||`) and how far
//!   the residual conv is from the identity (`||Conv1x1(X) - X|| / ||X||`).
//!
//! `cargo run --release --example srg_inspect -- data/generated/seg-test.mcap 40 weights/srg-yolo11n-seg.safetensors [more weights]`
//! A weights argument `init:W` keeps W's backbone and neck but freshly initialised SRG modules
//! (seed 0): what training started from.
use std::path::PathBuf;
use tch::nn::{ModuleT, VarStore};
use tch::{Device, Kind, Tensor};
use usview::seg::{DataOptions, LoadedModel, SegDataset, Srg};

fn norm(t: &Tensor) -> f64 {
    t.square().sum(Kind::Double).sqrt().double_value(&[])
}

fn main() -> anyhow::Result<()> {
    tch::set_num_threads(1);
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 4, "usage: srg_inspect DATA.mcap FRAMES WEIGHTS...");
    let frames: usize = args[2].parse()?;
    let _g = tch::no_grad_guard();
    for arg in &args[3..] {
        let (init, w) = match arg.strip_prefix("init:") {
            Some(rest) => (true, PathBuf::from(rest)),
            None => (false, PathBuf::from(arg)),
        };
        let lm = LoadedModel::load(&w, Device::Cpu)?;
        let cfg = lm
            .config
            .srg
            .clone()
            .ok_or_else(|| anyhow::anyhow!("{}: not an SRG model", w.display()))?;
        let mut vs = VarStore::new(Device::Cpu);
        tch::manual_seed(0);
        let mods: Vec<Srg> = lm
            .model
            .neck_levels()
            .iter()
            .map(|l| Srg::for_level(&vs.root(), &cfg, l))
            .collect();
        if !init {
            let missing = vs.load_partial(&lm.paths.weights)?;
            anyhow::ensure!(missing.is_empty(), "{}: no SRG tensors {missing:?}", w.display());
        }
        let ds = SegDataset::load(
            std::path::Path::new(&args[1]),
            None,
            &DataOptions {
                num_classes: lm.config.num_classes,
                imgsz: lm.config.imgsz,
                min_area_px: 8,
            },
        )?;
        // per level: entropy fraction, effective nodes, top-1 mass, row diversity, branch ratio, residual deviation
        let mut acc = vec![[0f64; 7]; mods.len()];
        let has_attention = cfg.local == usview::seg::LocalRelation::Full;
        let n_frames = frames.min(ds.items.len());
        for item in &ds.items[..n_frames] {
            let x = Tensor::from_slice(&item.image)
                .view([1, 1, item.height as i64, item.width as i64])
                .to_kind(Kind::Float)
                / 255.0;
            let x = x.repeat([1, lm.config.in_channels as i64, 1, 1]);
            let feats = lm.model.neck_t(&x, false);
            for (k, (m, f)) in mods.iter().zip(feats.iter()).enumerate() {
                if let Some(a) = m.attention(f) {
                    let n = a.size()[2] as f64;
                    let h = -(&a * a.clamp_min(1e-30).log()).sum_dim_intlist(-1, false, Kind::Double); // [1, N]
                    acc[k][0] += (h.mean(Kind::Double).double_value(&[])) / n.ln();
                    acc[k][1] += h.exp().mean(Kind::Double).double_value(&[]);
                    acc[k][2] += a.amax(-1, false).mean(Kind::Double).double_value(&[]);
                    let mean_row = a.mean_dim(1, true, Kind::Float);
                    acc[k][3] += ((&a - mean_row).abs().sum_dim_intlist(-1, false, Kind::Double) * 0.5)
                        .mean(Kind::Double)
                        .double_value(&[]);
                    let logits = a.clamp_min(1e-30).log();
                    acc[k][6] += logits.std_dim(-1, true, false).mean(Kind::Double).double_value(&[]);
                }
                let res = m.residual(f);
                let out = m.forward_t(f, false);
                acc[k][4] += norm(&(&out - &res)) / norm(&res);
                acc[k][5] += norm(&(&res - f)) / norm(f);
            }
        }
        println!("{arg} ({n_frames} frames of {}):", args[1]);
        for (k, a) in acc.iter().enumerate() {
            let v: Vec<f64> = a.iter().map(|x| x / n_frames as f64).collect();
            if !has_attention {
                println!(
                    "  P{}: A = I (local identity), |graph| / |residual| {:.3}, |res - X| / |X| {:.3}",
                    k + 3,
                    v[4],
                    v[5]
                );
                continue;
            }
            println!(
                "  P{}: entropy {:.3} ln N (effective nodes {:.1}), top node {:.3}, row diversity {:.3}, logit spread {:.3}, |graph| / |residual| {:.3}, |res - X| / |X| {:.3}",
                k + 3,
                v[0],
                v[1],
                v[2],
                v[3],
                v[6],
                v[4],
                v[5]
            );
        }
    }
    Ok(())
}
