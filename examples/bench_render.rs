//! Times the B-mode renderer on one core: reference A4C view of phantom seed 1, 256x256, default
//! `configs/sim.toml` (artifacts drawn per frame as configured), 200 frames with small rotations.
//!
//! `cargo run --release --example bench_render -- [FRAMES] [--special-case]`

use anyhow::Result;
use std::time::Instant;
use usview::sim::{Action, RenderConfig, Renderer, SectorGeometry};
use usview::volume::phantom::{generate, PhantomConfig};
use usview::volume::reference::{reference_a4c, ReferenceConfig};

/// CPU time of the calling thread (ns) from `/proc/thread-self/schedstat` (Linux), so that the
/// figure excludes time the thread waited for a core on a shared machine.
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: usize = args.iter().find_map(|a| a.parse().ok()).unwrap_or(200);
    let special = args.iter().any(|a| a == "--special-case");
    let vol = generate(1, &PhantomConfig::default());
    let pose0 = reference_a4c(&vol, &ReferenceConfig::default())?.pose;
    let g = SectorGeometry::default();
    let mut r = Renderer::new(g, RenderConfig::default().with_special_case(special))?;
    let mut out = vec![0u8; g.height * g.width];
    let poses: Vec<_> = (0..frames)
        .map(|k| pose0.apply(Action((k % 6) as u8), (k % 5) as f64 * 0.2f64.to_radians()))
        .collect();
    for p in poses.iter().take(10) {
        r.render(&vol, p, 1, &mut out);
    }
    let mut ms: Vec<f64> = Vec::with_capacity(frames);
    let (wall0, cpu0) = (Instant::now(), thread_cpu_ns());
    let mut checksum = 0u64;
    for (k, p) in poses.iter().enumerate() {
        let t = Instant::now();
        r.render(&vol, p, k as u64, &mut out);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        checksum = checksum.wrapping_add(out.iter().map(|&v| v as u64).sum::<u64>());
    }
    let wall_total = wall0.elapsed().as_secs_f64() * 1e3;
    let cpu_ms = match (cpu0, thread_cpu_ns()) {
        (Some(a), Some(b)) => format!("{:.2} ms", (b - a) as f64 / 1e6 / frames as f64),
        _ => "n/a".into(),
    };
    ms.sort_by(f64::total_cmp);
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    println!(
        "render {}x{} polar {}x{}: thread CPU {cpu_ms} per frame; wall mean {:.2} ms, median {:.2} ms, p95 {:.2} ms ({:.0} ms total) over {} frames (one thread, special_case={special}, checksum {checksum})",
        g.height,
        g.width,
        r.config().beams,
        r.config().samples,
        mean,
        ms[ms.len() / 2],
        ms[(ms.len() * 95 / 100).min(ms.len() - 1)],
        wall_total,
        ms.len()
    );
    Ok(())
}
