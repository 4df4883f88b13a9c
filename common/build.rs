//! Shared build script of every omt crate that links libtorch: it writes libtorch's folder into the
//! rpath of the crate's binaries, tests, examples and benches, so that none of them needs
//! `LD_LIBRARY_PATH`. torch-sys (a direct dependency of each such crate) exports that folder as
//! `DEP_TCH_LIBTORCH_LIB`.
//!
//! A GPU build sets `OMT_CUDA=1`: rustc links with `--as-needed`, which would drop `libtorch_cuda`
//! because no symbol of it is referenced directly, and then libtorch finds no CUDA device.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=OMT_CUDA");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    if std::env::var("OMT_CUDA").is_ok_and(|v| v == "1") {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
