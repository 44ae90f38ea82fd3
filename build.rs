//! Embeds an rpath to the libtorch that torch-sys linked, so `target/*/usview` runs without
//! LD_LIBRARY_PATH (torch-sys sets none).
fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
}
