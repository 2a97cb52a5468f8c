//! `skysep-coordinator` as a user starts it: bad experiment files are refused with the field
//! named, before anything listens.

#![allow(clippy::unwrap_used)]

use std::process::Command;

fn run_with(text: &str, name: &str) -> (bool, String) {
    let dir = std::env::temp_dir().join(format!("skysep-coord-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("exp.toml");
    std::fs::write(&p, text).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_skysep-coordinator"))
        .args(["--listen", "127.0.0.1:0", "--experiment"])
        .arg(&p)
        .env("SKYSEP_INSECURE", "true")
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

const GOOD: &str = "episodes = 0\n[[fleets]]\nname = \"A\"\npolicy = \"rule-based\"\nconfig = \"X\"\n\
                    [[fleets]]\nname = \"B\"\npolicy = \"random\"\nconfig = \"Y\"\n";

#[test]
fn bad_experiment_files_name_the_field() {
    for (name, text, want) in [
        ("config", GOOD.replace("\"Y\"", "\"Q\""), "fleets[1].config"),
        ("policy", GOOD.replace("random", "clever"), "clever"),
        ("unknown", format!("{GOOD}\nepisodez = 3\n"), "episodez"),
        ("dup", GOOD.replace("\"B\"", "\"A\""), "appears twice"),
        (
            "scenario",
            format!("scenario = \"nope.toml\"\n{GOOD}"),
            "scenario",
        ),
    ] {
        let (ok, err) = run_with(&text, name);
        assert!(!ok, "{name} was accepted");
        assert!(err.contains(want), "{name}: {err}");
    }
}

#[test]
fn an_experiment_with_nothing_to_run_finishes_at_once() {
    let (ok, err) = run_with(GOOD, "empty");
    assert!(ok, "{err}");
}
