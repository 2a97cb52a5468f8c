//! The `skysep` binary as a user runs it: outputs, and clear errors on bad input.

#![allow(clippy::unwrap_used)]

mod common;

use common::{skysep, tmpdir};

use std::process::Output;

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
    let text = skysep_sim::scenario::FRISCO_TOML.replace("\"WP2\", \"WP3\"", "\"WP2\", \"WP33\"");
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
fn bench_sim_counts_the_same_steps_for_a_seed_and_its_figures_agree_with_one_time() {
    let run = |seed: &str| {
        let o = skysep(&["bench", "sim", "--episodes", "5", "--seed", seed]);
        assert!(o.status.success(), "{}", stderr(&o));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let (a, again, other) = (run("3"), run("3"), run("4"));
    let line = |out: &str, start: &str| {
        out.lines()
            .find(|l| l.starts_with(start))
            .unwrap_or_else(|| panic!("no {start:?} line in\n{out}"))
            .to_string()
    };
    // The counts are the simulator's, not the clock's: a seed repeats them, another does not.
    let counts = line(&a, "5 episodes, ");
    assert_eq!(counts, line(&again, "5 episodes, "));
    assert_ne!(counts, line(&other, "5 episodes, "));
    let steps = figure_after(&counts, "episodes, ");
    let aircraft_steps = figure_after(&counts, "steps, ");
    // 20 aircraft at most fly each decision step.
    assert!(
        0.0 < steps && steps <= aircraft_steps && aircraft_steps <= 20.0 * steps,
        "{counts}"
    );
    // ns per step, ns per aircraft-step and episodes/s are one simulator time three ways.
    let last = a.lines().last().unwrap();
    assert!(
        last.starts_with("sim: ") && last.contains("ns per 3 s decision step"),
        "{last}"
    );
    let t_steps = figure_after(last, "sim: ") * steps;
    let per_aircraft = a
        .lines()
        .find(|l| l.ends_with(" ns per aircraft-step"))
        .unwrap_or_else(|| panic!("no ns per aircraft-step in\n{a}"));
    let t_aircraft = figure_after(per_aircraft, "") * aircraft_steps;
    let t_episodes = 5.0 / figure_after(last, "step, ") * 1e9;
    for t in [t_aircraft, t_episodes] {
        assert!(
            (t / t_steps - 1.0).abs() < 0.02,
            "{t} ns vs {t_steps} ns in\n{a}"
        );
    }
}

/// The number right after `key` in `line` (e.g. "median 18.7 µs" with key "median ").
fn figure_after(line: &str, key: &str) -> f64 {
    let rest = &line[line
        .find(key)
        .unwrap_or_else(|| panic!("no {key:?} in {line}"))
        + key.len()..];
    let num: String = rest
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == '.')
        .collect();
    num.parse()
        .unwrap_or_else(|_| panic!("no number after {key:?} in {line}"))
}

#[test]
fn bench_policy_reports_a_median_forward_time() {
    let o = skysep(&["bench", "policy", "--iters", "200"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let last = stdout.lines().last().unwrap();
    assert!(
        last.starts_with("policy: median ") && last.contains("µs per forward of 20 aircraft"),
        "{last}"
    );
    let (med, min, max) = (
        figure_after(last, "median "),
        figure_after(last, "min "),
        figure_after(last, "max "),
    );
    assert!(0.0 < min && min <= med && med <= max, "{last}");
}

#[test]
fn bench_learner_times_both_cpu_update_paths() {
    let o = skysep(&[
        "bench",
        "learner",
        "--updates",
        "1",
        "--samples",
        "600",
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for label in [
        "cpu fused (default), 1 thread: ",
        "cpu fused (default), 2 threads: ",
        "cpu autograd, 1 thread: ",
        "cpu autograd, 2 threads: ",
    ] {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(label))
            .unwrap_or_else(|| panic!("no {label:?} line in\n{stdout}"));
        assert!(figure_after(line, "median ") > 0.0, "{line}");
    }
}

#[test]
fn train_writes_a_run_directory_and_resumes_from_its_checkpoint() {
    let dir = tmpdir("train");
    let out = dir.join("run");
    let o = skysep(&[
        "train",
        "--a",
        "ppoa2c:X",
        "--b",
        "rule-based:Y",
        "--episodes",
        "3",
        "--eval-episodes",
        "4",
        "--device",
        "cpu",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    for col in [
        "A_return",
        "A_policy_version",
        "A_policy_loss",
        "A_value_loss",
        "A_entropy",
        "A_approx_kl",
        "A_clip_frac",
        "A_update_ms",
        "B_successes",
    ] {
        assert!(header.contains(&col), "missing column {col}");
    }
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 3);
    let version = header
        .iter()
        .position(|c| *c == "A_policy_version")
        .unwrap();
    let versions: Vec<&str> = rows.iter().map(|r| r[version]).collect();
    assert_eq!(
        versions,
        ["0", "1", "2"],
        "one update per episode, rollouts tagged with the acting version"
    );
    let b_loss = header.iter().position(|c| *c == "B_policy_loss").unwrap();
    assert!(
        rows.iter().all(|r| r[b_loss].is_empty()),
        "a fixed fleet is never updated"
    );
    let ckpt = out.join("checkpoints/A.safetensors");
    assert!(ckpt.exists() && !out.join("checkpoints/B.safetensors").exists());
    assert!(out.join("learning_curve.png").exists() && out.join("config.json").exists());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval/summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["episodes"], 4);

    // Continue from the checkpoint: versions go on from 3, under the --ppo given now.
    let out2 = dir.join("resumed");
    let spec = format!("ppoa2c:X@{}", ckpt.display());
    let ppo = dir.join("ppo.toml");
    std::fs::write(&ppo, "entropy = 0.0125\n").unwrap();
    let o = skysep(&[
        "train",
        "--a",
        &spec,
        "--b",
        "rule-based:Y",
        "--episodes",
        "1",
        "--eval-episodes",
        "0",
        "--device",
        "cpu",
        "--ppo",
        ppo.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(out2.join("episodes.csv")).unwrap();
    assert_eq!(
        csv.lines().nth(1).unwrap().split(',').nth(version).unwrap(),
        "3"
    );
    let bytes = std::fs::read(out2.join("checkpoints/A.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let cfg: serde_json::Value =
        serde_json::from_str(header["__metadata__"]["ppo_config"].as_str().unwrap()).unwrap();
    assert_eq!(
        cfg["entropy"], 0.0125,
        "--ppo replaces a resumed checkpoint's settings"
    );
    // And evaluation reads the checkpoint as weights.
    let o = skysep(&[
        "eval",
        "--a",
        &spec,
        "--episodes",
        "2",
        "--out",
        dir.join("ev").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn bad_ppo_config_names_the_field() {
    let dir = tmpdir("bad-ppo");
    let p = dir.join("ppo.toml");
    std::fs::write(&p, "entropy = 0.01\nlearning_rate = 1.0\n").unwrap();
    let o = skysep(&[
        "train",
        "--ppo",
        p.to_str().unwrap(),
        "--episodes",
        "1",
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--ppo") && stderr(&o).contains("learning_rate"),
        "{}",
        stderr(&o)
    );
    let o = skysep(&["eval", "--a", "ppoa2c:X", "--episodes", "1"]);
    assert!(
        !o.status.success() && stderr(&o).contains("needs weights"),
        "{}",
        stderr(&o)
    );
    let o = skysep(&[
        "eval",
        "--a",
        "ppoa2c:X@/nonexistent.safetensors",
        "--episodes",
        "1",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("cannot read"),
        "{}",
        stderr(&o)
    );
}

/// `skysep train --mode MODE --episodes 6` (one libtorch thread on the CPU, no evaluation)
/// with `extra` flags into `out`: its episodes.csv rows without the timing columns.
fn train_rows(out: &std::path::Path, mode: &str, extra: &[&str]) -> Vec<Vec<String>> {
    let mut args = vec![
        "train",
        "--mode",
        mode,
        "--episodes",
        "6",
        "--eval-episodes",
        "0",
        "--device",
        "cpu",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = skysep(&args);
    assert!(o.status.success(), "{mode}: {}", stderr(&o));
    assert!(!stderr(&o).contains("refused"), "{}", stderr(&o));
    let csv = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            l.split(',')
                .zip(&header)
                .filter(|(_, h)| !h.ends_with("update_ms"))
                .map(|(v, _)| v.to_string())
                .collect()
        })
        .collect()
}

#[test]
fn embedded_services_reproduce_the_synchronous_loop_with_shared_or_private_weights() {
    // Same seeds, one libtorch thread per learner, lockstep with one actor slot: the run
    // through coordinator, learners and actor over loopback gRPC gives the same episodes,
    // versions and update statistics as the plain loop (only timings differ). So does the
    // run where A's weights stay private and its learner decides every step through Act:
    // the same seed and weights give the same actions wherever the forward runs.
    let dir = tmpdir("modes");
    let sync = train_rows(&dir.join("sync0"), "sync", &[]);
    let embedded = train_rows(&dir.join("embedded0"), "embedded", &[]);
    assert_eq!(sync.len(), 6);
    assert_eq!(sync, embedded);
    assert!(dir.join("embedded0/service/episodes.jsonl").exists());
    let private = train_rows(&dir.join("embedded2"), "embedded", &["--private", "A"]);
    assert_eq!(sync, private);
    let config = std::fs::read_to_string(dir.join("embedded2/config.json")).unwrap();
    assert!(
        config.contains("\"private\": [\n    \"A\"\n  ]"),
        "{config}"
    );
}

#[test]
fn a_private_company_under_delays_wind_and_noise_flies_what_the_plain_loop_flies() {
    // Under TLS (the embedded run) the private learner checks every ownship row against its
    // own decisions (learner::ownship): a command delay, wind and position noise must not
    // make a real episode's rows fail it, so the private run equals the plain loop.
    let dir = tmpdir("ownship");
    let sc = dir.join("disturbed.toml");
    let base = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("docs/experiments/frisco-steady.toml"),
    )
    .unwrap();
    std::fs::write(
        &sc,
        format!(
            "{base}\n[disturbance]\nposition_noise_m = 20.0\nobservation_delay_steps = 1\ncommand_delay_steps = 2\nwind_mps = 5.0\n"
        ),
    )
    .unwrap();
    let sc = sc.to_str().unwrap();
    let sync = train_rows(&dir.join("sync"), "sync", &["--scenario", sc]);
    assert_eq!(sync.len(), 6);
    let private = train_rows(
        &dir.join("private"),
        "embedded",
        &["--scenario", sc, "--private", "A"],
    );
    assert_eq!(sync, private);
}

#[test]
fn a_private_company_under_a_traffic_mix_flies_what_the_plain_loop_flies() {
    // Under a mix each episode's ticket grants that episode's own decision steps and
    // aircraft (a 1x or a 5x one here): the private learner's checks must let every real
    // episode through, whichever size it is, so the private run equals the plain loop.
    let dir = tmpdir("mixprivate");
    let sc = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/experiments/dense-grid-4x4-steady-mix-nmac5.toml"
    );
    let fleets = [
        "--scenario",
        sc,
        "--fleet",
        "C=ppoa2c:X",
        "--fleet",
        "D=ppoa2c:Y",
    ];
    let sync = train_rows(&dir.join("sync"), "sync", &fleets);
    assert_eq!(sync.len(), 6);
    let private = train_rows(
        &dir.join("private"),
        "embedded",
        &[&fleets[..], &["--private", "A"]].concat(),
    );
    assert_eq!(sync, private);
    // Both sizes flew through Act: 10 or 50 aircraft per company.
    let journal = std::fs::read_to_string(dir.join("private/service/episodes.jsonl")).unwrap();
    for size in ["\"aircraft\":10,", "\"aircraft\":50,"] {
        assert!(journal.contains(size), "no episode with {size}");
    }
}

#[test]
fn batched_updates_and_validation_checks_are_the_same_through_the_services_as_in_the_plain_loop() {
    // Two episodes per update (versions still count episodes) and a check every 2 episodes:
    // the embedded run checks the weights of exactly version 2, 4, 6 — the learners keep
    // those snapshots — so it selects what the synchronous loop selects, however the checks'
    // polling falls against training.
    let dir = tmpdir("batched");
    let ppo = dir.join("ppo.toml");
    std::fs::write(
        &ppo,
        "batch_episodes = 2\nminibatch = 128\nlr = 1e-3\ntarget_kl = 0.5\n",
    )
    .unwrap();
    let run = |mode: &str| {
        let out = dir.join(mode);
        let o = skysep(&[
            "train",
            "--mode",
            mode,
            "--episodes",
            "6",
            "--eval-episodes",
            "0",
            "--validate-every",
            "2",
            "--validation-episodes",
            "2",
            "--device",
            "cpu",
            "--ppo",
            ppo.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{mode}: {}", stderr(&o));
        let csv = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let episodes: Vec<Vec<String>> = csv
            .lines()
            .map(|l| {
                l.split(',')
                    .zip(&header)
                    // update_ms is a timing: the only column allowed to differ.
                    .filter(|(_, h)| !h.ends_with("update_ms"))
                    .map(|(v, _)| v.to_string())
                    .collect()
            })
            .collect();
        let checks = std::fs::read_to_string(out.join("validation.csv")).unwrap();
        (episodes, checks)
    };
    let (sync, embedded) = (run("sync"), run("embedded"));
    assert_eq!(sync, embedded);
    let checks: Vec<Vec<&str>> = sync
        .1
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(checks.len(), 3, "{}", sync.1);
    for row in &checks {
        // episode, then A_version at column 6 and B_version at column 9.
        assert_eq!((row[6], row[9]), (row[0], row[0]), "{}", sync.1);
    }
    // Updates only on the second episode of each pair: the first's statistics are empty.
    let a_loss = sync.0[0].iter().position(|h| h == "A_policy_loss").unwrap();
    assert!(
        sync.0[1][a_loss].is_empty() && !sync.0[2][a_loss].is_empty(),
        "{:?}",
        sync.0
    );
}

#[test]
fn a_run_whose_episodes_do_not_fill_its_batches_is_refused_naming_the_field() {
    let dir = tmpdir("batched-bad");
    let ppo = dir.join("ppo.toml");
    // `skysep train --episodes N` with `settings` as its PPO file is refused with `error`,
    // and writes nothing.
    let refused = |settings: &str, episodes: &str, error: &str| {
        std::fs::write(&ppo, settings).unwrap();
        let o = skysep(&[
            "train",
            "--episodes",
            episodes,
            "--ppo",
            ppo.to_str().unwrap(),
            "--out",
            dir.join("r").to_str().unwrap(),
        ]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains(error), "{}", stderr(&o));
        assert!(!dir.join("r").exists(), "nothing written");
    };
    refused(
        "batch_episodes = 4\n",
        "10",
        "--episodes: 10 is not a multiple",
    );
    refused(
        "batch_episodes = 100000\n",
        "100000",
        "--ppo: batch_episodes: must be in 1..=256",
    );
}

#[test]
fn a_generated_grid_layout_is_a_scenario_eval_flies_and_a_bad_parameter_is_named() {
    let dir = tmpdir("generate");
    let path = dir.join("grid.toml");
    let o = skysep(&[
        "scenario",
        "generate",
        "--rows",
        "2",
        "--cols",
        "3",
        "--companies",
        "4",
        "--aircraft-per-route",
        "3",
        "--out",
        path.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&path).unwrap();
    let sc = skysep_sim::Scenario::from_toml_str(&text, "grid").unwrap();
    assert_eq!(
        (sc.routes.len(), sc.fleets.len(), sc.aircraft_count()),
        (5, 4, 15)
    );
    let run = dir.join("eval");
    let o = skysep(&[
        "eval",
        "--scenario",
        path.to_str().unwrap(),
        "--fleet",
        "C=rule-based:X",
        "--fleet",
        "D=rule-based:Y",
        "--episodes",
        "3",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(run.join("summary.json").exists());
    let o = skysep(&[
        "scenario",
        "generate",
        "--rows",
        "1",
        "--cols",
        "1",
        "--companies",
        "3",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--companies"), "{err}");
}

/// `skysep eval` of two episodes on a generated layout, A rule-based and B random (the
/// other companies as the layout has them); fails the test if it fails.
fn eval_generated(scenario: &std::path::Path, out: &std::path::Path) -> Output {
    let o = skysep(&[
        "eval",
        "--scenario",
        scenario.to_str().unwrap(),
        "--fleet",
        "A=rule-based:X",
        "--fleet",
        "B=random:Y",
        "--episodes",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

#[test]
fn a_generated_radial_layout_is_a_scenario_eval_flies_and_a_grid_flag_is_refused_by_name() {
    let dir = tmpdir("generate-radial");
    let path = dir.join("radial.toml");
    let o = skysep(&[
        "scenario",
        "generate",
        "--layout",
        "radial",
        "--hubs",
        "4",
        "--spokes",
        "6",
        "--companies",
        "4",
        "--aircraft-per-route",
        "2",
        "--out",
        path.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sc =
        skysep_sim::Scenario::from_toml_str(&std::fs::read_to_string(&path).unwrap(), "r").unwrap();
    assert_eq!(
        (sc.routes.len(), sc.fleets.len(), sc.aircraft_count()),
        (24, 4, 48)
    );
    assert!(
        !sc.bottlenecks.is_empty(),
        "neighbouring hubs' spokes cross"
    );
    let run = dir.join("eval");
    let o = eval_generated(&path, &run);
    // Four companies: a row each in companies.md (printed too), Jain's index in the table.
    let companies = std::fs::read_to_string(run.join("companies.md")).unwrap();
    let rows: Vec<&str> = companies.lines().skip(2).collect();
    assert_eq!(
        rows.iter().map(|r| &r[..4]).collect::<Vec<_>>(),
        vec!["| A ", "| B ", "| C ", "| D "],
        "{companies}"
    );
    assert!(
        rows.iter().all(|r| r.contains("| 12 |")),
        "12 aircraft each: {companies}"
    );
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(printed.contains(companies.trim()), "{printed}");
    let table = std::fs::read_to_string(run.join("table.md")).unwrap();
    assert!(
        table.contains("J_t (%)") && table.contains("NMAC per flight-hour"),
        "{table}"
    );
    // The defaults make a layout (12 spokes would point diagonal hubs' spokes at each other).
    let o = skysep(&["scenario", "generate", "--layout", "radial"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = skysep(&["scenario", "generate", "--layout", "radial", "--rows", "3"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--rows") && err.contains("--layout radial"),
        "{err}"
    );
}

#[test]
fn a_generated_random_routes_layout_is_seeded_eval_flies_it_and_a_radial_flag_is_refused_by_name() {
    let dir = tmpdir("generate-random");
    let gen_ = |seed: &str, name: &str| {
        let path = dir.join(name);
        let o = skysep(&[
            "scenario",
            "generate",
            "--layout",
            "random",
            "--seed",
            seed,
            "--points",
            "20",
            "--routes",
            "24",
            "--area-m",
            "10000",
            "--aircraft-per-route",
            "2",
            "--out",
            path.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (path.clone(), std::fs::read_to_string(&path).unwrap())
    };
    let (path, text) = gen_("3", "a.toml");
    assert_eq!(gen_("3", "b.toml").1, text, "one seed, one file");
    assert_ne!(gen_("4", "c.toml").1, text, "another seed, another layout");
    let sc = skysep_sim::Scenario::from_toml_str(&text, "r").unwrap();
    assert_eq!(
        (sc.routes.len(), sc.fleets.len(), sc.aircraft_count()),
        (24, 4, 48)
    );
    assert!(!sc.bottlenecks.is_empty(), "routes meet at merge points");
    let run = dir.join("eval");
    eval_generated(&path, &run);
    let companies = std::fs::read_to_string(run.join("companies.md")).unwrap();
    assert_eq!(companies.lines().skip(2).count(), 4, "{companies}");
    let o = skysep(&[
        "scenario", "generate", "--layout", "random", "--spokes", "6",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--spokes") && err.contains("--layout random"),
        "{err}"
    );
    let o = skysep(&["scenario", "generate", "--layout", "random", "--hops", "0"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--hops: must be 1 to 16"), "{err}");
}

#[test]
fn the_density_study_flies_each_combination_at_each_traffic_multiple_and_its_1x_is_eval() {
    let dir = tmpdir("density");
    let out = dir.join("density");
    let o = skysep(&[
        "density",
        "--combo",
        "rules=rule-based:X+rule-based:Y",
        "--combo",
        "random:X+random:Y",
        "--densities",
        "3,1",
        "--episodes",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("| rules | 3× | 60 |"), "{table}");
    let mut rows = csv::Reader::from_path(out.join("density.csv")).unwrap();
    let rows: Vec<csv::StringRecord> = rows.records().map(|r| r.unwrap()).collect();
    // Two combinations at two multiples, in increasing order; aircraft three times over.
    let got: Vec<(&str, &str, &str)> = rows.iter().map(|r| (&r[0], &r[1], &r[2])).collect();
    assert_eq!(
        got,
        [
            ("rules", "1", "20"),
            ("rules", "3", "60"),
            ("Random(X)+Random(Y)", "1", "20"),
            ("Random(X)+Random(Y)", "3", "60")
        ]
    );
    let companies = std::fs::read_to_string(out.join("density-companies.csv")).unwrap();
    assert_eq!(companies.lines().count(), 1 + 4 * 2, "{companies}");
    assert!(out.join("density.png").exists() && out.join("density.md").exists());
    // The 1x point is the scenario itself: what `skysep eval` gives on the same episodes.
    let run = dir.join("eval");
    let o = skysep(&[
        "eval",
        "--a",
        "rule-based:X",
        "--b",
        "rule-based:Y",
        "--episodes",
        "4",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let sum: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    let nmac: f64 = rows[0][4].parse().unwrap();
    let arrivals: f64 = rows[0][6].parse().unwrap();
    assert_eq!(nmac, sum["summary"]["nmac_total"]["mean"].as_f64().unwrap());
    assert_eq!(
        arrivals,
        sum["summary"]["successes"]["mean"].as_f64().unwrap()
    );

    let o = skysep(&["density", "--combo", "rule-based:X", "--episodes", "1"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("1 policies for the scenario's 2 fleets"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn imitate_clones_the_rule_based_policy_into_a_checkpoint_that_eval_flies_and_train_resumes() {
    let dir = tmpdir("imitate");
    let out = dir.join("bc");
    let o = skysep(&[
        "imitate",
        "--a",
        "ppoa2c:X",
        "--b",
        "rule-based:Y",
        "--demos",
        "40",
        "--held-out",
        "10",
        "--epochs",
        "20",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("imitation.json")).unwrap())
            .unwrap();
    let fleets = report["fleets"].as_array().unwrap();
    assert_eq!(fleets.len(), 1, "only the ppoa2c fleet is cloned: {report}");
    assert_eq!(fleets[0]["fleet"], "A");
    let held = fleets[0]["held_out_agreement"].as_f64().unwrap();
    assert!(held > 0.85, "held-out agreement {held}");
    let ckpt = out.join("checkpoints/A.safetensors");
    assert!(!out.join("checkpoints/B.safetensors").exists());

    // The clone flies about as the rule-based policy it copies, and far better than chance.
    let arrivals = |spec: &str, name: &str| -> f64 {
        let run = dir.join(name);
        let o = skysep(&[
            "eval",
            "--a",
            spec,
            "--b",
            "rule-based:Y",
            "--episodes",
            "40",
            "--out",
            run.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap())
                .unwrap();
        s["summary"]["successes"]["mean"].as_f64().unwrap()
    };
    let clone = arrivals(&format!("ppoa2c:X@{}", ckpt.display()), "clone");
    let rule = arrivals("rule-based:X", "rule");
    let random = arrivals("random:X", "random");
    assert!(
        (clone - rule).abs() < 1.0 && clone > random + 3.0,
        "arrivals: clone {clone}, rule-based {rule}, random {random}"
    );

    // train starts PPO from it at version 0.
    let o = skysep(&[
        "train",
        "--a",
        &format!("ppoa2c:X@{}", ckpt.display()),
        "--b",
        "rule-based:Y",
        "--episodes",
        "2",
        "--eval-episodes",
        "2",
        "--validate-every",
        "0",
        "--mode",
        "sync",
        "--out",
        dir.join("tuned").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(dir.join("tuned/episodes.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let v = header
        .iter()
        .position(|c| *c == "A_policy_version")
        .unwrap();
    let versions: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(v).unwrap())
        .collect();
    assert_eq!(versions, ["0", "1"]);
}

#[test]
fn imitate_refuses_a_run_with_nothing_to_clone_a_bad_rate_or_weights_to_clone_into_naming_the_flag()
{
    let dir = tmpdir("imitate-bad");
    let o = skysep(&[
        "imitate",
        "--a",
        "rule-based:X",
        "--b",
        "random:Y",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no ppoa2c fleet"), "{}", stderr(&o));
    let o = skysep(&[
        "imitate",
        "--a",
        "ppoa2c:X",
        "--lr",
        "0",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--lr") && stderr(&o).contains("(0, 1]"),
        "{}",
        stderr(&o)
    );
    let o = skysep(&[
        "imitate",
        "--a",
        "ppoa2c:X@weights.safetensors",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--fleet A") && stderr(&o).contains("takes no @weights.safetensors"),
        "{}",
        stderr(&o)
    );
    assert!(!dir.join("checkpoints").exists(), "nothing written");
}
