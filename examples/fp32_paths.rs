//! The fp32 forward time of one model under each convolution path this CPU can take, interleaved
//! in one process so that a drifting machine moves them all alike: rounds of six forwards per path,
//! medians over all rounds. Paths: the default (`InferLayout::channels_last`), without our NHWC
//! kernels (session 32's path), without Winograd, and oneDNN's kept primitives everywhere (the
//! reference the others are divided by); where the default runs the SRG graph branch on the host
//! (`src/seg/srg/host.rs`), also the default with that branch in libtorch (`USVIEW_SRG_HOST=0`). Batch 1, `SZ` px square (default 224), `THREADS` intra-op
//! threads (default 1), `ROUNDS` rounds (default 12).
//! `scripts/avx2_standin.sh cargo run --release --example fp32_paths -- weights/srg-yolo11n-seg.safetensors`
use tch::{Device, Kind, Tensor};
use usview::seg::{InferLayout, Segmenter};

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> anyhow::Result<T> {
    match std::env::var(name) {
        Ok(v) => v.parse().map_err(|_| anyhow::anyhow!("{name}={v}: not a number")),
        Err(_) => Ok(default),
    }
}

fn main() -> anyhow::Result<()> {
    usview::util::alloc::keep_freed_pages();
    let threads: i32 = env_or("THREADS", 1)?;
    let (sz, rounds): (i64, usize) = (env_or("SZ", 224)?, env_or("ROUNDS", 12)?);
    tch::set_num_threads(threads);
    let _g = tch::no_grad_guard();
    let w = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or_else(|| anyhow::anyhow!("usage: fp32_paths WEIGHTS"))?,
    );
    let default = InferLayout::channels_last(Kind::Float, Device::Cpu);
    let mut paths = vec![("default", default)];
    for (name, l) in [
        ("no NHWC kernels", default.without_nhwc()),
        ("no Winograd", default.without_winograd()),
        ("kept primitives", default.with_prepacking()),
    ] {
        if paths.iter().all(|(_, p)| *p != l) {
            paths.push((name, l));
        }
    }
    let mut segs = paths
        .iter()
        .map(|(_, l)| Segmenter::load_in_layout(&w, Device::Cpu, Some(*l)))
        .collect::<Result<Vec<_>, _>>()?;
    // the default with the SRG graph branch left to libtorch (read when the model is prepared)
    if default.nhwc && std::env::var_os("USVIEW_SRG_HOST").is_none() {
        std::env::set_var("USVIEW_SRG_HOST", "0");
        segs.insert(1, Segmenter::load_in_layout(&w, Device::Cpu, Some(default))?);
        std::env::remove_var("USVIEW_SRG_HOST");
        paths.insert(1, ("SRG in libtorch", default));
    }
    let x = default.apply(&Tensor::rand([1, 3, sz, sz], (Kind::Float, Device::Cpu)));
    for s in &segs {
        for _ in 0..3 {
            drop(s.model().infer(&x));
        }
    }
    let mut times = vec![Vec::new(); segs.len()];
    for _ in 0..rounds {
        for (s, t) in segs.iter().zip(times.iter_mut()) {
            for _ in 0..6 {
                let start = std::time::Instant::now();
                drop(s.model().infer(&x));
                t.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    let medians: Vec<f64> = times
        .iter_mut()
        .map(|t| {
            t.sort_by(f64::total_cmp);
            t[t.len() / 2]
        })
        .collect();
    let reference = *medians.last().expect("at least the default path");
    println!("{} at {sz} px, {threads} thread(s), {rounds} rounds:", w.display());
    for ((name, l), m) in paths.iter().zip(&medians) {
        println!(
            "  {name:>16}: {m:6.2} ms = {:.3} x the last row   ({})",
            m / reference,
            usview::seg::describe_layout(Some(*l))
        );
    }
    Ok(())
}
