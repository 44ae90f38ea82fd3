//! CUDA (`--device cuda`): libtorch's CUDA backend is loaded when asked for, and where a GPU is
//! present, training and inference run on it and agree with the CPU.
//!
//! One test function, so nothing in this process asks libtorch about CUDA before `parse_device`
//! loads the backend (libtorch keeps the hooks it finds at the first query; src/seg/cuda.rs).
//! Without a GPU the GPU half is skipped with a line on stderr; the loading half runs everywhere.
use std::ffi::CString;
use std::path::Path;
use tch::{Device, Kind, Tensor};
use usview::seg::{parse_device, train, DeviceError, Precision, Segmenter, TrainOptions, TrainPrecision};

mod common;

/// Whether a shared object of this name is loaded in the process.
fn is_loaded(name: &str) -> bool {
    let name = CString::new(name).unwrap();
    // SAFETY: RTLD_NOLOAD only looks the name up among loaded objects; a handle it returns holds
    // one more reference, given back by dlclose
    unsafe {
        let h = libc::dlopen(name.as_ptr(), libc::RTLD_NOW | libc::RTLD_NOLOAD);
        !h.is_null() && libc::dlclose(h) == 0
    }
}

#[test]
fn cuda_backend_loads_and_gpu_runs_agree_with_the_cpu() {
    assert!(!is_loaded("libtorch_cuda.so"), "the CUDA library is not linked in");
    let device = match parse_device("cuda") {
        Ok(d) => d,
        Err(DeviceError::NoCudaBackend(_, why)) => {
            // a CPU-only libtorch: the error says which file is missing
            assert!(why.contains("libtorch_cuda.so"), "{why}");
            eprintln!("cuda: skipped, {why}");
            return;
        }
        Err(e) => {
            assert!(matches!(e, DeviceError::NoCuda(_)), "{e}");
            assert!(is_loaded("libtorch_cuda.so"), "parse_device loaded the CUDA backend");
            // libtorch now has its real CUDA hooks: allocating on a GPU fails for want of a
            // driver or device, not for want of the CUDA library (the stub's message)
            let err = Tensor::f_zeros([2], (Kind::Float, Device::Cuda(0))).expect_err("no GPU here");
            let err = err.to_string();
            assert!(!err.contains("without ATen_cuda"), "{err}");
            eprintln!("cuda: backend loaded, no GPU here: the GPU checks are skipped");
            return;
        }
    };
    eprintln!("cuda: {} device(s), running on {device:?}", tch::Cuda::device_count());
    inference_agrees_with_the_cpu(device);
    training_loss_falls(device);
}

/// The shipped SRG-YOLO on a reference A4C frame: the class map on the GPU, as trained and at
/// `auto` (bf16 there), against the CPU's exact one.
fn inference_agrees_with_the_cpu(device: Device) {
    let img = common::reference_a4c_frame();
    let (w, h) = (256, 256);
    // relative: cargo runs tests from the package root, and scripts/device_check.sh from the
    // repository root of the copy on a GPU machine
    let path = Path::new("weights/srg-yolo11n-seg.safetensors");
    let cpu = Segmenter::load_with(path, Device::Cpu, Precision::Exact).unwrap();
    let want = cpu.predict(&img, w, h).unwrap();
    for (p, floor) in [(Precision::Exact, 0.99), (Precision::Auto, 0.97)] {
        let got = Segmenter::load_with(path, device, p)
            .unwrap()
            .predict(&img, w, h)
            .unwrap();
        let frac = common::agreement(&got.class_map, &want.class_map);
        eprintln!("cuda {}: class map agreement with the CPU's exact {frac:.4}", p.name());
        assert!(frac > floor, "cuda {}: class maps agree on only {frac:.4}", p.name());
    }
}

/// The tiny run of tests/seg_train.rs on the GPU: its mask loss falls as on the CPU.
fn training_loss_falls(device: Device) {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = common::tiny_config(6);
    cfg.train.precision = TrainPrecision::Fp32;
    let opts = TrainOptions {
        out: dir.path().to_path_buf(),
        resume: false,
        device,
        progress: false,
        stop_after_epochs: None,
    };
    let s = train(
        &cfg,
        &common::tiny_dataset(8, 1),
        Some(&common::tiny_dataset(4, 2)),
        &opts,
    )
    .unwrap();
    assert_eq!(s.epochs_done, 6);
    let text = std::fs::read_to_string(dir.path().join("metrics.json")).unwrap();
    let hist: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    let seg: Vec<f64> = hist.iter().map(|r| r["loss"][1].as_f64().unwrap()).collect();
    eprintln!("cuda: mask loss per epoch: {seg:?}");
    assert!(
        (seg[4] + seg[5]) / 2.0 < 0.75 * seg[0],
        "mask loss did not fall: {seg:?}"
    );
    assert!(dir.path().join("best.safetensors").is_file());
}
