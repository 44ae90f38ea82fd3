//! Where a prepared model's forward time goes: backbone + neck, the neck modules (SRG), the head;
//! with ATen's convolutions and with the prepacked oneDNN path where this libtorch has it.
//! Batch 1, 256 x 256 (or `SZ` x `SZ` from the environment), one thread, median of 40 after 5 warm-up calls.
//! The prepacked rows run oneDNN primitives kept per layer where they passed their check; with
//! `USVIEW_ONEDNN_PRIMITIVES=0` they run through libtorch's pointwise-convolution operator instead.
//! `SZ=160 cargo run --release --example profile_seg -- weights/yolo11n-seg.safetensors weights/srg-yolo11n-seg.safetensors`
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};
use usview::seg::{Precision, Segmenter};

fn time(f: &dyn Fn()) -> f64 {
    usview::util::time_median_ms(5, 40, f)
}

fn main() -> anyhow::Result<()> {
    tch::set_num_threads(1);
    let sz: i64 = match std::env::var("SZ") {
        Ok(s) => s.parse().map_err(|_| anyhow::anyhow!("SZ={s}: not a size in pixels"))?,
        Err(_) => 256,
    };
    let _g = tch::no_grad_guard();
    for w in std::env::args().skip(1).map(PathBuf::from) {
        for (p, aten) in [Precision::Fp32, Precision::Bf16]
            .into_iter()
            .flat_map(|p| [(p, true), (p, false)])
        {
            let chosen = p.layout(Device::Cpu).expect("fp32 and bf16 prepare a layout");
            let layout = if aten {
                chosen.without_prepacking()
            } else {
                chosen.with_prepacking()
            };
            if !aten && !layout.prepacked {
                continue; // this libtorch has no prepacked path: the row above is all there is
            }
            let seg = Segmenter::load_in_layout(&w, Device::Cpu, Some(layout))?;
            let m = seg.model();
            let layout = m.inference_layout().expect("prepared");
            let x = layout.apply(&Tensor::rand([1, 3, sz, sz], (Kind::Float, Device::Cpu)));
            let feats = m.neck_t(&x, false);
            let refined = m.refine_t(
                [
                    feats[0].shallow_clone(),
                    feats[1].shallow_clone(),
                    feats[2].shallow_clone(),
                ],
                false,
            );
            let t_all = time(&|| drop(m.infer(&x)));
            let t_neck = time(&|| drop(m.neck_t(&x, false)));
            let t_mods = time(&|| {
                drop(m.refine_t(
                    [
                        feats[0].shallow_clone(),
                        feats[1].shallow_clone(),
                        feats[2].shallow_clone(),
                    ],
                    false,
                ))
            });
            let t_head = time(&|| drop(m.head_t(&refined, false)));
            let t_head_plain = time(&|| drop(m.head_t(&feats, false)));
            println!(
                "{} {:>5}{}: infer {t_all:.2} ms = backbone + neck {t_neck:.2} + neck modules {t_mods:.2} + head {t_head:.2} (head on the unrefined features {t_head_plain:.2})",
                w.display(),
                p.name(),
                if aten { " (ATen convs)" } else { " (prepacked)" }
            );
        }
    }
    Ok(())
}
