//! Links the lab's test binaries against libtorch through the learner (see
//! learner/build_link.rs), and records `git describe` so experiment results name the code
//! that produced them.
include!("../learner/build_link.rs");

fn main() {
    if let Ok(lib) = std::env::var("DEP_SKYSEP_LEARNER_LIBTORCH_LIB")
        && !lib.is_empty()
    {
        link_libtorch(&lib);
    }
    // Re-run when HEAD moves (a commit, a checkout) or a source changes (so `--dirty` is
    // current). Not on .git/index: `git describe --dirty` refreshes and rewrites it, so the next
    // cargo run would rebuild the crate for nothing (the images' build after the tests did).
    println!("cargo:rerun-if-env-changed=DEP_SKYSEP_LEARNER_LIBTORCH_LIB");
    let mut watch = vec![
        "../.git/HEAD".to_string(),
        "../.git/packed-refs".to_string(),
    ];
    if let Ok(head) = std::fs::read_to_string("../.git/HEAD")
        && let Some(r) = head.trim().strip_prefix("ref: ")
    {
        watch.push(format!("../.git/{r}"));
    }
    for p in watch {
        if std::path::Path::new(&p).exists() {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    // The build script runs in lab/; the rest of the workspace is one level up.
    for p in [
        "../Cargo.toml",
        "../Cargo.lock",
        "build.rs",
        "src",
        "../src",
        "../sim",
        "../learner",
        "../coordinator",
        "../actor",
        "../proto",
        "../node",
        "../docs/experiments",
    ] {
        println!("cargo:rerun-if-changed={p}");
    }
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
