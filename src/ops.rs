//! Operator commands for a running deployment: `skysep status` (the coordinator's campaign
//! and each learner's Info, as JSON) and `skysep journal check` (a coordinator journal holds
//! exactly its campaign's episodes). Scripts such as deploy/smoke.sh are built on them.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context, bail, ensure};
use serde_json::json;
use skysep_node::identity::Identity;
use skysep_node::tls::Transport;
use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;
use skysep_sim::seed;

use crate::cli::{JournalCheckArgs, StatusArgs};

/// Records of one journal, by phase.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct JournalCount {
    /// Training episodes recorded.
    pub train: u64,
    /// Evaluation episodes recorded.
    pub eval: u64,
}

/// Checks a journal's text (`episodes.jsonl`): every line a record of a campaign index below
/// its phase's target, with the seed the campaign derives for it, of at least one step, and
/// none twice; then that both phases are complete. `name` labels errors.
pub fn check_journal(
    text: &str,
    name: &str,
    campaign_seed: u64,
    episodes: u64,
    eval_episodes: u64,
) -> anyhow::Result<JournalCount> {
    let mut train = BTreeSet::new();
    let mut eval = BTreeSet::new();
    for (n, line) in text.lines().enumerate() {
        let at = || format!("{name}:{}", n + 1);
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{}: not a record", at()))?;
        let idx = v["record"]["episode"]
            .as_u64()
            .with_context(|| format!("{}: record.episode", at()))?;
        let sd = v["record"]["seed"]
            .as_u64()
            .with_context(|| format!("{}: record.seed", at()))?;
        let steps = v["record"]["steps"].as_u64().unwrap_or(0);
        ensure!(steps > 0, "{}: an episode of 0 steps", at());
        let (set, want, target) = match v["phase"].as_str() {
            Some("train") => (
                &mut train,
                seed::train_episode(campaign_seed, idx),
                episodes,
            ),
            Some("eval") => (
                &mut eval,
                seed::eval_episode(campaign_seed, idx),
                eval_episodes,
            ),
            p => bail!("{}: phase {p:?}", at()),
        };
        ensure!(idx < target, "{}: index {idx} ≥ target {target}", at());
        ensure!(
            sd == want,
            "{}: seed {sd} is not episode {idx}'s ({want})",
            at()
        );
        ensure!(set.insert(idx), "{}: episode {idx} recorded twice", at());
    }
    let c = JournalCount {
        train: train.len() as u64,
        eval: eval.len() as u64,
    };
    ensure!(
        c.train == episodes && c.eval == eval_episodes,
        "{name} has {} + {} episodes, want {episodes} + {eval_episodes}",
        c.train,
        c.eval
    );
    Ok(c)
}

/// `skysep journal check`.
pub fn run_journal_check(a: JournalCheckArgs) -> anyhow::Result<()> {
    let text = if a.journal == Path::new("-") {
        std::io::read_to_string(std::io::stdin()).context("read the journal from stdin")?
    } else {
        std::fs::read_to_string(&a.journal).with_context(|| a.journal.display().to_string())?
    };
    let name = a.journal.display().to_string();
    let c = check_journal(&text, &name, a.seed, a.episodes, a.eval_episodes)?;
    print_line(&json!({"journal": name, "train": c.train, "eval": c.eval, "exact": true}))
}

/// `skysep status`: one JSON object on stdout.
pub fn run_status(a: StatusArgs) -> anyhow::Result<()> {
    let transport = Transport::for_role(a.tls_dir.as_deref(), a.insecure, "an operator", |i| {
        matches!(i, Identity::Operator { .. })
    })
    .map_err(|e| anyhow::anyhow!("--tls-dir: {e}"))?;
    let mut learners = Vec::new();
    for l in &a.learner {
        let (fleet, url) = l
            .split_once('=')
            .with_context(|| format!("--learner `{l}`: expected FLEET=URL"))?;
        skysep_node::identity::check_name("company", fleet)
            .map_err(|e| anyhow::anyhow!("--learner `{l}`: {e}"))?;
        learners.push((fleet.to_string(), url.to_string()));
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let timeout = Duration::from_secs_f64(a.timeout_s.max(0.1));
    let out = rt.block_on(async {
        let mut out = serde_json::Map::new();
        if let Some(url) = &a.coordinator {
            let ch = transport
                .channel(url, &Identity::Coordinator)
                .map_err(|e| anyhow::anyhow!("--coordinator `{url}`: {e}"))?;
            let mut req = tonic::Request::new(v1::StatusRequest {});
            req.set_timeout(timeout);
            let s = CoordinatorClient::new(ch)
                .status(req)
                .await
                .map_err(|e| anyhow::anyhow!("coordinator {url}: {}", e.message()))?
                .into_inner();
            out.insert("coordinator".into(), coordinator_json(&s));
        }
        let mut ls = serde_json::Map::new();
        for (fleet, url) in &learners {
            let ch = transport
                .channel(url, &Identity::learner(fleet))
                .map_err(|e| anyhow::anyhow!("--learner {fleet}={url}: {e}"))?;
            let mut req = tonic::Request::new(v1::InfoRequest {});
            req.set_timeout(timeout);
            let i = LearnerClient::new(ch)
                .info(req)
                .await
                .map_err(|e| anyhow::anyhow!("learner {fleet} at {url}: {}", e.message()))?
                .into_inner();
            ls.insert(fleet.clone(), learner_json(&i));
        }
        if !ls.is_empty() {
            out.insert("learners".into(), ls.into());
        }
        anyhow::Ok(out)
    })?;
    print_line(&serde_json::Value::Object(out))
}

/// One JSON line on stdout; a closed pipe (`| head`) is an error, not a panic.
fn print_line(v: &serde_json::Value) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{v}").context("write to stdout")?;
    Ok(())
}

fn coordinator_json(s: &v1::CoordinatorStatus) -> serde_json::Value {
    json!({
        "episodes_done": s.episodes_done,
        "episodes_target": s.episodes_target,
        "episodes_lost": s.episodes_lost,
        "actors": s.actors,
        "finished": s.finished,
        "learners": s.learners.iter().map(|l| json!({
            "fleet": l.fleet,
            "address": l.address,
            "generation": l.generation,
            "weights_version": l.weights_version,
        })).collect::<Vec<_>>(),
    })
}

fn learner_json(i: &v1::LearnerInfo) -> serde_json::Value {
    json!({
        "fleet": i.fleet,
        "policy": i.policy,
        "version": i.version,
        "device": i.device,
        "hidden": i.hidden,
        "max_policy_lag": i.max_policy_lag,
        "episodes_accepted": i.episodes_accepted,
        "episodes_stale": i.episodes_stale,
        "episodes_rejected": i.episodes_rejected,
        "transitions_accepted": i.transitions_accepted,
        "queued": i.queued,
        "updates_skipped": i.updates_skipped,
        "weights_private": i.weights_private,
        "act_decisions": i.act_decisions,
        "act_requests": i.act_requests,
        "act_forwards": i.act_forwards,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(phase: &str, idx: u64, sd: u64, steps: u64) -> String {
        format!(r#"{{"phase":"{phase}","record":{{"episode":{idx},"seed":{sd},"steps":{steps}}}}}"#)
    }

    fn exact(seed_: u64) -> Vec<String> {
        let mut v: Vec<String> = (0..3)
            .map(|i| line("train", i, seed::train_episode(seed_, i), 10))
            .collect();
        v.push(line("eval", 0, seed::eval_episode(seed_, 0), 10));
        v
    }

    #[test]
    fn a_journal_with_exactly_the_campaign_passes() {
        let c = check_journal(&exact(7).join("\n"), "j", 7, 3, 1).unwrap();
        assert_eq!(c, JournalCount { train: 3, eval: 1 });
    }

    #[test]
    fn a_duplicate_a_missing_episode_or_a_wrong_seed_fails_naming_the_line() {
        let mut dup = exact(7);
        dup.push(dup[1].clone());
        let e = check_journal(&dup.join("\n"), "j", 7, 3, 1).unwrap_err();
        assert!(
            e.to_string().contains("j:5: episode 1 recorded twice"),
            "{e}"
        );
        let short = exact(7)[1..].join("\n");
        let e = check_journal(&short, "j", 7, 3, 1).unwrap_err();
        assert!(e.to_string().contains("has 2 + 1 episodes"), "{e}");
        let e = check_journal(&exact(8).join("\n"), "j", 7, 3, 1).unwrap_err();
        assert!(e.to_string().contains("j:1: seed"), "{e}");
    }
}
