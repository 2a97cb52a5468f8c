//! `skysep bench flood`: a real `skysep-learner` process under a flood of never-finishing
//! pushes (docs/security.md#bounded-resources). Prints its RSS before, at the peak and after
//! the flood, how the flood was answered, and whether a real episode still lands.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use futures::StreamExt;
use skysep_proto::convert;
use skysep_proto::v1::learner_client::LearnerClient;
use skysep_sim::trajectory::Transitions;

use crate::chaos::Proc;

/// `skysep bench flood`.
#[derive(clap::Args, Debug)]
pub struct BenchFloodArgs {
    /// Never-finishing PushEpisode streams opened at once.
    #[arg(long, default_value_t = 200)]
    pub streams: u32,
    /// Transitions each stream sends (and never ends).
    #[arg(long, default_value_t = 3600)]
    pub transitions: usize,
    /// Intruders per transition.
    #[arg(long, default_value_t = 256)]
    pub intruders: usize,
}

/// Resident set of `pid` in MiB (Linux `/proc`).
fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn episode(n: usize, intruders: usize) -> Transitions {
    let mut t = Transitions::default();
    let intr = vec![[0.2, 0.1, -0.3, 0.0]; intruders];
    for k in 0..n {
        t.push(
            (k * 10 / n.max(1)) as u32,
            &[0.5, 0.1, 0.0, 0.0],
            &intr,
            (k % 3) as u8,
            -1.1,
            0.0,
            -0.01,
        );
    }
    t
}

/// Runs the flood against a fresh learner process (plaintext, default limits).
pub fn run(a: BenchFloodArgs) -> anyhow::Result<()> {
    let bin = std::env::current_exe()?.with_file_name("skysep-learner");
    anyhow::ensure!(
        bin.exists(),
        "{} not found: build the workspace's binaries",
        bin.display()
    );
    let dir = std::env::temp_dir().join(format!("skysep-bench-flood-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let args: Vec<String> = [
        "--fleet",
        "A",
        "--listen",
        "127.0.0.1:0",
        "--device",
        "cpu",
        "--threads",
        "1",
        "--insecure",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let learner = Proc::start(&bin, &args, &dir.join("learner.log"), true)?;
    let pid = learner.child.id();
    let addr = learner.grpc.clone();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let before = rss_mib(pid);
        let mut chunks = convert::chunks("A", "flood", 0, &episode(a.transitions, a.intruders));
        if let Some(c) = chunks.last_mut() {
            c.last = false;
        }
        let chunks = Arc::new(chunks);
        let mib: f64 = chunks
            .iter()
            .map(|c| prost::Message::encoded_len(c) as f64)
            .sum::<f64>()
            / 1048576.0;
        println!(
            "flood: {} streams, each {} transitions x {} intruders ({mib:.1} MiB) and never the last chunk; learner RSS before {before:.0} MiB",
            a.streams, a.transitions, a.intruders
        );
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        for s in 0..a.streams {
            let chunks = Arc::clone(&chunks);
            let addr = addr.clone();
            tasks.push(tokio::spawn(async move {
                let ch = skysep_node::client::channel(&addr)?;
                let mut c = LearnerClient::new(ch).max_encoding_message_size(64 << 20);
                let n = chunks.len();
                let id = format!("flood-{s}");
                // Cloned lazily as the transport pulls them, then the stream hangs.
                let body = futures::stream::iter(0..n)
                    .map(move |i| {
                        let mut c = chunks[i].clone();
                        c.episode_id = id.clone();
                        c
                    })
                    .chain(futures::stream::pending());
                let r = c.push_episode(body).await;
                anyhow::Ok(r.map(|_| ()).map_err(|e| e.code()))
            }));
        }
        let mut peak = before;
        while tasks.iter().any(|t| !t.is_finished()) && t0.elapsed() < Duration::from_secs(120) {
            peak = peak.max(rss_mib(pid));
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let mut codes: std::collections::BTreeMap<String, u32> = Default::default();
        for t in tasks {
            let k = match t.await? {
                Ok(Ok(())) => "committed".to_string(),
                Ok(Err(code)) => format!("{code:?}"),
                Err(e) => format!("client error: {e}"),
            };
            *codes.entry(k).or_default() += 1;
        }
        let answered = t0.elapsed().as_secs_f64();
        tokio::time::sleep(Duration::from_secs(1)).await;
        let after = rss_mib(pid);
        let mut c = LearnerClient::new(skysep_node::client::channel(&addr)?);
        let real = c
            .push_episode(tokio_stream::iter(convert::chunks("A", "real", 0, &episode(400, 2))))
            .await
            .map(|r| r.into_inner().transitions)
            .context("a real push after the flood")?;
        println!(
            "flood: every stream answered within {answered:.1} s: {codes:?}; learner RSS peak {peak:.0} MiB, after {after:.0} MiB; a real episode then committed {real} transitions"
        );
        anyhow::Ok(())
    })?;
    drop(learner);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
