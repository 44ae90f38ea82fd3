//! The forward time of a prepared model in each fp32/bf16 layout, split into backbone + neck,
//! neck modules (SRG) and head: which layout wins on this CPU. Batch 1, 256 x 256, one thread,
//! median of 30 after 5 warm-up calls.
//! `cargo run --release --example layouts -- weights/srg-yolo11n-seg.safetensors`
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};
use usview::seg::{InferLayout, LoadedModel};

fn time(f: &dyn Fn()) -> f64 {
    usview::util::time_median_ms(5, 30, f)
}

fn main() -> anyhow::Result<()> {
    let threads: i32 = std::env::var("THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(1);
    tch::set_num_threads(threads);
    let _g = tch::no_grad_guard();
    let layouts = [
        (
            "fp32 NCHW",
            InferLayout {
                kind: Kind::Float,
                channels_last: false,
                prepacked: false,
                winograd: false,
                nhwc: false,
            },
        ),
        (
            "fp32 channels-last",
            InferLayout::channels_last(Kind::Float, Device::Cpu).without_prepacking(),
        ),
        (
            "fp32 channels-last, prepacked",
            InferLayout::channels_last(Kind::Float, Device::Cpu),
        ),
    ];
    for w in std::env::args().skip(1).map(PathBuf::from) {
        for (name, layout) in layouts {
            let mut lm = LoadedModel::load(&w, Device::Cpu)?;
            lm.model.prepare_inference(&lm.vs, layout);
            let m = &lm.model;
            let x = layout.apply(&Tensor::rand([1, 3, 256, 256], (Kind::Float, Device::Cpu)));
            let feats = m.neck_t(&x, false);
            let copy = || {
                [
                    feats[0].shallow_clone(),
                    feats[1].shallow_clone(),
                    feats[2].shallow_clone(),
                ]
            };
            let refined = m.refine_t(copy(), false);
            let t_all = time(&|| drop(m.infer(&x)));
            let t_neck = time(&|| drop(m.neck_t(&x, false)));
            let t_mods = time(&|| drop(m.refine_t(copy(), false)));
            let t_head = time(&|| drop(m.head_t(&refined, false)));
            println!(
                "{} {name:>18} ({threads} threads): infer {t_all:.2} ms = backbone + neck {t_neck:.2} + neck modules {t_mods:.2} + head {t_head:.2}",
                w.display()
            );
        }
    }
    Ok(())
}
