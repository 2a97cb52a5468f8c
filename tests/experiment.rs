//! `skysep experiment` as a user runs it: a small study end to end, its table beside the
//! paper's, resuming without redoing finished cells, re-running one cell alone from the
//! command it recorded, and clear errors on a bad experiment file.

#![allow(clippy::unwrap_used)]

mod common;

use common::{skysep, tmpdir};

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn text(o: &Output) -> String {
    format!(
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

const SMALL: &str = r#"
name = "small"
episodes = 4
eval_episodes = 5
seeds = 2
first_seed = 3
combinations = ["rule-based:X+rule-based:Y", "ppoa2c:X+random:Y"]
"#;

fn run(file: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "experiment",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--device",
        "cpu",
    ];
    args.extend_from_slice(extra);
    skysep(&args)
}

fn cell(out: &Path, comb: &str, seed: u64) -> PathBuf {
    out.join("cells").join(comb).join(format!("s{seed}"))
}

fn cell_json(out: &Path, comb: &str, seed: u64) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(cell(out, comb, seed).join("cell.json")).unwrap())
        .unwrap()
}

#[test]
fn a_small_study_runs_resumes_and_each_cell_reruns_alone() {
    let dir = tmpdir("small");
    let file = dir.join("small.toml");
    std::fs::write(&file, SMALL).unwrap();
    let out = dir.join("out");

    let o = run(&file, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("4 cells run, 0 kept"), "{}", text(&o));

    // Table I layout, one column per combination, the paper's value beside ours where the
    // paper has that column (rule-based X+Y: 0.77 NMACs), none where it has not.
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("Rule-based(X)+Rule-based(Y)"), "{table}");
    assert!(table.contains("PPOA2C(X)+Random(Y)"), "{table}");
    let total = table
        .lines()
        .find(|l| l.starts_with("| NMAC total |"))
        .unwrap();
    assert!(total.contains("(0.77)"), "{total}");
    assert_eq!(total.matches('(').count(), 1, "{total}");
    for row in [
        "NMAC AA",
        "NMAC M1",
        "N_s / 20",
        "R̄ (×10³)",
        "T̄_B (min)",
        "F_t (%)",
        "seeds × episodes",
    ] {
        assert!(
            table.contains(&format!("| {row} |")),
            "missing {row}:\n{table}"
        );
    }
    assert!(table.contains("| 2 × 5 |"), "{table}");
    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    assert!(
        csv.lines()
            .next()
            .unwrap()
            .contains("rule-based:X+rule-based:Y (paper)"),
        "{csv}"
    );

    // The pooled column is the evaluation of both seeds' cells.
    let episodes: usize = [3, 4]
        .iter()
        .map(|&s| {
            let v: serde_json::Value = serde_json::from_slice(
                &std::fs::read(cell(&out, "ppoa2cX+randomY", s).join("eval/episodes.json"))
                    .unwrap(),
            )
            .unwrap();
            v.as_array().unwrap().len()
        })
        .sum();
    assert_eq!(episodes, 10);
    let trained =
        std::fs::read_to_string(cell(&out, "ppoa2cX+randomY", 4).join("episodes.csv")).unwrap();
    assert_eq!(
        trained.lines().count(),
        1 + 4,
        "header + 4 training episodes"
    );

    for f in [
        "map.png",
        "training_reward.png",
        "curves-ppoa2cX+randomY.png",
        "mission_times.png",
    ] {
        let bytes = std::fs::read(out.join("figures").join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
    }
    // --report-only rebuilds the aggregates from finished cells and runs nothing.
    std::fs::remove_file(out.join("table.md")).unwrap();
    let o = run(&file, &out, &["--report-only"]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("0 cells run, 4 kept"),
        "{}",
        text(&o)
    );
    assert!(out.join("table.md").exists());
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("Cells finished: 4 of 4"), "{report}");
    assert!(report.contains("figures/map.png"), "{report}");
    assert!(
        report.contains("Rule-based(X)+Rule-based(Y): N_s"),
        "{report}"
    );

    // Every cell records its exact config, seed and code version.
    let rec = cell_json(&out, "ppoa2cX+randomY", 4);
    assert_eq!(rec["seed"], 4);
    assert_eq!(rec["episodes"], 4);
    assert!(!rec["code_version"].as_str().unwrap().is_empty());
    let cmd = rec["command"].as_str().unwrap();
    assert!(cmd.starts_with("skysep train "), "{cmd}");
    assert!(
        cmd.contains("--seed 4") && cmd.contains("--fleet A=ppoa2c:X"),
        "{cmd}"
    );

    // Resuming redoes nothing; a removed cell is the only one redone.
    let before =
        std::fs::read(cell(&out, "ppoa2cX+randomY", 3).join("eval/episodes.json")).unwrap();
    let o = run(&file, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("0 cells run, 4 kept"),
        "{}",
        text(&o)
    );
    std::fs::remove_file(cell(&out, "rule-basedX+rule-basedY", 4).join("cell.json")).unwrap();
    let o = run(&file, &out, &[]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("1 cells run, 3 kept"),
        "{}",
        text(&o)
    );
    let after = std::fs::read(cell(&out, "ppoa2cX+randomY", 3).join("eval/episodes.json")).unwrap();
    assert_eq!(before, after, "a kept cell was rewritten");
    // Other budgets make other cells: training cells with a different episode count rerun
    // (here two at a time).
    let o = run(&file, &out, &["--episodes", "2", "--jobs", "2"]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("2 cells run, 2 kept"),
        "{}",
        text(&o)
    );

    // The recorded command of a fixed cell reproduces its evaluation exactly.
    let rec = cell_json(&out, "rule-basedX+rule-basedY", 3);
    let cmd = rec["command"].as_str().unwrap().to_string();
    let again = dir.join("again");
    let mut args: Vec<String> = cmd.split(' ').skip(1).map(str::to_string).collect();
    let at = args.iter().position(|a| a == "--out").unwrap();
    args[at + 1] = again.display().to_string();
    let o = Command::new(env!("CARGO_BIN_EXE_skysep"))
        .args(&args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{cmd}: {}", text(&o));
    assert_eq!(
        std::fs::read(again.join("episodes.csv")).unwrap(),
        std::fs::read(cell(&out, "rule-basedX+rule-basedY", 3).join("eval/episodes.csv")).unwrap()
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn bad_experiments_get_errors_naming_the_field_and_write_nothing() {
    let dir = tmpdir("bad");
    let cases = [
        (
            SMALL.replace("rule-based:Y\"", "rule-based:Q\""),
            "combinations[0]",
        ),
        (SMALL.replace("seeds = 2", "seeds = 0"), "seeds"),
        (SMALL.replace("episodes = 4", "episodes = -4"), "episodes"),
        (
            format!("{SMALL}\nscenario = \"missing.toml\""),
            "missing.toml",
        ),
    ];
    for (i, (body, needle)) in cases.iter().enumerate() {
        let file = dir.join(format!("bad{i}.toml"));
        std::fs::write(&file, body).unwrap();
        let out = dir.join(format!("out{i}"));
        let o = run(&file, &out, &[]);
        assert!(!o.status.success(), "case {i} succeeded");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains(needle),
            "case {i}: expected `{needle}` in {err}"
        );
        assert!(!out.exists(), "case {i} wrote {}", out.display());
    }
    let o = skysep(&["experiment", "no-such-file.toml"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("give `paper` or a TOML file"));
    let file = dir.join("ok.toml");
    std::fs::write(&file, SMALL).unwrap();
    for (flag, v) in [
        ("--seeds", "3"),
        ("--seeds", "0"),
        ("--jobs", "0"),
        ("--eval-episodes", "0"),
    ] {
        let o = run(&file, &dir.join("never"), &[flag, v]);
        assert!(!o.status.success());
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(flag),
            "{flag} {v}: {}",
            text(&o)
        );
    }
    assert!(!dir.join("never").exists());
    let _ = std::fs::remove_dir_all(dir);
}
