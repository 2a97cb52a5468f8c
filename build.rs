//! Links the umbrella binary against libtorch through the learner (see learner/build_link.rs).
include!("learner/build_link.rs");

fn main() {
    if let Ok(lib) = std::env::var("DEP_SKYSEP_LEARNER_LIBTORCH_LIB")
        && !lib.is_empty()
    {
        link_libtorch(&lib);
    }
    println!("cargo:rerun-if-env-changed=DEP_SKYSEP_LEARNER_LIBTORCH_LIB");
}
