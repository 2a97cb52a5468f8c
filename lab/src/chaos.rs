//! `skysep chaos`: a campaign of the real binaries (a coordinator, two learners, two actors,
//! each its own process on 127.0.0.1) run through a seeded schedule of faults — `kill -9`
//! and restart of actors, a learner and the coordinator, a swap of fleet B's learner with the
//! old one left running, and one push of an extreme episode — then checked: exactly the
//! target episodes, each a real episode of the campaign, no NaN weights, within a deadline
//! (docs/service.md#the-chaos-test).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail, ensure};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use skysep_node::identity::Identity;
use skysep_node::tls::{TlsFiles, Transport};
use skysep_proto::convert;
use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;
use skysep_sim::policy::Ppoa2cWeights;
use skysep_sim::seed;
use skysep_sim::trajectory::Transitions;

/// `skysep chaos`: the defaults are the short form CI runs; `--long` the one run by hand.
#[derive(clap::Args, Debug, Clone)]
pub struct ChaosArgs {
    /// Seed of the fault schedule and of the campaign.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training episodes of the campaign.
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// Evaluation episodes of the campaign.
    #[arg(long, default_value_t = 20)]
    pub eval_episodes: u64,
    /// kill -9 and restart of an actor, this many times.
    #[arg(long, default_value_t = 2)]
    pub actor_kills: u32,
    /// kill -9 and restart of fleet A's learner (from its checkpoint), this many times.
    #[arg(long, default_value_t = 1)]
    pub learner_kills: u32,
    /// kill -9 and restart of the coordinator (same port and journal), this many times.
    #[arg(long, default_value_t = 2)]
    pub coordinator_kills: u32,
    /// Swap fleet B's learner (the old one left running).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub swap: bool,
    /// Give up (and fail) after this many seconds.
    #[arg(long, default_value_t = 600)]
    pub timeout_s: u64,
    /// Directory for logs, journal, checkpoints and summary.json (default runs/chaos/seed-N).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The long form: 3,000 + 100 episodes, 6 actor, 3 learner and 6 coordinator kills, a
    /// 30-minute limit (in place of those flags).
    #[arg(long)]
    pub long: bool,
    /// Every process over mutual TLS with its own identity (certificates made in OUT/pki):
    /// restarts then also change the coordinator's ticket key and the learner's generation.
    #[arg(long)]
    pub tls: bool,
    /// PPO settings (TOML) for every learner, e.g. one update per several episodes
    /// (`batch_episodes`), so that a kill lands mid-batch.
    #[arg(long, value_name = "FILE")]
    pub ppo: Option<PathBuf>,
}

impl ChaosArgs {
    /// The long form's settings.
    pub fn long_form(mut self) -> Self {
        self.episodes = 3000;
        self.eval_episodes = 100;
        self.actor_kills = 6;
        self.learner_kills = 3;
        self.coordinator_kills = 6;
        self.timeout_s = 1800;
        self
    }
}

/// One fault of the schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
enum Fault {
    /// kill -9 actor `i`, restart it under the same id.
    KillActor(usize),
    /// kill -9 fleet A's learner, restart it from its checkpoint on the same port.
    KillLearner,
    /// kill -9 the coordinator, restart it on the same port and journal.
    KillCoordinator,
    /// Start a second learner for fleet B; the first keeps running.
    SwapLearner,
    /// Push fleet A's learner one episode whose rewards are 3e38.
    ExtremePush,
}

/// What one run did and how it ended; written as `summary.json`.
#[derive(Debug, Default, Serialize)]
pub struct Summary {
    seed: u64,
    episodes: u64,
    eval_episodes: u64,
    actor_kills: u32,
    learner_kills: u32,
    coordinator_kills: u32,
    swaps: u32,
    extreme_pushes: u32,
    /// The status the extreme push got.
    extreme_push_status: String,
    /// Journal records at the end (train, eval).
    records_train: u64,
    records_eval: u64,
    /// Episodes lost (with a killed actor, a failed push or a lease) and re-run, summed over
    /// the coordinator's lives.
    episodes_lost: u64,
    /// Seconds from start to the last check.
    wall_s: f64,
    /// Each learner still up at the end: fleet, address, version, updates skipped.
    learners: Vec<(String, String, u64, u64)>,
    /// Episodes per update (`batch_episodes`) in fleet A's last checkpoint: what `--ppo`
    /// set, read back from what the restarted learner wrote.
    batch_episodes_a: usize,
}

/// A child process of the run, killed when dropped.
pub(crate) struct Proc {
    pub(crate) child: Child,
    pub(crate) grpc: String,
}

impl Proc {
    /// Starts `bin` with `args`, its log in `log`; with `addr`, reads the address line.
    pub(crate) fn start(
        bin: &Path,
        args: &[String],
        log: &Path,
        addr: bool,
    ) -> anyhow::Result<Proc> {
        let logf = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("open {}", log.display()))?;
        let mut child = Command::new(bin)
            .args(args)
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or("info".into()),
            )
            .stdout(if addr { Stdio::piped() } else { Stdio::null() })
            .stderr(logf)
            .spawn()
            .with_context(|| format!("start {}", bin.display()))?;
        let mut grpc = String::new();
        if addr {
            let out = child.stdout.take().context("stdout")?;
            let mut line = String::new();
            BufReader::new(out).read_line(&mut line)?;
            let v: serde_json::Value = serde_json::from_str(line.trim()).with_context(|| {
                format!("{}: no address line (see {})", bin.display(), log.display())
            })?;
            grpc = format!("http://{}", v["grpc"].as_str().unwrap_or_default());
        }
        Ok(Proc { child, grpc })
    }

    fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// The exit status if it has exited.
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// The run's processes and how to (re)start each.
struct Cluster {
    dir: PathBuf,
    /// The identities' directories under mutual TLS (`--tls`); plaintext without.
    pki: Option<PathBuf>,
    bins: PathBuf,
    port: u16,
    /// A's learner comes back on the same port, as under compose: a restart in place.
    port_a: u16,
    /// `--ppo`, absolute, for every learner.
    ppo: Option<PathBuf>,
    coordinator: Option<Proc>,
    learner_a: Option<Proc>,
    learner_b: Option<Proc>,
    learner_b2: Option<Proc>,
    actors: Vec<Option<Proc>>,
}

impl Cluster {
    fn bin(&self, name: &str) -> PathBuf {
        self.bins.join(name)
    }

    /// The flags that give a process identity `id`: its TLS directory, or `--insecure`.
    fn sec_flags(&self, id: &Identity) -> Vec<String> {
        match &self.pki {
            None => vec!["--insecure".into()],
            Some(d) => vec![
                "--tls-dir".into(),
                d.join(id.dir_name()).display().to_string(),
            ],
        }
    }

    /// The harness's own transport as `id`.
    fn transport(&self, id: &Identity) -> anyhow::Result<Transport> {
        Ok(match &self.pki {
            None => Transport::Insecure,
            Some(d) => Transport::Tls(std::sync::Arc::new(TlsFiles::load(&d.join(id.dir_name()))?)),
        })
    }

    fn coord_url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn start_coordinator(&mut self) -> anyhow::Result<()> {
        let args = [
            "--campaign".into(),
            self.dir.join("campaign.toml").display().to_string(),
            "--listen".into(),
            format!("127.0.0.1:{}", self.port),
            "--out".into(),
            self.dir.join("out").display().to_string(),
            "--session-timeout-s".into(),
            "5".into(),
        ];
        let args = [&args[..], &self.sec_flags(&Identity::Coordinator)].concat();
        let log = self.dir.join("coordinator.log");
        self.coordinator = Some(Proc::start(
            &self.bin("skysep-coordinator"),
            &args,
            &log,
            true,
        )?);
        Ok(())
    }

    /// Starts a learner on `port` (0: any free one).
    fn start_learner(
        &self,
        fleet: &str,
        config: &str,
        tag: &str,
        port: u16,
    ) -> anyhow::Result<Proc> {
        let args = [
            "--fleet".into(),
            fleet.into(),
            "--config".into(),
            config.into(),
            "--listen".into(),
            format!("127.0.0.1:{port}"),
            "--coordinator".into(),
            self.coord_url(),
            "--device".into(),
            "cpu".into(),
            "--threads".into(),
            "1".into(),
            "--checkpoint".into(),
            self.dir
                .join(format!("{tag}.safetensors"))
                .display()
                .to_string(),
            "--checkpoint-every".into(),
            "5".into(),
        ];
        let ppo: Vec<String> = match &self.ppo {
            Some(p) => vec!["--ppo".into(), p.display().to_string()],
            None => Vec::new(),
        };
        let args = [&args[..], &ppo, &self.sec_flags(&Identity::learner(fleet))].concat();
        Proc::start(
            &self.bin("skysep-learner"),
            &args,
            &self.dir.join(format!("{tag}.log")),
            true,
        )
    }

    fn start_actor(&mut self, i: usize) -> anyhow::Result<()> {
        let args = [
            "--coordinator".into(),
            self.coord_url(),
            "--id".into(),
            format!("a{i}"),
            "--slots".into(),
            "2".into(),
        ];
        let args = [
            &args[..],
            &self.sec_flags(&Identity::actor(&format!("a{i}"))),
        ]
        .concat();
        let log = self.dir.join(format!("a{i}.log"));
        self.actors[i] = Some(Proc::start(&self.bin("skysep-actor"), &args, &log, false)?);
        Ok(())
    }

    /// A process that died without being killed by the schedule ends the run.
    fn check_alive(&mut self) -> anyhow::Result<()> {
        let mut procs: Vec<(String, &mut Option<Proc>)> = vec![
            ("learner A".into(), &mut self.learner_a),
            ("learner B".into(), &mut self.learner_b),
            ("learner B2".into(), &mut self.learner_b2),
        ];
        for (i, a) in self.actors.iter_mut().enumerate() {
            procs.push((format!("actor a{i}"), a));
        }
        for (name, p) in procs {
            // An actor exits 0 once told the campaign is finished; anything else is a failure.
            if let Some(p) = p
                && let Some(st) = p.exited()
                && !(st.success() && name.starts_with("actor"))
            {
                bail!(
                    "{name} exited by itself ({st}); see its log in {}",
                    self.dir.display()
                );
            }
        }
        Ok(())
    }
}

/// Runs the chaos test; an error says which check failed.
pub fn run(args: ChaosArgs) -> anyhow::Result<()> {
    let args = if args.long { args.long_form() } else { args };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let summary = rt.block_on(campaign(&args))?;
    let dir = out_dir(&args);
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    println!("{}", serde_json::to_string(&summary)?);
    eprintln!(
        "chaos seed {}: {} + {} episodes exactly, {} lost and re-run; kills: {} actor, {} learner, \
         {} coordinator; {} swap; extreme push: {}; {:.1} s ({})",
        summary.seed,
        summary.records_train,
        summary.records_eval,
        summary.episodes_lost,
        summary.actor_kills,
        summary.learner_kills,
        summary.coordinator_kills,
        summary.swaps,
        summary.extreme_push_status,
        summary.wall_s,
        dir.display()
    );
    Ok(())
}

fn out_dir(args: &ChaosArgs) -> PathBuf {
    args.out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/chaos/seed-{}", args.seed)))
}

/// The schedule: each fault at a training-episode count drawn from the seed.
fn schedule(args: &ChaosArgs) -> Vec<(u64, Fault)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed::derive(args.seed, 0xC4A05));
    let mut faults = Vec::new();
    for k in 0..args.actor_kills {
        faults.push(Fault::KillActor(k as usize % 2));
    }
    faults.extend(std::iter::repeat_n(
        Fault::KillLearner,
        args.learner_kills as usize,
    ));
    faults.extend(std::iter::repeat_n(
        Fault::KillCoordinator,
        args.coordinator_kills as usize,
    ));
    if args.swap {
        faults.push(Fault::SwapLearner);
    }
    faults.push(Fault::ExtremePush);
    faults.shuffle(&mut rng);
    let (lo, hi) = (args.episodes / 20, args.episodes * 17 / 20);
    let mut at: Vec<u64> = faults
        .iter()
        .map(|_| rng.random_range(lo..=hi.max(lo)))
        .collect();
    at.sort_unstable();
    at.into_iter().zip(faults).collect()
}

/// The platform operator the harness acts as.
fn ops() -> Identity {
    Identity::Operator {
        company: None,
        name: "ops".into(),
    }
}

/// Company `fleet`'s operator.
fn company_ops(fleet: &str) -> Identity {
    Identity::Operator {
        company: Some(fleet.into()),
        name: "ops".into(),
    }
}

async fn coordinator_status(t: &Transport, url: &str) -> Option<v1::CoordinatorStatus> {
    let ch = t.channel(url, &Identity::Coordinator).ok()?;
    let mut c = CoordinatorClient::new(ch);
    let mut req = tonic::Request::new(v1::StatusRequest {});
    req.set_timeout(Duration::from_secs(2));
    c.status(req).await.ok().map(|r| r.into_inner())
}

fn learner_client(
    t: &Transport,
    url: &str,
    fleet: &str,
) -> anyhow::Result<LearnerClient<tonic::transport::Channel>> {
    Ok(
        LearnerClient::new(t.channel(url, &Identity::learner(fleet))?)
            .max_decoding_message_size(skysep_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(skysep_proto::MAX_MESSAGE_BYTES),
    )
}

/// Pushes learner `url` one well-formed episode of fleet A whose rewards are 3e38 (finite,
/// far outside the reward range) as `pusher`; returns the status it got. (`info` reads A's
/// version, as A's operator under TLS.)
async fn extreme_push(
    pusher: &Transport,
    info: &Transport,
    url: &str,
) -> anyhow::Result<tonic::Status> {
    let version = learner_client(info, url, "A")?
        .info(v1::InfoRequest {})
        .await?
        .into_inner()
        .version;
    let mut c = learner_client(pusher, url, "A")?;
    let mut t = Transitions::default();
    for f in 0..4u32 {
        for k in 0..20usize {
            let own = [0.5, 0.1 * f as f32, 0.0, 0.0];
            t.push(
                f,
                &own,
                &vec![[0.3, 0.2, 0.1, 0.0]; k % 3],
                1,
                -1.1,
                0.0,
                3e38,
            );
        }
    }
    let chunks = convert::chunks("A", "chaos-extreme", version, &t);
    match c.push_episode(tokio_stream::iter(chunks)).await {
        Ok(_) => bail!("learner A committed an episode with rewards of 3e38"),
        Err(st) => Ok(st),
    }
}

/// Fetches fleet `fleet`'s learner's weights (as `t`) and checks every one is finite
/// (parsing checks it).
async fn check_weights(
    t: &Transport,
    url: &str,
    fleet: &str,
) -> anyhow::Result<(String, u64, u64)> {
    let mut c = learner_client(t, url, fleet)?;
    let info = c.info(v1::InfoRequest {}).await?.into_inner();
    let w = c.get_weights(v1::GetWeightsRequest {}).await?.into_inner();
    let p = Ppoa2cWeights::from_safetensors(&w.safetensors)
        .with_context(|| format!("learner {} ({url}) weights", info.fleet))?;
    Ok((info.fleet, p.version, info.updates_skipped))
}

async fn campaign(args: &ChaosArgs) -> anyhow::Result<Summary> {
    ensure!(args.episodes >= 20, "--episodes: at least 20");
    let t0 = Instant::now();
    let dir = out_dir(args);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
    let dir = dir.canonicalize()?;
    std::fs::write(
        dir.join("campaign.toml"),
        format!(
            "episodes = {}\neval_episodes = {}\nseed = {}\nlease_s = 30\n\
             [[fleets]]\nname = \"A\"\npolicy = \"ppoa2c\"\nconfig = \"X\"\n\
             [[fleets]]\nname = \"B\"\npolicy = \"ppoa2c\"\nconfig = \"Y\"\n",
            args.episodes, args.eval_episodes, args.seed
        ),
    )?;
    let bins = std::env::current_exe()?
        .parent()
        .context("executable directory")?
        .to_path_buf();
    for b in ["skysep-coordinator", "skysep-learner", "skysep-actor"] {
        ensure!(
            bins.join(b).exists(),
            "{} is missing beside skysep: build every binary (`cargo build --release --workspace --bins`, as ./run.sh does)",
            bins.join(b).display()
        );
    }
    let free = || -> anyhow::Result<u16> {
        Ok(std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port())
    };
    let (port, port_a) = (free()?, free()?);
    let pki = if args.tls {
        let p = dir.join("pki");
        skysep_node::pki::dev(
            &p,
            &["A".into(), "B".into()],
            &["a0".into(), "a1".into()],
            1,
        )?;
        Some(p)
    } else {
        None
    };
    // Checked here, before any process starts, so a bad file is one error naming the flag.
    crate::load::load_toml::<skysep_learner::PpoConfig>(&args.ppo, "--ppo")?
        .validate()
        .map_err(|e| anyhow::anyhow!("--ppo: {e}"))?;
    let ppo = args.ppo.as_ref().map(|p| p.canonicalize()).transpose()?;
    let mut c = Cluster {
        dir: dir.clone(),
        pki,
        bins,
        port,
        port_a,
        ppo,
        coordinator: None,
        learner_a: None,
        learner_b: None,
        learner_b2: None,
        actors: vec![None, None],
    };
    c.start_coordinator()?;
    c.learner_a = Some(c.start_learner("A", "X", "learner-a", port_a)?);
    c.learner_b = Some(c.start_learner("B", "Y", "learner-b", 0)?);
    for i in 0..2 {
        c.start_actor(i)?;
    }
    let plan = schedule(args);
    tracing::info!(?plan, "chaos schedule (training episodes done → fault)");
    let mut rng = ChaCha8Rng::seed_from_u64(seed::derive(args.seed, 0xDE1A7));
    let mut s = Summary {
        seed: args.seed,
        episodes: args.episodes,
        eval_episodes: args.eval_episodes,
        ..Summary::default()
    };
    let deadline = t0 + Duration::from_secs(args.timeout_s);
    let mut next = 0usize;
    let mut last_log = Instant::now();
    let mut lost_this_life = 0u64;
    let mut done = 0u64;
    loop {
        if Instant::now() > deadline {
            bail!(
                "campaign not finished within {} s: {done}/{} training episodes done, {} of {} faults run (logs in {})",
                args.timeout_s,
                args.episodes,
                next,
                plan.len(),
                dir.display()
            );
        }
        c.check_alive()?;
        if let Some(p) = c.coordinator.as_mut()
            && let Some(st) = p.exited()
        {
            ensure!(
                st.success(),
                "the coordinator failed ({st}); see {}",
                dir.join("coordinator.log").display()
            );
            break;
        }
        if let Some(st) = coordinator_status(&c.transport(&ops())?, &c.coord_url()).await {
            done = st.episodes_done.min(args.episodes);
            lost_this_life = st.episodes_lost;
        }
        if last_log.elapsed() > Duration::from_secs(5) {
            tracing::info!(
                done,
                target = args.episodes,
                faults = next,
                of = plan.len(),
                "chaos"
            );
            last_log = Instant::now();
        }
        if next < plan.len() && done >= plan[next].0 {
            let fault = plan[next].1;
            next += 1;
            let pause = Duration::from_millis(rng.random_range(100..1500));
            tracing::info!(?fault, done, "chaos: fault");
            match fault {
                Fault::KillActor(i) => {
                    if let Some(mut p) = c.actors[i].take() {
                        p.kill9();
                    }
                    tokio::time::sleep(pause).await;
                    c.start_actor(i)?;
                    s.actor_kills += 1;
                }
                Fault::KillLearner => {
                    if let Some(mut p) = c.learner_a.take() {
                        p.kill9();
                    }
                    tokio::time::sleep(pause).await;
                    c.learner_a = Some(c.start_learner("A", "X", "learner-a", c.port_a)?);
                    s.learner_kills += 1;
                }
                Fault::KillCoordinator => {
                    if let Some(mut p) = c.coordinator.take() {
                        p.kill9();
                    }
                    s.episodes_lost += lost_this_life;
                    lost_this_life = 0;
                    tokio::time::sleep(pause).await;
                    c.start_coordinator()?;
                    s.coordinator_kills += 1;
                }
                Fault::SwapLearner => {
                    c.learner_b2 = Some(c.start_learner("B", "Y", "learner-b2", 0)?);
                    s.swaps += 1;
                }
                Fault::ExtremePush => {
                    let url = c
                        .learner_a
                        .as_ref()
                        .map(|p| p.grpc.clone())
                        .unwrap_or_default();
                    let pusher = c.transport(&Identity::actor("a0"))?;
                    let st = extreme_push(&pusher, &c.transport(&company_ops("A"))?, &url).await?;
                    // Plaintext: the range check refuses it. TLS: it has no ticket, so it is
                    // refused before a value is read.
                    let want = if c.pki.is_some() {
                        tonic::Code::PermissionDenied
                    } else {
                        tonic::Code::InvalidArgument
                    };
                    ensure!(
                        st.code() == want,
                        "the extreme episode got {:?} ({}), not {want:?}",
                        st.code(),
                        st.message()
                    );
                    s.extreme_push_status = format!("{:?}: {}", st.code(), st.message());
                    s.extreme_pushes += 1;
                }
            }
            continue;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    s.episodes_lost += lost_this_life;
    ensure!(
        next == plan.len(),
        "the campaign ended with {} of {} faults run: lower the fault window or raise --episodes",
        next,
        plan.len()
    );
    verify_journal(&dir, args, &mut s)?;
    for (f, p) in [
        ("A", &c.learner_a),
        ("B", &c.learner_b),
        ("B", &c.learner_b2),
    ] {
        let Some(p) = p else { continue };
        let t = c.transport(&company_ops(f))?;
        let (fleet, version, skipped) = check_weights(&t, &p.grpc, f).await?;
        s.learners.push((fleet, p.grpc.clone(), version, skipped));
    }
    let ckpt = dir.join("learner-a.safetensors");
    let (t, _) = skysep_learner::checkpoint::load(&ckpt, tch::Device::Cpu)
        .with_context(|| format!("fleet A's checkpoint {}", ckpt.display()))?;
    s.batch_episodes_a = t.cfg.batch_episodes;
    s.wall_s = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// The journal holds exactly the target ([`crate::journal_check::check_journal`]).
fn verify_journal(dir: &Path, args: &ChaosArgs, s: &mut Summary) -> anyhow::Result<()> {
    let path = dir.join("out/episodes.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
    let c = crate::journal_check::check_journal(
        &text,
        &path.display().to_string(),
        args.seed,
        args.episodes,
        args.eval_episodes,
    );
    // The counts go into the summary also when the check fails.
    let (train, eval) = count_records(&text);
    s.records_train = train;
    s.records_eval = eval;
    c.map(|_| ())
}

/// Train and eval records in a journal's text, unchecked.
fn count_records(text: &str) -> (u64, u64) {
    let (mut t, mut e) = (0, 0);
    for l in text.lines() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap_or_default();
        match v["phase"].as_str() {
            Some("train") => t += 1,
            Some("eval") => e += 1,
            _ => {}
        }
    }
    (t, e)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(seed: u64) -> ChaosArgs {
        ChaosArgs {
            seed,
            episodes: 200,
            eval_episodes: 10,
            actor_kills: 2,
            learner_kills: 1,
            coordinator_kills: 2,
            swap: true,
            timeout_s: 600,
            out: None,
            long: false,
            tls: false,
            ppo: None,
        }
    }

    #[test]
    fn the_schedule_is_seeded_complete_and_inside_the_fault_window() {
        let a = schedule(&args(3));
        assert_eq!(a, schedule(&args(3)), "same seed, same schedule");
        assert_ne!(a, schedule(&args(4)), "another seed, another schedule");
        assert_eq!(a.len(), 2 + 1 + 2 + 1 + 1);
        assert!(a.windows(2).all(|w| w[0].0 <= w[1].0), "in order: {a:?}");
        assert!(a.iter().all(|(at, _)| (10..=170).contains(at)), "{a:?}");
        let count = |f: Fault| a.iter().filter(|(_, g)| *g == f).count();
        assert_eq!(count(Fault::KillCoordinator), 2);
        assert_eq!(count(Fault::SwapLearner), 1);
        assert_eq!(count(Fault::ExtremePush), 1);
    }
}
