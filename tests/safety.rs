//! `skysep safety` as a user runs it: a campaign killed -9 and resumed counts what one
//! uninterrupted run counts, its first episodes are `skysep eval`'s, its failures replay
//! bit-exactly, its intervals are scipy's, and bad input is refused naming the field; a
//! rare-event run's failures replay from their draws, export to BlueSky and rank as stress
//! tests.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{skysep, tmpdir};

fn ok(o: &std::process::Output) -> String {
    assert!(
        o.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn err(o: &std::process::Output) -> String {
    assert!(
        !o.status.success(),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap()
}

fn state_done(dir: &Path) -> u64 {
    std::fs::read(dir.join("state.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["episodes_done"].as_u64())
        .unwrap_or(0)
}

/// A random company beside the rule: NMACs in most episodes, so every count is exercised.
const MIXED: [&str; 4] = ["--a", "random:X", "--b", "rule-based:Y"];

#[test]
fn a_campaign_killed_mid_run_and_resumed_counts_what_one_uninterrupted_run_counts() {
    let dir = tmpdir("safety-kill");
    let (whole, killed) = (dir.join("whole"), dir.join("killed"));
    let episodes = "6000";
    let args = |out: &Path, threads: &str| {
        let mut v: Vec<String> = MIXED.iter().map(|s| s.to_string()).collect();
        v.extend(
            [
                "--episodes",
                episodes,
                "--seed",
                "3",
                "--threads",
                threads,
                "--save-every-s",
                "0",
                "--out",
            ]
            .map(String::from),
        );
        v.push(out.display().to_string());
        v
    };
    let mut child = Command::new(env!("CARGO_BIN_EXE_skysep"))
        .arg("safety")
        .arg("run")
        .args(args(&killed, "2"))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once some state is saved, before the end (a run that ends first is caught below).
    let t0 = Instant::now();
    while state_done(&killed) < 500 && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let at_kill = state_done(&killed);
    assert!(
        (500..6000).contains(&at_kill),
        "the kill landed at {at_kill} episodes saved: not mid-run"
    );
    let resumed = ok(&skysep(
        &[
            &["safety", "run"][..],
            &args(&killed, "2")
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        ]
        .concat(),
    ));
    assert!(resumed.contains("resumed"), "{resumed}");
    ok(&skysep(
        &[
            &["safety", "run"][..],
            &args(&whole, "1")
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        ]
        .concat(),
    ));
    let (a, b) = (summary(&whole), summary(&killed));
    assert_eq!(a["estimate"], b["estimate"]);
    assert_eq!(a["estimate"]["episodes"], 6000);
    assert!(
        a["estimate"]["rate"]["events"].as_u64().unwrap() > 100,
        "{a}"
    );
    for f in ["nmac-episodes.csv", "failures.jsonl"] {
        assert_eq!(
            std::fs::read(whole.join(f)).unwrap(),
            std::fs::read(killed.join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn a_campaigns_first_episodes_are_skysep_evals_and_its_failures_replay_bit_exactly() {
    let dir = tmpdir("safety-eval");
    let (camp, eval) = (dir.join("camp"), dir.join("eval"));
    let common = ["--wind-mps", "6", "--episodes", "150", "--seed", "2"];
    let mut a: Vec<&str> = vec!["safety", "run", "--out"];
    let camp_s = camp.display().to_string();
    a.push(&camp_s);
    a.extend(common);
    ok(&skysep(&a));
    let eval_s = eval.display().to_string();
    let mut e: Vec<&str> = vec!["eval", "--out", &eval_s];
    e.extend(common);
    ok(&skysep(&e));
    // The NMAC episodes of the evaluation are those the campaign lists, with their seeds.
    let mut rd = csv::Reader::from_path(eval.join("episodes.csv")).unwrap();
    let hdr = rd.headers().unwrap().clone();
    let col = |n: &str| hdr.iter().position(|h| h == n).unwrap();
    let (ep, seed, n) = (col("episode"), col("seed"), col("nmac_total"));
    let want: Vec<String> = rd
        .records()
        .map(|r| r.unwrap())
        .filter(|r| r[n] != *"0")
        .map(|r| format!("{},{},{}", &r[ep], &r[seed], &r[n]))
        .collect();
    let listed = std::fs::read_to_string(camp.join("nmac-episodes.csv")).unwrap();
    let got: Vec<String> = listed
        .lines()
        .skip(1)
        .map(|l| l.split(',').take(3).collect::<Vec<_>>().join(","))
        .collect();
    assert!(
        !want.is_empty(),
        "6 m/s wind gives the rule-based pair NMACs"
    );
    assert_eq!(got, want);
    let s = summary(&camp);
    assert_eq!(
        s["estimate"]["rate"]["events"].as_u64().unwrap(),
        want.iter()
            .map(|l| l.rsplit(',').next().unwrap().parse::<u64>().unwrap())
            .sum::<u64>()
    );
    // Its first failure re-flown from the campaign directory (replay checks the record).
    let out = dir.join("replay").display().to_string();
    let r = ok(&skysep(&[
        "replay",
        "--run",
        &camp_s,
        "--first-nmac",
        "--no-gif",
        "--out",
        &out,
    ]));
    assert!(dir.join("replay/replay.html").is_file(), "{r}");
    let first_seed = got[0].split(',').nth(1).unwrap();
    ok(&skysep(&[
        "replay", "--run", &camp_s, "--seed", first_seed, "--no-gif", "--out", &out,
    ]));
}

#[test]
fn a_rare_event_runs_failures_replay_from_their_draws_export_to_bluesky_and_rank_as_stress_tests() {
    let dir = tmpdir("safety-rare");
    let rare = dir.join("rare");
    let rare_s = rare.display().to_string();
    let o = ok(&skysep(&[
        "safety",
        "rare",
        "--wind-mps",
        "6",
        "--stage-episodes",
        "200",
        "--max-stages",
        "2",
        "--episodes",
        "400",
        "--threads",
        "2",
        "--out",
        &rare_s,
    ]));
    assert!(
        o.contains("NMACs per flight-hour") && o.contains("effective sample size"),
        "{o}"
    );
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(rare.join("rare.json")).unwrap()).unwrap();
    assert!(
        s["nmac_episodes"].as_u64().unwrap() > 0,
        "6 m/s wind gives NMACs: {s}"
    );
    // Failure 0 re-flown from its seed and draws (replay checks it against its listing).
    let out = dir.join("replay").display().to_string();
    let r = ok(&skysep(&[
        "replay",
        "--run",
        &rare_s,
        "--failure",
        "0",
        "--no-gif",
        "--out",
        &out,
    ]));
    assert!(r.contains("NMAC at"), "{r}");
    let scn = dir.join("f0.scn");
    let scn_s = scn.display().to_string();
    ok(&skysep(&[
        "export",
        "bluesky",
        "--run",
        &rare_s,
        "--failure",
        "0",
        "--out",
        &scn_s,
    ]));
    assert!(std::fs::read_to_string(&scn).unwrap().contains("CRE "));
    let e = err(&skysep(&[
        "replay",
        "--run",
        &rare_s,
        "--failure",
        "100000",
    ]));
    assert!(e.contains("--failure 100000"), "{e}");
    let st = ok(&skysep(&[
        "safety",
        "stress",
        "--run",
        &rare_s,
        "--top",
        "2",
        "--replays",
        "false",
    ]));
    assert!(st.contains("| 1 |"), "{st}");
    assert!(rare.join("stress/stress.md").is_file());
    // A traffic mix is refused: its seeds pick the scenario, which the draws do not cover.
    let mix = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("docs/experiments/dense-grid-4x4-steady-mix-nmac5.toml");
    let e = err(&skysep(&[
        "safety",
        "rare",
        "--scenario",
        mix.to_str().unwrap(),
        "--out",
        &dir.join("m").display().to_string(),
    ]));
    assert!(e.contains("--scenario: a traffic mix"), "{e}");
}

#[test]
fn bad_input_is_refused_naming_the_field_and_writes_nothing() {
    let dir = tmpdir("safety-bad");
    let out = dir.join("c").display().to_string();
    let run = |extra: &[&str]| {
        let mut a = vec!["safety", "run", "--out", &out];
        a.extend_from_slice(extra);
        err(&skysep(&a))
    };
    let e = run(&["--episodes", "-5"]);
    assert!(e.contains("invalid value '-5' for '--episodes"), "{e}");
    assert!(run(&["--episodes", "0"]).contains("--episodes: must be at least 1"));
    assert!(run(&["--a", "wizard:X"]).contains("--a"));
    assert!(run(&["--traffic", "0"]).contains("--traffic: must be at least 1"));
    assert!(run(&["--confidence", "1.5"]).contains("--confidence"));
    assert!(run(&["--wind-mps", "-1"]).contains("--wind-mps"));
    let empty = dir.join("empty.toml");
    let frisco = skysep_sim::Scenario::frisco().to_toml();
    let none = frisco.replace("aircraft_per_route = 5", "aircraft_per_route = 0");
    assert_ne!(none, frisco, "the Frisco file names aircraft_per_route = 5");
    std::fs::write(&empty, none).unwrap();
    let e = run(&["--scenario", empty.to_str().unwrap()]);
    assert!(e.contains("aircraft_per_route"), "{e}");
    assert!(
        !dir.join("c").exists(),
        "a refused campaign wrote its directory"
    );
    // A directory of another campaign is not overwritten.
    ok(&skysep(&[
        "safety",
        "run",
        "--out",
        &out,
        "--episodes",
        "5",
    ]));
    let e = run(&["--episodes", "5", "--seed", "1"]);
    assert!(e.contains("--seed differs"), "{e}");
    let e = err(&skysep(&[
        "safety", "interval", "--events", "3", "--trials", "2",
    ]));
    assert!(e.contains("--trials"), "{e}");
}

#[test]
fn intervals_are_scipys_chi_square_and_beta_quantiles() {
    let py = std::env::var("SKYSEP_TEST_PYTHON").expect(
        "SKYSEP_TEST_PYTHON is not set: run the tests with ./test.sh, which installs scipy into .tools/",
    );
    let cases = [
        (0u64, 751.0, 300u64),
        (1, 1.0, 20),
        (7, 2.5e5, 1000),
        (21, 49_700.0, 20_000),
        (1_000, 3.1e6, 1_000_000),
    ];
    let mut script = String::from("from scipy.stats import chi2, beta\n");
    let mut ours = Vec::new();
    for (k, t, n) in cases {
        let o = ok(&skysep(&[
            "safety",
            "interval",
            "--events",
            &k.to_string(),
            "--exposure",
            &t.to_string(),
            "--trials",
            &n.to_string(),
        ]));
        ours.extend(o.lines().map(|l| {
            let v: Vec<f64> = l.split(' ').skip(3).map(|x| x.parse().unwrap()).collect();
            (v[0], v[1])
        }));
        script.push_str(&format!(
            "k, t, n = {k}, {t}, {n}\n\
             print(0.0 if k == 0 else chi2.ppf(0.025, 2 * k) / 2 / t, chi2.ppf(0.975, 2 * k + 2) / 2 / t)\n\
             print(0.0 if k == 0 else beta.ppf(0.025, k, n - k + 1), 1.0 if k == n else beta.ppf(0.975, k + 1, n - k))\n"
        ));
    }
    let o = Command::new(py).arg("-c").arg(&script).output().unwrap();
    let theirs: Vec<(f64, f64)> = ok(&o)
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            (v[0], v[1])
        })
        .collect();
    assert_eq!(ours.len(), theirs.len());
    assert_eq!(ours.len(), 2 * cases.len());
    for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        for (x, y) in [(a.0, b.0), (a.1, b.1)] {
            assert!(
                x.is_finite() && (x - y).abs() <= 1e-9 * y.abs().max(1e-300),
                "line {i}: ours {a:?}, scipy {b:?}"
            );
        }
    }
}
