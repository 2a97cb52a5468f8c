//! Links the umbrella binary against libtorch through the learner (see learner/build_link.rs),
//! and records `git describe` so experiment results name the code that produced them.
include!("learner/build_link.rs");

fn main() {
    if let Ok(lib) = std::env::var("DEP_SKYSEP_LEARNER_LIBTORCH_LIB")
        && !lib.is_empty()
    {
        link_libtorch(&lib);
    }
    // Re-run when HEAD moves or the index changes (a commit, a checkout, an add).
    println!("cargo:rerun-if-env-changed=DEP_SKYSEP_LEARNER_LIBTORCH_LIB");
    for p in [".git/HEAD", ".git/index"] {
        if std::path::Path::new(p).exists() {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    // --no-optional-locks: `--dirty` would otherwise refresh and rewrite .git/index, which
    // this script watches, so the next cargo run would rebuild the crate for nothing.
    let describe = std::process::Command::new("git")
        .args([
            "--no-optional-locks",
            "describe",
            "--always",
            "--dirty",
            "--tags",
        ])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty());
    if let Some(d) = describe {
        println!("cargo:rustc-env=SKYSEP_GIT_DESCRIBE={d}");
    }
}
