//! The `skysep` binary as a user runs it: outputs, and clear errors on bad input.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Output};

fn skysep(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_skysep"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run skysep")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("skysep-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create temp dir");
    d
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn eval_prints_the_table_and_writes_csv_and_json() {
    let dir = tmpdir("eval");
    let out = dir.join("run");
    let o = skysep(&[
        "eval",
        "--a",
        "rule-based:X",
        "--b",
        "random:Y",
        "--episodes",
        "12",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for row in [
        "NMAC AA",
        "NMAC AB",
        "NMAC BB",
        "NMAC M1",
        "NMAC M2",
        "NMAC IN",
        "NMAC total",
        "N_s / 20",
        "R̄ (×10³)",
        "T̄_A (min)",
        "T̄_B (min)",
        "F_t (%)",
    ] {
        assert!(stdout.contains(row), "missing row {row}:\n{stdout}");
    }
    let csv = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    assert_eq!(csv.lines().count(), 13, "header + 12 episodes");
    assert!(csv.lines().next().unwrap().starts_with(
        "episode,seed,steps,nmac_total,nmac_AA,nmac_AB,nmac_BB,nmac_M1,nmac_M2,nmac_IN"
    ));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["episodes"], 12);
    assert_eq!(summary["policies"]["B"], "random:Y");
    let episodes: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("episodes.json")).unwrap()).unwrap();
    assert_eq!(episodes.as_array().unwrap().len(), 12);
    // Totals in the table match the per-episode records.
    let total: f64 = episodes
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["nmac_total"].as_f64().unwrap())
        .sum();
    let mean = summary["summary"]["nmac_total"]["mean"].as_f64().unwrap();
    assert!((mean - total / 12.0).abs() < 1e-12);
    assert!(out.join("summary.csv").exists() && out.join("table.md").exists());
}

#[test]
fn bad_scenario_file_names_the_field() {
    let dir = tmpdir("bad-scenario");
    let text = skysep_actor::scenario::FRISCO_TOML.replace("\"WP2\", \"WP3\"", "\"WP2\", \"WP33\"");
    let path = dir.join("bad.toml");
    std::fs::write(&path, text).unwrap();
    let o = skysep(&[
        "eval",
        "--scenario",
        path.to_str().unwrap(),
        "--episodes",
        "1",
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("routes[1].waypoints[1]") && err.contains("WP33"),
        "{err}"
    );
    assert!(!dir.join("o").exists(), "nothing written on bad input");
}

#[test]
fn bad_flags_get_clear_errors() {
    let o = skysep(&["eval", "--a", "rule-based:Z", "--episodes", "1"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--a") && stderr(&o).contains("`Z`"),
        "{}",
        stderr(&o)
    );
    let o = skysep(&["eval", "--a", "greedy:X"]);
    assert!(
        !o.status.success() && stderr(&o).contains("unknown policy kind"),
        "{}",
        stderr(&o)
    );
    let o = skysep(&["eval", "--fleet", "C=random:X", "--episodes", "1"]);
    assert!(
        !o.status.success() && stderr(&o).contains("no fleet `C`"),
        "{}",
        stderr(&o)
    );
    let o = skysep(&["eval", "--episodes", "0"]);
    assert!(
        !o.status.success() && stderr(&o).contains("--episodes"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bench_sim_ends_with_the_figure_line() {
    let o = skysep(&["bench", "sim", "--episodes", "5"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let last = stdout.lines().last().unwrap();
    assert!(
        last.starts_with("sim: ")
            && last.contains("ns per 3 s decision step")
            && last.contains("episodes/s"),
        "{last}"
    );
}
