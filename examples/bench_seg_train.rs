//! Times the parts of one YOLO11-seg training step (augmentation, forward, loss, backward,
//! optimizer) on a dataset, at a given batch and thread count, in fp32 and in the bf16 training
//! mode (`train.precision = "bf16"`: working copy, fp32 master; the same batches):
//! `cargo run --release --example bench_seg_train -- DATA.mcap [batch] [threads] [steps] [fp32|bf16|both]`.
use std::path::Path;
use std::time::Instant;
use tch::nn::VarStore;
use tch::Device;
use usview::seg::*;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let data = args.get(1).map(String::as_str).unwrap_or("data/generated/seg-val.mcap");
    let batch: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(8);
    let threads: i32 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(2);
    let steps: usize = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(5);
    let modes: Vec<TrainPrecision> = match args.get(5).map(String::as_str).unwrap_or("both") {
        "fp32" => vec![TrainPrecision::Fp32],
        "bf16" => vec![TrainPrecision::Bf16],
        "both" => vec![TrainPrecision::Fp32, TrainPrecision::Bf16],
        other => anyhow::bail!("mode must be fp32, bf16 or both, got {other}"),
    };
    tch::set_num_threads(threads);
    let cfg = SegTrainConfig::new(SegModelConfig::n(7));
    let ds = SegDataset::load(
        Path::new(data),
        None,
        &DataOptions {
            num_classes: 7,
            imgsz: cfg.model.imgsz,
            min_area_px: 8,
        },
    )?;
    let mut fp32_rate = None;
    for mode in modes {
        let rate = run(&ds, &cfg, batch, steps, mode)?;
        let ratio = fp32_rate
            .map(|r| format!(" = {:.2}x fp32", rate / r))
            .unwrap_or_default();
        println!("  -> {} {rate:.1} img/s{ratio}", mode.name());
        if mode == TrainPrecision::Fp32 {
            fp32_rate = Some(rate);
        }
    }
    Ok(())
}

fn run(ds: &SegDataset, cfg: &SegTrainConfig, batch: usize, steps: usize, mode: TrainPrecision) -> anyhow::Result<f64> {
    let threads = tch::get_num_threads();
    tch::manual_seed(0);
    let vs = VarStore::new(Device::Cpu);
    let model = YoloSeg::new(&vs.root(), &cfg.model);
    let working = (mode == TrainPrecision::Bf16).then(|| WorkingCopy::new(&vs, &cfg.model, Device::Cpu));
    let mut opt = SegOptimizer::new(&vs.variables(), OptimizerChoice::Adamw, 1e-3, 0.9, 5e-4);
    let loss_fn = SegLoss::new(&cfg.loss);
    let mut t = [0.0f64; 5];
    for step in 0..steps + 1 {
        let t0 = Instant::now();
        let samples: Vec<TrainSample> = (0..batch)
            .map(|k| {
                let mut rng = sample_rng(0, step, k);
                train_sample(
                    ds,
                    (step * batch + k) % ds.len(),
                    cfg.model.imgsz,
                    &cfg.augment,
                    true,
                    &mut rng,
                )
            })
            .collect();
        let b = collate(&samples);
        let x = model_input(&b.images, 3, Device::Cpu);
        let t1 = Instant::now();
        let out = match &working {
            Some(w) => w.forward(&x),
            None => model.forward_t(&x, true),
        };
        let _ = out.proto.sum(tch::Kind::Float).double_value(&[]);
        let t2 = Instant::now();
        let parts = loss_fn.loss(&out, &b.targets).map_err(anyhow::Error::msg)?;
        let _ = parts.total.double_value(&[]);
        let t3 = Instant::now();
        parts.total.backward();
        if let Some(w) = &working {
            w.grads_to_master();
        }
        let t4 = Instant::now();
        opt.clip_grad_norm(10.0);
        opt.step();
        opt.zero_grad();
        if let Some(w) = &working {
            w.sync_from_master();
        }
        let t5 = Instant::now();
        if step > 0 {
            for (acc, d) in t.iter_mut().zip([t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4]) {
                *acc += d.as_secs_f64();
            }
        }
    }
    let total: f64 = t.iter().sum();
    let n = steps as f64;
    println!(
        "{}: batch {batch}, {threads} threads, {steps} steps: augment {:.0} ms, forward {:.0} ms, loss {:.0} ms, backward {:.0} ms, optimizer {:.0} ms per step; {:.1} img/s",
        mode.name(),
        t[0] / n * 1e3,
        t[1] / n * 1e3,
        t[2] / n * 1e3,
        t[3] / n * 1e3,
        t[4] / n * 1e3,
        batch as f64 * n / total
    );
    Ok(batch as f64 * n / total)
}
