//! Starting the real skysep binaries on 127.0.0.1 with ephemeral ports, and talking to them.

#![allow(dead_code, clippy::unwrap_used)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;
use tonic::transport::Channel;

/// A binary of the workspace, built by `cargo test --workspace` next to this test.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().and_then(Path::parent).unwrap();
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is missing: run the tests with `cargo test --workspace` (./test.sh), which builds it",
        p.display()
    );
    p
}

/// Runs the umbrella `skysep` binary to completion, with warnings-only logs.
pub fn skysep(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_skysep"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run skysep")
}

/// A development PKI under `dir/pki` (`skysep pki dev`) for `companies` and `actors`
/// (comma-separated); returns its directory.
pub fn pki_dev(dir: &Path, companies: &str, actors: &str) -> PathBuf {
    let pki = dir.join("pki");
    let out = pki.display().to_string();
    let o = skysep(&[
        "pki",
        "dev",
        "--out",
        &out,
        "--companies",
        companies,
        "--actors",
        actors,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    pki
}

/// A fresh temp directory.
pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("skysep-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A running process, killed when dropped.
pub struct Proc {
    pub child: Child,
    pub grpc: String,
    pub metrics: String,
    /// The coordinator's dashboard listener (`--dashboard-listen`), if any.
    pub dashboard: String,
    /// The learner's plaintext health listener (`--health-listen`), if any.
    pub health: String,
    pub log: PathBuf,
}

impl Proc {
    /// Starts `name` with `args`, logging to `dir/<tag>.log`; waits for its address line
    /// when `wait_addr`.
    pub fn start(name: &str, args: &[String], dir: &Path, tag: &str, wait_addr: bool) -> Proc {
        let log = dir.join(format!("{tag}.log"));
        let mut cmd = Command::new(bin(name));
        // Plaintext unless the test gives certificates (the binaries refuse to guess).
        if !args.iter().any(|a| a == "--tls-dir") {
            cmd.env("SKYSEP_INSECURE", "true");
        }
        let mut child = cmd
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let mut grpc = String::new();
        let mut metrics = String::new();
        let mut dashboard = String::new();
        let mut health = String::new();
        if wait_addr {
            let out = child.stdout.take().unwrap();
            let mut line = String::new();
            BufReader::new(out).read_line(&mut line).unwrap();
            let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap_or_else(|e| {
                panic!(
                    "{tag}: bad address line {line:?}: {e}; log: {}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            });
            // Actors bind no gRPC listener, so their line has no "grpc".
            grpc = v["grpc"]
                .as_str()
                .map(|g| format!("http://{g}"))
                .unwrap_or_default();
            metrics = v["metrics"].as_str().unwrap_or_default().to_string();
            dashboard = v["dashboard"].as_str().unwrap_or_default().to_string();
            health = v["health"].as_str().unwrap_or_default().to_string();
        }
        Proc {
            child,
            grpc,
            metrics,
            dashboard,
            health,
            log,
        }
    }

    /// kill -9.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then wait for the exit.
    pub fn term(&mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        self.child.wait().unwrap()
    }

    /// Waits for the process to exit by itself, at most `t`.
    pub fn wait_exit(&mut self, t: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + t;
        while Instant::now() < end {
            if let Some(s) = self.child.try_wait().unwrap() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A campaign file with two companies.
pub fn campaign(dir: &Path, episodes: u64, eval: u64, a: &str, b: &str) -> PathBuf {
    let p = dir.join("campaign.toml");
    let (ka, ca) = a.split_once(':').unwrap();
    let (kb, cb) = b.split_once(':').unwrap();
    std::fs::write(
        &p,
        format!(
            "episodes = {episodes}\neval_episodes = {eval}\nseed = 1\n\
             [[fleets]]\nname = \"A\"\npolicy = \"{ka}\"\nconfig = \"{ca}\"\n\
             [[fleets]]\nname = \"B\"\npolicy = \"{kb}\"\nconfig = \"{cb}\"\n"
        ),
    )
    .unwrap();
    p
}

pub fn s(x: &str) -> String {
    x.to_string()
}

/// Starts a coordinator for `exp` writing into `dir/out`, on `listen`.
pub fn coordinator(dir: &Path, exp: &Path, listen: &str, extra: &[&str]) -> Proc {
    let mut args = vec![
        s("--campaign"),
        exp.display().to_string(),
        s("--listen"),
        s(listen),
        s("--out"),
        dir.join("out").display().to_string(),
    ];
    args.extend(extra.iter().map(|x| s(x)));
    Proc::start("skysep-coordinator", &args, dir, "coordinator", true)
}

/// Starts fleet `fleet`'s learner registering with `coord`.
pub fn learner(dir: &Path, tag: &str, fleet: &str, coord: Option<&str>, extra: &[&str]) -> Proc {
    let mut args = vec![
        s("--fleet"),
        s(fleet),
        s("--listen"),
        s("127.0.0.1:0"),
        s("--device"),
        s("cpu"),
        s("--threads"),
        s("1"),
    ];
    if let Some(c) = coord {
        args.extend([s("--coordinator"), s(c)]);
    }
    args.extend(extra.iter().map(|x| s(x)));
    Proc::start("skysep-learner", &args, dir, tag, true)
}

/// Starts an actor.
pub fn actor(dir: &Path, tag: &str, coord: &str, slots: u32) -> Proc {
    let args = vec![
        s("--coordinator"),
        s(coord),
        s("--id"),
        s(tag),
        s("--slots"),
        slots.to_string(),
    ];
    Proc::start("skysep-actor", &args, dir, tag, false)
}

pub async fn coord_client(addr: &str) -> CoordinatorClient<Channel> {
    CoordinatorClient::new(skysep_node::client::channel(addr).unwrap())
}

pub async fn learner_client(addr: &str) -> LearnerClient<Channel> {
    LearnerClient::new(skysep_node::client::channel(addr).unwrap())
        .max_encoding_message_size(64 * 1024 * 1024)
}

pub async fn status(addr: &str) -> Option<v1::CoordinatorStatus> {
    coord_client(addr)
        .await
        .status(v1::StatusRequest {})
        .await
        .ok()
        .map(|r| r.into_inner())
}

pub async fn info(addr: &str) -> v1::LearnerInfo {
    learner_client(addr)
        .await
        .info(v1::InfoRequest {})
        .await
        .unwrap()
        .into_inner()
}

/// Polls `f` every 50 ms until it is true, at most `t`; panics with `what` otherwise.
pub async fn until<F, Fut>(t: Duration, what: &str, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let end = Instant::now() + t;
    while Instant::now() < end {
        if f().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("timed out after {t:?} waiting for: {what}");
}

/// The coordinator's finished episodes: its journal's newline-terminated lines. A coordinator
/// killed mid-write leaves a torn last line, which it cuts when it resumes
/// (`coordinator::journal`), so a reader skips it too.
pub fn finished(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("out/episodes.jsonl"))
        .unwrap_or_default()
        .split_inclusive('\n')
        .filter_map(|l| l.strip_suffix('\n'))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// A loopback port nothing listens on (bound and released), for a test that needs a
/// connection refused. A process a test starts binds port 0 instead and reports the port it
/// got (each binary's address line), so no test races another for a port.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// GET http://addr/metrics, the body as text.
pub fn scrape(addr: &str) -> String {
    http_get(addr, "/metrics").1
}

/// GET http://addr{path} (HTTP/1.1, connection closed): the status code and the body.
pub fn http_get(addr: &str, path: &str) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let (head, body) = out.split_once("\r\n\r\n").unwrap_or((&out, ""));
    let code = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (code, body.to_string())
}

/// Waits (off the async runtime) for `p` to exit by itself, at most two minutes.
pub async fn wait_exit_async(mut p: Proc) -> (Proc, Option<std::process::ExitStatus>) {
    tokio::task::spawn_blocking(move || {
        let s = p.wait_exit(Duration::from_secs(120));
        (p, s)
    })
    .await
    .unwrap()
}

/// `skysep train` (the embedded all-in-one run) in the background, killed when dropped, with
/// the addresses and the dashboard token its log names.
pub struct EmbeddedRun {
    child: Child,
    /// The dashboard's `host:port`.
    pub dashboard: String,
    /// The per-run token of the dashboard URL.
    pub token: String,
    /// The coordinator's gRPC `host:port`.
    pub coordinator: String,
    /// Each learner's fleet and gRPC `host:port`.
    pub learners: Vec<(String, String)>,
}

impl Drop for EmbeddedRun {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The value of `key=` in a tracing line.
fn log_field(line: &str, key: &str) -> Option<String> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .map(str::to_string)
}

impl EmbeddedRun {
    /// Starts a long embedded training run (`extra` appended to its flags) with a dashboard,
    /// and waits until its log has named the dashboard and both learners of the default
    /// scenario.
    pub fn start(dir: &Path, extra: &[&str]) -> Self {
        let mut child = Command::new(bin("skysep"))
            .args([
                "train",
                "--episodes",
                "100000",
                "--eval-episodes",
                "0",
                "--threads",
                "1",
            ])
            .args(extra)
            .args(["--dashboard", "127.0.0.1:0", "--out"])
            .arg(dir.join("run"))
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let mut run = Self {
            child,
            dashboard: String::new(),
            token: String::new(),
            coordinator: String::new(),
            learners: Vec::new(),
        };
        let deadline = Instant::now() + Duration::from_secs(120);
        while run.dashboard.is_empty() || run.coordinator.is_empty() || run.learners.len() < 2 {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = rx
                .recv_timeout(left)
                .expect("skysep train logs its coordinator, learners and dashboard URL");
            if let Some(url) = line.split("dashboard: http://").nth(1) {
                let url = url.split_whitespace().next().unwrap_or_default();
                let (addr, query) = url.split_once("/?token=").unwrap_or((url, ""));
                run.dashboard = addr.to_string();
                run.token = query.to_string();
            } else if line.contains("coordinator serving") {
                run.coordinator = log_field(&line, "addr").unwrap();
            } else if line.contains("learner serving") {
                run.learners.push((
                    log_field(&line, "fleet").unwrap(),
                    log_field(&line, "addr").unwrap(),
                ));
            }
        }
        // The rest of the log is drained so that the run never blocks on a full pipe.
        std::thread::spawn(move || while rx.recv().is_ok() {});
        run
    }

    /// `path` with this run's token as its query.
    pub fn with_token(&self, path: &str) -> String {
        format!("{path}?token={}", self.token)
    }
}
