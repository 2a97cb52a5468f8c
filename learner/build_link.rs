// Shared by the build scripts of crates whose binaries link libtorch (included with
// `include!`): an rpath so binaries run without LD_LIBRARY_PATH, and libtorch_cuda linked
// for real. tch names torch_cuda with a plain `-l`, which `--as-needed` drops because no
// symbol is referenced directly (CUDA registers itself from static initialisers); then
// `Cuda::is_available()` is false even on a GPU box.
fn link_libtorch(lib: &str) {
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    if std::path::Path::new(lib).join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
