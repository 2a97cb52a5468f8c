//! Operator commands for a running deployment: `skysep status` (the coordinator's campaign
//! and each learner's Info, as JSON) and `skysep journal check` (a coordinator journal holds
//! exactly its campaign's episodes). Scripts such as deploy/smoke.sh are built on them.

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use serde_json::json;
use skysep_node::identity::Identity;
use skysep_node::tls::Transport;
use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;

use skysep_lab::journal_check::check_journal;

use crate::cli::{JournalCheckArgs, StatusArgs};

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
