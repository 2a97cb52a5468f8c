//! Links the learner against libtorch (see build_link.rs) and tells embedding crates where it is.
include!("build_link.rs");

fn main() {
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").unwrap_or_default();
    // Passed on to crates that embed the learner, as DEP_SKYSEP_LEARNER_LIBTORCH_LIB.
    println!("cargo:libtorch_lib={lib}");
    println!("cargo:rustc-env=SKYSEP_LIBTORCH_LIB={lib}");
    if !lib.is_empty() {
        link_libtorch(&lib);
    }
}
