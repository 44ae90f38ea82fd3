use tch::{Device, Kind, Tensor};
use usview::seg::{Precision, Segmenter};
fn main() -> anyhow::Result<()> {
    tch::set_num_threads(1);
    let _g = tch::no_grad_guard();
    let w = std::path::PathBuf::from(std::env::args().nth(1).unwrap());
    let p = if std::env::var("FP32").is_ok() {
        Precision::Fp32
    } else {
        Precision::Bf16
    };
    let seg = Segmenter::load_with(&w, Device::Cpu, p)?;
    let m = seg.model();
    let layout = m.inference_layout().unwrap();
    let x = layout.apply(&Tensor::rand([1, 3, 224, 224], (Kind::Float, Device::Cpu)));
    for _ in 0..3 {
        drop(m.infer(&x));
    }
    eprintln!("=== MARK");
    let n: usize = std::env::var("LOOP").ok().and_then(|s| s.parse().ok()).unwrap_or(1);
    let t = std::time::Instant::now();
    for _ in 0..n {
        drop(m.infer(&x));
    }
    eprintln!("=== END {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    Ok(())
}
