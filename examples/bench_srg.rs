//! Per-level cost of the SRG module at inference (batch 1, frozen weights), fp32 and bf16, 1 thread.
//! `cargo run --release --example bench_srg`
use std::time::Instant;
use tch::nn::{ModuleT, VarStore};
use tch::{Device, Kind, Tensor};
use usview::seg::{to_channels_last, InferLayout, NeckOp, Srg, SrgConfig};

use usview::util::median;

fn main() {
    tch::set_num_threads(1);
    let _g = tch::no_grad_guard();
    for (c, hw, stride) in [(64i64, 32i64, 8i64), (128, 16, 16), (256, 8, 32)] {
        for kind in [Kind::Float, Kind::BFloat16] {
            let mut vs = VarStore::new(Device::Cpu);
            let mut m = Srg::new(&vs.root(), &SrgConfig::default(), c, stride);
            if kind == Kind::BFloat16 {
                vs.bfloat16();
            }
            let layout = InferLayout {
                kind,
                channels_last: false,
                prepacked: false,
                winograd: false,
                nhwc: false,
            };
            m.prepare_inference(&layout);
            let x = Tensor::randn([1, c, hw, hw], (kind, Device::Cpu));
            let t = |f: &dyn Fn() -> Tensor| {
                for _ in 0..3 {
                    let _ = f();
                }
                median(
                    (0..30)
                        .map(|_| {
                            let t0 = Instant::now();
                            let _ = f();
                            t0.elapsed().as_secs_f64() * 1e3
                        })
                        .collect(),
                )
            };
            let full = t(&|| m.forward_t(&x, false));
            let att = t(&|| m.attention(&x).unwrap());
            let xcl = to_channels_last(&x);
            let cl = t(&|| m.forward_t(&xcl, false));
            println!(
                "C {c:3} {hw:2}x{hw:<2} {kind:?}: forward {full:.2} ms (channels-last input {cl:.2} ms), of which attention {att:.2} ms"
            );
        }
    }
}
