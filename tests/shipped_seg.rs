//! The shipped segmenters: they load, find the four chambers in a reference A4C frame of a test
//! phantom, and every inference precision (batch norm folded, bf16 + channels-last) gives nearly
//! the class map of the model exactly as trained.
use std::path::Path;
use usview::seg::{Precision, Segmenter};

mod common;

#[test]
fn shipped_segmenters_agree_across_precisions() {
    tch::set_num_threads(1);
    let img = common::reference_a4c_frame();
    let (w, h) = (256, 256);
    for weights in usview::acquire::DEFAULT_SEG_WEIGHTS {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(weights);
        assert!(path.is_file(), "{weights} is shipped");
        let exact = Segmenter::load_with(&path, tch::Device::Cpu, Precision::Exact).unwrap();
        let want = exact.predict(&img, w, h).unwrap();
        for code in 1..=4u8 {
            // RV, LV, RA, LA (1 + class id)
            let px = want.class_map.iter().filter(|&&c| c == code).count();
            assert!(
                px > 200,
                "{weights}: class code {code} has {px} px in a reference A4C frame"
            );
        }
        // `auto` as well: on a CPU with more than one fast path, whichever it timed fastest
        for p in [Precision::Fp32, Precision::Bf16, Precision::Auto] {
            let got = Segmenter::load_with(&path, tch::Device::Cpu, p)
                .unwrap()
                .predict(&img, w, h)
                .unwrap();
            let frac = common::agreement(&got.class_map, &want.class_map);
            eprintln!("{weights} {}: class map agreement with exact {frac:.4}", p.name());
            assert!(
                frac > 0.97,
                "{weights} {}: class maps agree on only {frac:.4}",
                p.name()
            );
        }
    }
}
