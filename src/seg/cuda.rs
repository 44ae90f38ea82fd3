//! libtorch's CUDA backend, loaded when `--device cuda` first asks for it.
//!
//! PyTorch splits its backend into `libtorch_cpu.so` and `libtorch_cuda.so`; the CUDA library
//! registers its kernels and CUDA hooks from static initialisers when it is loaded, and nothing
//! in this binary calls a function of it. A Rust binary is linked with `--as-needed`, so the
//! linker drops `libtorch_cuda.so` even when torch-sys names it, and libtorch then reports no
//! CUDA device on a machine that has one (a known trap of tch, tch-rs issues 329 and 980; until
//! session 37 `usview` fell into it: `readelf -d target/release/usview` listed no
//! `libtorch_cuda.so`).
//!
//! Linking it with `--no-as-needed` would load the CUDA library and its dependencies (cuDNN,
//! cuBLAS, about 2 GB of shared objects) into every command on every CPU-only machine. Instead
//! [`load`] opens it with `dlopen` the first time a command is given `--device cuda`: from the
//! directory of the loaded `libtorch_cpu.so` (so the pair always matches), else by name through
//! the executable's run path. A libtorch built without CUDA has no such file, and the error says
//! so in one line.
use std::ffi::{CStr, CString};
use std::sync::OnceLock;

/// The CUDA library's file name, beside `libtorch_cpu.so`.
const LIBRARY: &str = "libtorch_cuda.so";

/// Loads libtorch's CUDA backend once per process; `Err` with the loader's reason (the same
/// every later call) when this libtorch has none or it cannot be loaded.
///
/// Call it before anything asks libtorch about CUDA: libtorch looks its CUDA hooks up once, at the
/// first query (`tch::Cuda::is_available`, but also `tch::manual_seed`, which seeds every GPU),
/// and keeps the CPU-only stub it finds then for the rest of the process, loaded library or not.
/// [`super::parse_device`] calls it, and the binary's `--device` parser calls it while the
/// arguments are read (src/commands/args.rs); tests/cuda.rs checks both sides.
pub fn load() -> Result<(), String> {
    static LOADED: OnceLock<Result<(), String>> = OnceLock::new();
    LOADED.get_or_init(open).clone()
}

fn open() -> Result<(), String> {
    let mut tried = Vec::new();
    for path in candidates() {
        let c = CString::new(path.clone()).map_err(|_| format!("{path}: a NUL in the path"))?;
        // SAFETY: dlopen of a shared object by path; RTLD_GLOBAL so the kernels it registers
        // resolve against the already loaded libtorch_cpu / c10 like any dependency would. The
        // handle is never closed: libtorch keeps pointers into the library for the process's life.
        let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
        if !handle.is_null() {
            return Ok(());
        }
        tried.push(format!("{path}: {}", dl_error()));
    }
    Err(format!(
        "this libtorch has no CUDA backend that loads ({})",
        tried.join("; ")
    ))
}

/// Where to look: beside the loaded `libtorch_cpu.so` first, then the bare name (the
/// executable's run path, `LD_LIBRARY_PATH`).
fn candidates() -> Vec<String> {
    let mut out = Vec::new();
    if let Some(dir) = cpu_library_dir() {
        let beside = dir.join(LIBRARY);
        if beside.exists() {
            out.push(beside.to_string_lossy().into_owned());
        }
    }
    out.push(LIBRARY.into());
    out
}

/// The directory `libtorch_cpu.so` was loaded from, if the dynamic linker can say (found through
/// the oneDNN shim it exports, [`super::onednn::SYMBOL`]).
fn cpu_library_dir() -> Option<std::path::PathBuf> {
    let (_, file) = super::dnnl::elf::library_of(super::onednn::SYMBOL)?;
    file.parent().map(|p| p.to_path_buf())
}

/// The dynamic linker's last error, as text.
fn dl_error() -> String {
    // SAFETY: dlerror returns NULL or a NUL-terminated message owned by the loader
    unsafe {
        let e = libc::dlerror();
        if e.is_null() {
            "unknown error".into()
        } else {
            CStr::from_ptr(e).to_string_lossy().into_owned()
        }
    }
}
