//! What a user looks at (docs/observability.md): TensorBoard scalars read back with
//! TensorBoard's own reader, replays that re-simulate the recorded episode, the BlueSky export
//! of one, and the dashboard.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::{EmbeddedRun, skysep, tmpdir};

fn ok(o: &std::process::Output) -> String {
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// run → tag → [(step, value)], as TensorBoard's reader sees the log directory.
type Scalars = HashMap<String, HashMap<String, Vec<(i64, f64)>>>;

fn tensorboard_scalars(logdir: &Path) -> Scalars {
    let py = std::env::var("SKYSEP_TEST_PYTHON").expect(
        "SKYSEP_TEST_PYTHON is not set: run the tests with ./test.sh, which installs TensorBoard's reader into .tools/",
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/tb_scalars.py");
    let o = std::process::Command::new(py)
        .arg(script)
        .arg(logdir)
        .output()
        .unwrap();
    serde_json::from_str(&ok(&o)).unwrap()
}

/// `episodes.csv` as column → values per row.
fn csv_columns(path: &Path) -> HashMap<String, Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    let mut cols: HashMap<String, Vec<String>> = HashMap::new();
    for line in lines {
        for (h, v) in header.iter().zip(line.split(',')) {
            cols.entry(h.clone()).or_default().push(v.to_string());
        }
    }
    cols
}

fn check_run_scalars(mode: &str) {
    let dir = tmpdir(&format!("tb-{mode}"));
    let out = dir.join("run");
    ok(&skysep(&[
        "train",
        "--episodes",
        "5",
        "--eval-episodes",
        "0",
        "--threads",
        "1",
        "--mode",
        mode,
        "--no-dashboard",
        "--out",
        out.to_str().unwrap(),
    ]));
    let scalars = tensorboard_scalars(&out.join("tb"));
    let csv = csv_columns(&out.join("episodes.csv"));
    for fleet in ["A", "B"] {
        let run = scalars
            .get(fleet)
            .unwrap_or_else(|| panic!("no TensorBoard run {fleet}: {:?}", scalars.keys()));
        for (tag, col) in [
            ("episode/return_per_aircraft", "return"),
            ("episode/nmac_losses", "nmacs"),
            ("episode/arrivals", "successes"),
            ("episode/policy_version", "policy_version"),
            ("train/policy_loss", "policy_loss"),
            ("train/entropy", "entropy"),
            ("train/approx_kl", "approx_kl"),
            ("train/clip_frac", "clip_frac"),
        ] {
            let points = run
                .get(tag)
                .unwrap_or_else(|| panic!("{mode}: fleet {fleet} has no {tag}: {:?}", run.keys()));
            assert_eq!(
                points.len(),
                5,
                "{mode}: {fleet} {tag}: one point per episode"
            );
            let want = &csv[&format!("{fleet}_{col}")];
            for (k, ((step, v), w)) in points.iter().zip(want).enumerate() {
                // Episode scalars are at the episode index, update scalars at the version
                // the update produced (lockstep: episode k's update makes version k + 1).
                let step_want = if tag.starts_with("train/") { k + 1 } else { k };
                assert_eq!(*step, step_want as i64, "{mode}: {fleet} {tag} step");
                let w: f64 = w.parse().unwrap();
                assert!(
                    (v - w).abs() <= 1e-4 * w.abs().max(1.0),
                    "{mode}: {fleet} {tag} at {step}: TensorBoard has {v}, episodes.csv {w}"
                );
            }
        }
        for tag in [
            "train/value_loss",
            "train/update_ms",
            "train/policy_lag",
            "episode/truncated",
            "episode/nmac_total",
        ] {
            assert_eq!(run.get(tag).map(Vec::len), Some(5), "{mode}: {fleet} {tag}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn tensorboard_reads_every_scalar_of_an_embedded_run_as_its_episodes_csv_has_it() {
    check_run_scalars("embedded");
}

#[test]
fn tensorboard_reads_every_scalar_of_the_synchronous_loop_as_its_episodes_csv_has_it() {
    check_run_scalars("sync");
}

#[test]
fn a_replay_re_simulates_the_recorded_episode_and_refuses_one_that_differs() {
    let dir = tmpdir("replay");
    let run = dir.join("run");
    ok(&skysep(&[
        "train",
        "--episodes",
        "2",
        "--eval-episodes",
        "12",
        "--threads",
        "1",
        "--no-dashboard",
        "--b",
        "random:Y",
        "--out",
        run.to_str().unwrap(),
    ]));
    let records: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(run.join("eval/episodes.json")).unwrap()).unwrap();
    let first_nmac = records
        .iter()
        .position(|r| r["nmac_total"].as_u64().unwrap() > 0)
        .expect("a barely trained fleet against a random one has NMACs");
    let out = dir.join("replay");
    let stdout = ok(&skysep(&[
        "replay",
        "--run",
        run.to_str().unwrap(),
        "--first-nmac",
        "--gif-every",
        "40",
        "--out",
        out.to_str().unwrap(),
    ]));
    let rec = &records[first_nmac];
    assert!(
        stdout.starts_with(&format!("episode {first_nmac} (seed {})", rec["seed"])),
        "{stdout}"
    );
    assert_eq!(
        stdout.matches("  NMAC at ").count() as u64,
        rec["nmac_total"].as_u64().unwrap()
    );
    let gif = std::fs::read(out.join("replay.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
    let html = std::fs::read_to_string(out.join("replay.html")).unwrap();
    assert!(html.contains("const DATA = {"));
    let track: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("track.json")).unwrap()).unwrap();
    assert_eq!(track["nmacs"], rec["nmac_events"]);

    // The BlueSky export of the same episode names its NMACs and creates every aircraft.
    let scn = dir.join("case.scn");
    ok(&skysep(&[
        "export",
        "bluesky",
        "--run",
        run.to_str().unwrap(),
        "--episode",
        &first_nmac.to_string(),
        "--out",
        scn.to_str().unwrap(),
    ]));
    let text = std::fs::read_to_string(&scn).unwrap();
    assert_eq!(
        text.lines().filter(|l| l.starts_with("# NMAC at ")).count() as u64,
        rec["nmac_total"].as_u64().unwrap()
    );
    assert_eq!(text.matches(">CRE ").count(), 20);

    // A record that is not what the checkpoints fly is refused, not drawn.
    let mut tampered = records.clone();
    tampered[0]["steps"] = serde_json::json!(tampered[0]["steps"].as_u64().unwrap() + 1);
    std::fs::write(
        run.join("eval/episodes.json"),
        serde_json::to_vec(&tampered).unwrap(),
    )
    .unwrap();
    let o = skysep(&[
        "replay",
        "--run",
        run.to_str().unwrap(),
        "--episode",
        "0",
        "--no-gif",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("differs from the run's record"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_and_export_name_the_bad_flag() {
    for (args, want) in [
        (vec!["replay"], "--seed: needed without --run"),
        (
            vec!["replay", "--run", "/nonexistent-skysep-run"],
            "no evaluation records",
        ),
        (
            vec!["replay", "--seed", "1", "--episode", "2"],
            "cannot be used with",
        ),
        (
            vec!["export", "bluesky", "--seed", "1", "--altitude-ft=-5"],
            "--altitude-ft",
        ),
        (
            vec![
                "export",
                "bluesky",
                "--seed",
                "1",
                "--aircraft-type",
                "M 600",
            ],
            "--aircraft-type",
        ),
    ] {
        let o = skysep(&args);
        assert!(!o.status.success(), "{args:?} succeeded");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

fn state(run: &EmbeddedRun) -> serde_json::Value {
    let (code, body) = common::http_get(&run.dashboard, &run.with_token("/api/state"));
    assert_eq!(code, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

#[test]
fn the_dashboard_shows_progress_learners_curves_and_the_latest_episode_in_a_real_browser() {
    let dir = tmpdir("dashboard");
    let run = EmbeddedRun::start(
        &dir,
        &[
            // The main job's scenario (progress shaping) and fairness rule: the latest episode
            // must re-simulate under the progress weights it was given.
            "--scenario",
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("docs/experiments/frisco-steady.toml")
                .display()
                .to_string(),
            "--fairness",
            "8",
        ],
    );
    let addr = run.dashboard.clone();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    let mut s = state(&run);
    while s["campaign"]["done"].as_u64().unwrap() < 20 {
        assert!(std::time::Instant::now() < deadline, "no progress: {s}");
        std::thread::sleep(std::time::Duration::from_millis(300));
        s = state(&run);
    }
    assert_eq!(s["campaign"]["target"], 100_000);
    assert!(s["campaign"]["episodes_per_s"].as_f64().unwrap() > 0.0);
    assert!(s["campaign"]["eta_s"].as_f64().unwrap() > 0.0);
    assert_eq!(s["actors"][0]["id"], "embedded-0");
    for (k, name) in ["A", "B"].iter().enumerate() {
        let c = &s["companies"][k];
        assert_eq!(c["name"], *name);
        assert!(c["version"].as_u64().unwrap() >= 19, "{c}");
        assert!(
            c["info"]["version"].as_u64().is_some(),
            "each learner's Info: {c}"
        );
        assert!(c["policy_lag"].as_f64().unwrap() <= 1.0, "lockstep: {c}");
        let curve = &s["curves"][name];
        assert!(curve["episode"].as_array().unwrap().len() >= 20);
        assert_eq!(
            curve["episode"].as_array().unwrap().len(),
            curve["return"].as_array().unwrap().len()
        );
    }
    let (code, latest) = common::http_get(&addr, &run.with_token("/api/latest"));
    assert_eq!(code, 200);
    let latest: serde_json::Value = serde_json::from_str(&latest).unwrap();
    let frames = latest["track"]["frames"]
        .as_array()
        .unwrap_or_else(|| panic!("{latest}"));
    assert!(
        frames
            .iter()
            .any(|f| !f["aircraft"].as_array().unwrap().is_empty())
    );
    let (code, page) = common::http_get(&addr, &run.with_token("/"));
    assert_eq!(code, 200);
    assert!(page.contains("<canvas id=\"map\""));
    assert!(
        !page.contains("https://") && !page.contains("http://"),
        "no CDN: works offline"
    );

    // The page itself, in a real headless Chromium: curves and aircraft get drawn.
    let chromium = std::env::var("SKYSEP_CHROMIUM").expect(
        "SKYSEP_CHROMIUM is not set: run the tests with ./test.sh, which finds or installs Chromium",
    );
    let profile = dir.join("chromium-profile");
    let o = std::process::Command::new(&chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(["--virtual-time-budget=8000", "--dump-dom"])
        .arg(format!("http://{addr}{}", run.with_token("/")))
        .output()
        .unwrap();
    let dom = String::from_utf8_lossy(&o.stdout);
    let attr = |name: &str| -> u64 {
        dom.split(&format!("{name}=\""))
            .nth(1)
            .and_then(|r| r.split('"').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| {
                panic!(
                    "no {name} on the page's body: {}",
                    &dom[..dom.len().min(400)]
                )
            })
    };
    assert!(attr("data-polls") >= 1);
    assert!(
        attr("data-curve-points") >= 4 * 2 * 20,
        "every curve drawn for both companies"
    );
    assert!(
        attr("data-aircraft-drawn") >= 1,
        "the latest episode's aircraft drawn"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn under_tls_the_dashboard_answers_operators_only() {
    use common::{Proc, campaign, s};
    let dir = tmpdir("dashboard-tls");
    let pki = dir.join("pki");
    ok(&skysep(&[
        "pki",
        "dev",
        "--out",
        pki.to_str().unwrap(),
        "--companies",
        "A,B",
        "--actors",
        "a1",
    ]));
    let exp = campaign(&dir, 4, 0, "rule-based:X", "rule-based:Y");
    let mut c = Proc::start(
        "skysep-coordinator",
        &[
            s("--campaign"),
            exp.display().to_string(),
            s("--listen"),
            s("127.0.0.1:0"),
            s("--tls-dir"),
            pki.join("coordinator").display().to_string(),
            s("--dashboard-listen"),
            s("127.0.0.1:0"),
            s("--metrics-listen"),
            s("127.0.0.1:0"),
            s("--stay"),
        ],
        &dir,
        "coordinator",
        true,
    );
    let port = c.dashboard.rsplit(':').next().unwrap().to_string();
    let curl = |who: Option<&str>| {
        let mut cmd = std::process::Command::new("curl");
        cmd.args(["-sS", "--max-time", "10", "--cacert"])
            .arg(pki.join("ca/ca.pem"))
            .args(["--resolve", &format!("coordinator.skysep:{port}:127.0.0.1")]);
        if let Some(w) = who {
            cmd.arg("--cert").arg(pki.join(w).join("cert.pem"));
            cmd.arg("--key").arg(pki.join(w).join("key.pem"));
        }
        cmd.arg(format!("https://coordinator.skysep:{port}/api/state"));
        cmd.output().unwrap()
    };
    let op = curl(Some("operator-ops"));
    let body = String::from_utf8_lossy(&op.stdout);
    assert!(
        op.status.success(),
        "{}",
        String::from_utf8_lossy(&op.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["campaign"]["target"], 4);
    for who in [Some("actor-a1"), Some("learner-a"), None] {
        let o = curl(who);
        assert!(
            !o.status.success() && o.stdout.is_empty(),
            "{who:?} got an answer: {}",
            String::from_utf8_lossy(&o.stdout)
        );
    }
    // The plaintext metrics port carries no dashboard under TLS.
    let (code, _) = common::http_get(&c.metrics, "/api/state");
    assert_eq!(code, 404);
    c.kill9();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn separate_learner_and_coordinator_processes_write_one_tensorboard_run_per_company() {
    use common::{actor, campaign, coordinator, learner};
    let dir = tmpdir("tb-processes");
    let tb = dir.join("tb");
    let exp = campaign(&dir, 6, 0, "ppoa2c:X", "rule-based:Y");
    let tb_flag = tb.display().to_string();
    let mut c = coordinator(&dir, &exp, "127.0.0.1:0", &["--tensorboard", &tb_flag]);
    let la_dir = tb.join("A").display().to_string();
    let mut la = learner(
        &dir,
        "la",
        "A",
        Some(&c.grpc),
        &["--config", "X", "--tensorboard", &la_dir],
    );
    let mut a = actor(&dir, "a1", &c.grpc, 1);
    let status = c
        .wait_exit(std::time::Duration::from_secs(120))
        .expect("the campaign finishes");
    assert!(status.success(), "{}", c.log_text());
    // The learner writes each update's scalars before it publishes the update; wait for the
    // sixth (skysep's own reader here; the check below is TensorBoard's).
    let updates = || -> usize {
        std::fs::read_dir(tb.join("A"))
            .unwrap()
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().contains("learner-A"))
            .map(|e| {
                skysep_node::tensorboard::read_events(&std::fs::read(e.path()).unwrap())
                    .unwrap()
                    .len()
                    .saturating_sub(1)
            })
            .sum()
    };
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while updates() < 6 {
        assert!(
            std::time::Instant::now() < deadline,
            "learner wrote {} updates",
            updates()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    la.term();
    a.kill9();
    let scalars = tensorboard_scalars(&tb);
    let run_a = &scalars["A"];
    // The learner's updates (one per episode) and the coordinator's episodes, in one run.
    assert_eq!(run_a["train/policy_loss"].len(), 6, "{:?}", run_a.keys());
    assert_eq!(run_a["episode/arrivals"].len(), 6);
    // The fixed company has outcomes only; nobody trains it.
    let run_b = &scalars["B"];
    assert_eq!(run_b["episode/return_per_aircraft"].len(), 6);
    assert!(!run_b.contains_key("train/policy_loss"));
    let _ = std::fs::remove_dir_all(&dir);
}
