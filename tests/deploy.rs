//! The deployment files, rendered and checked offline: every Kubernetes overlay through
//! `kubectl kustomize` (and against the Kubernetes API schemas with PyPI's kubernetes-validate)
//! and the compose files through `docker-compose config` (or
//! `docker compose config`, v2). Where a tool is missing a test says SKIPPED and passes, except
//! under `CI=true` or `SKYSEP_REQUIRE_TOOLS=1` (`.ci/run` sets it), where it fails naming the
//! tool: a green CI means these checks ran. What is checked is what docs/deploy.md promises.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_yaml::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Whether a missing tool fails the test instead of skipping it (`CI=true` or
/// `SKYSEP_REQUIRE_TOOLS=1`).
fn tools_required() -> bool {
    let set = |k: &str, v: &str| std::env::var(k).is_ok_and(|x| x.eq_ignore_ascii_case(v));
    set("CI", "true") || set("SKYSEP_REQUIRE_TOOLS", "1")
}

/// A tool is missing: fails under [`tools_required`], otherwise says what was not checked.
fn missing(tool: &str, what: &str) {
    assert!(
        !tools_required(),
        "{tool} is not installed (or not on PATH), and CI=true / SKYSEP_REQUIRE_TOOLS=1 requires it: {what}"
    );
    eprintln!("SKIPPED: {tool} is not installed; {what}");
}

/// Whether `tool version --client`-style probing finds the tool (`kubectl version` alone
/// would also ask a cluster, and fail without one).
fn have_kubectl() -> bool {
    Command::new("kubectl")
        .args(["version", "--client"])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// What `kubectl kustomize` renders for one overlay, or None where kubectl is absent.
fn render_text(overlay: &str) -> Option<String> {
    if !have_kubectl() {
        missing("kubectl", "the Kubernetes overlays were not rendered");
        return None;
    }
    let dir = root().join("deploy/k8s/overlays").join(overlay);
    let out = Command::new("kubectl")
        .arg("kustomize")
        .arg(&dir)
        .output()
        .expect("run kubectl");
    assert!(
        out.status.success(),
        "kubectl kustomize {}: {}",
        dir.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    Some(String::from_utf8(out.stdout).expect("utf-8"))
}

/// The documents `kubectl kustomize` renders for one overlay, or None where kubectl is absent.
fn render(overlay: &str) -> Option<Vec<Value>> {
    let text = render_text(overlay)?;
    let docs: Vec<Value> = serde_yaml::Deserializer::from_str(&text)
        .map(|d| serde::Deserialize::deserialize(d).expect("a YAML document"))
        .collect();
    assert!(!docs.is_empty(), "{overlay} rendered nothing");
    Some(docs)
}

fn s<'a>(v: &'a Value, path: &[&str]) -> &'a Value {
    path.iter().fold(v, |v, k| &v[*k])
}

fn kind(v: &Value) -> &str {
    v["kind"].as_str().unwrap_or("")
}

fn name(v: &Value) -> &str {
    s(v, &["metadata", "name"]).as_str().unwrap_or("")
}

fn workloads(docs: &[Value]) -> impl Iterator<Item = &Value> {
    docs.iter()
        .filter(|d| matches!(kind(d), "Deployment" | "StatefulSet"))
}

fn labels(v: &Value) -> BTreeMap<String, String> {
    v.as_mapping()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.as_str()?.to_string(), v.as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default()
}

fn selects(selector: &Value, pod: &BTreeMap<String, String>) -> bool {
    labels(&selector["matchLabels"])
        .iter()
        .all(|(k, v)| pod.get(k) == Some(v))
}

fn args(container: &Value) -> Vec<String> {
    container["args"]
        .as_sequence()
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

fn flag(args: &[String], f: &str) -> Option<String> {
    args.iter()
        .position(|a| a == f)
        .and_then(|i| args.get(i + 1).cloned())
}

/// Which of the given pods may open a connection to `target` under the rendered policies
/// (ingress only: a pod no policy selects is open; otherwise the union of the selecting
/// policies' rules).
fn may_reach(
    docs: &[Value],
    from: &BTreeMap<String, String>,
    target: &BTreeMap<String, String>,
) -> bool {
    let selecting: Vec<&Value> = docs
        .iter()
        .filter(|d| kind(d) == "NetworkPolicy" && selects(s(d, &["spec", "podSelector"]), target))
        .collect();
    if selecting.is_empty() {
        return true;
    }
    selecting.iter().any(|p| {
        s(p, &["spec", "ingress"])
            .as_sequence()
            .into_iter()
            .flatten()
            .any(|rule| {
                rule["from"]
                    .as_sequence()
                    .into_iter()
                    .flatten()
                    .any(|peer| selects(&peer["podSelector"], from))
            })
    })
}

fn pod(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// The checks every overlay must pass; returns the learners found (company → StatefulSet).
fn check_invariants(overlay: &str, docs: &[Value]) -> BTreeMap<String, String> {
    let mut learners = BTreeMap::new();
    let mut secrets = BTreeSet::new();
    for w in workloads(docs) {
        let tpl = s(w, &["spec", "template"]);
        let pod_labels = labels(s(tpl, &["metadata", "labels"]));
        let spec = &tpl["spec"];
        let containers = spec["containers"].as_sequence().expect("containers");
        for c in containers {
            let what = format!(
                "{overlay}: {} {} container {:?}",
                kind(w),
                name(w),
                c["name"]
            );
            for probe in ["readinessProbe", "livenessProbe"] {
                assert!(c[probe].is_mapping(), "{what}: no {probe}");
            }
            for r in [
                ["requests", "cpu"],
                ["requests", "memory"],
                ["limits", "memory"],
            ] {
                assert!(
                    !s(c, &["resources", r[0], r[1]]).is_null(),
                    "{what}: no resources.{}.{}",
                    r[0],
                    r[1]
                );
            }
            // A gRPC probe must hit the plaintext health port the binary serves.
            let a = args(c);
            for probe in ["readinessProbe", "livenessProbe"] {
                if let Some(port) = s(c, &[probe, "grpc", "port"]).as_u64() {
                    let hl = flag(&a, "--health-listen").unwrap_or_default();
                    assert!(
                        hl.ends_with(&format!(":{port}")),
                        "{what}: {probe} on {port}, --health-listen is `{hl}`"
                    );
                }
            }
            assert!(
                flag(&a, "--tls-dir").is_some() && !a.iter().any(|x| x == "--insecure"),
                "{what}: not on mutual TLS"
            );
            if let Some(fleet) = flag(&a, "--fleet") {
                assert_eq!(
                    kind(w),
                    "StatefulSet",
                    "{what}: a learner outside a StatefulSet"
                );
                assert_eq!(
                    pod_labels.get("skysep.io/company"),
                    Some(&fleet),
                    "{what}: company label"
                );
                assert!(
                    w["spec"]["volumeClaimTemplates"].is_sequence(),
                    "{what}: no PersistentVolumeClaim for checkpoints"
                );
                learners.insert(fleet, name(w).to_string());
            }
        }
        let is_learner = pod_labels
            .get("app.kubernetes.io/component")
            .map(String::as_str)
            == Some("learner");
        assert_eq!(
            is_learner,
            kind(w) == "StatefulSet" && name(w).starts_with("learner-"),
            "{overlay}: {} {}: learner pods only in the learner StatefulSets",
            kind(w),
            name(w)
        );
        for v in spec["volumes"].as_sequence().into_iter().flatten() {
            if let Some(sn) = s(v, &["secret", "secretName"]).as_str() {
                secrets.insert(sn.to_string());
            }
        }
    }
    // Each company's learner: reachable by actors, the coordinator and its own operators only.
    let actor = pod(&[("app.kubernetes.io/component", "actor")]);
    let coordinator = pod(&[("app.kubernetes.io/component", "coordinator")]);
    let platform_ops = pod(&[("skysep.io/operator", "true")]);
    let stranger = pod(&[("app", "something-else")]);
    for f in learners.keys() {
        let target = pod(&[
            ("app.kubernetes.io/component", "learner"),
            ("skysep.io/company", f),
        ]);
        let own_ops = pod(&[("skysep.io/operator", "true"), ("skysep.io/company", f)]);
        assert!(
            may_reach(docs, &actor, &target),
            "{overlay}: actors → learner {f}"
        );
        assert!(
            may_reach(docs, &coordinator, &target),
            "{overlay}: coordinator → learner {f}"
        );
        assert!(
            may_reach(docs, &own_ops, &target),
            "{overlay}: {f}'s operators → learner {f}"
        );
        assert!(
            !may_reach(docs, &stranger, &target),
            "{overlay}: a stranger reaches learner {f}"
        );
        assert!(
            !may_reach(docs, &platform_ops, &target),
            "{overlay}: an operator pod of no company reaches learner {f}"
        );
        for g in learners.keys().filter(|g| *g != f) {
            let other = pod(&[
                ("app.kubernetes.io/component", "learner"),
                ("skysep.io/company", g),
            ]);
            let other_ops = pod(&[("skysep.io/operator", "true"), ("skysep.io/company", g)]);
            assert!(
                !may_reach(docs, &other, &target),
                "{overlay}: learner {g} reaches learner {f}"
            );
            assert!(
                !may_reach(docs, &other_ops, &target),
                "{overlay}: {g}'s operators reach learner {f}"
            );
        }
        assert!(
            secrets.contains(&format!("skysep-tls-learner-{}", f.to_ascii_lowercase())),
            "{overlay}: learner {f} has no TLS Secret"
        );
    }
    assert!(
        !may_reach(docs, &stranger, &coordinator),
        "{overlay}: a stranger reaches the coordinator"
    );
    for want in ["skysep-tls-coordinator", "skysep-tls-actor-pool"] {
        assert!(secrets.contains(want), "{overlay}: no Secret {want}");
    }
    learners
}

fn learner_gpus(docs: &[Value]) -> Vec<(String, Option<u64>, String)> {
    workloads(docs)
        .flat_map(|w| {
            s(w, &["spec", "template", "spec", "containers"])
                .as_sequence()
                .into_iter()
                .flatten()
                .filter(|c| flag(&args(c), "--fleet").is_some())
                .map(|c| {
                    let gpu = s(c, &["resources", "limits", "nvidia.com/gpu"]).as_u64();
                    let device = c["env"]
                        .as_sequence()
                        .into_iter()
                        .flatten()
                        .find(|e| e["name"].as_str() == Some("SKYSEP_DEVICE"))
                        .and_then(|e| e["value"].as_str())
                        .unwrap_or("auto")
                        .to_string();
                    (name(w).to_string(), gpu, device)
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Runs PyPI's kubernetes-validate (`SKYSEP_KUBERNETES_VALIDATE`, installed by ./test.sh)
/// strictly (an unknown or misspelt field fails) on `yaml` against Kubernetes `version`.
fn kubernetes_validate(tool: &Path, yaml: &str, version: &str) -> std::process::Output {
    let file = std::env::temp_dir().join(format!(
        "skysep-k8s-{}-{}.yaml",
        std::process::id(),
        yaml.len()
    ));
    std::fs::write(&file, yaml).expect("write the rendered manifests");
    let out = Command::new(tool)
        .args(["--strict", "--quiet", "-k", version])
        .arg(&file)
        .output()
        .expect("run kubernetes-validate");
    let _ = std::fs::remove_file(&file);
    out
}

#[test]
fn every_overlay_validates_strictly_against_the_kubernetes_1_30_and_1_37_api_schemas() {
    let tool = std::env::var_os("SKYSEP_KUBERNETES_VALIDATE").map(PathBuf::from);
    let Some(tool) = tool.filter(|t| t.is_file()) else {
        missing(
            "kubernetes-validate (SKYSEP_KUBERNETES_VALIDATE, set by ./test.sh)",
            "the manifests were not checked against the Kubernetes API schemas",
        );
        return;
    };
    // The validator is not a no-op: a misspelt field fails it.
    let bad = "apiVersion: v1\nkind: Service\nmetadata: {name: x}\nspec: {portz: []}\n";
    assert!(!kubernetes_validate(&tool, bad, "1.30.0").status.success());
    for overlay in ["cpu", "gpu", "company-c"] {
        let Some(yaml) = render_text(overlay) else {
            return;
        };
        for version in ["1.30.0", "1.37.0"] {
            let out = kubernetes_validate(&tool, &yaml, version);
            assert!(
                out.status.success(),
                "{overlay} against Kubernetes {version}:\n{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

#[test]
fn the_cpu_overlay_renders_two_companies_on_cpu_with_probes_resources_and_policies() {
    let Some(docs) = render("cpu") else { return };
    let l = check_invariants("cpu", &docs);
    assert_eq!(l.keys().collect::<Vec<_>>(), ["A", "B"]);
    for (sts, gpu, device) in learner_gpus(&docs) {
        assert_eq!((gpu, device.as_str()), (None, "cpu"), "{sts}");
    }
}

#[test]
fn the_gpu_overlay_gives_every_learner_one_gpu_and_cuda() {
    let Some(docs) = render("gpu") else { return };
    check_invariants("gpu", &docs);
    let g = learner_gpus(&docs);
    assert_eq!(g.len(), 2);
    for (sts, gpu, device) in g {
        assert_eq!((gpu, device.as_str()), (Some(1), "cuda"), "{sts}");
    }
    for w in workloads(&docs).filter(|w| !name(w).starts_with("learner-")) {
        assert!(
            !format!("{w:?}").contains("nvidia.com/gpu"),
            "{} asks for a GPU",
            name(w)
        );
    }
}

#[test]
fn adding_company_c_adds_its_learner_and_policy_and_leaves_a_and_b_as_they_were() {
    let (Some(base), Some(docs)) = (render("cpu"), render("company-c")) else {
        return;
    };
    let l = check_invariants("company-c", &docs);
    assert_eq!(l.keys().collect::<Vec<_>>(), ["A", "B", "C"]);
    for sts in ["learner-a", "learner-b"] {
        let find = |d: &[Value]| {
            d.iter()
                .find(|x| kind(x) == "StatefulSet" && name(x) == sts)
                .cloned()
        };
        assert_eq!(find(&base), find(&docs), "{sts} changed");
    }
    let campaign = docs
        .iter()
        .find(|d| kind(d) == "ConfigMap" && name(d).starts_with("campaign"))
        .expect("campaign ConfigMap");
    let toml = s(campaign, &["data", "campaign.toml"])
        .as_str()
        .unwrap_or("");
    assert!(
        toml.contains("name = \"C\""),
        "the campaign does not name C"
    );
    // The coordinator mounts the replaced campaign (its hashed name), not the base one.
    let coord = docs
        .iter()
        .find(|d| kind(d) == "Deployment" && name(d) == "coordinator")
        .expect("coordinator");
    assert!(format!("{coord:?}").contains(name(campaign)));
}

/// The compose command here: `docker-compose` (v1) or `docker compose` (v2), whichever
/// answers `version`; None where neither does.
fn compose_command() -> Option<Command> {
    let answers = |mut c: Command| c.output().is_ok_and(|o| o.status.success());
    let mut v1 = Command::new("docker-compose");
    v1.arg("version");
    if answers(v1) {
        return Some(Command::new("docker-compose"));
    }
    let mut v2 = Command::new("docker");
    v2.args(["compose", "version"]);
    if answers(v2) {
        let mut c = Command::new("docker");
        c.arg("compose");
        return Some(c);
    }
    None
}

/// `docker-compose config` output for these files, or None where no compose is installed.
fn compose_config(files: &[&str], extra: &[&str]) -> Option<Value> {
    let Some(mut cmd) = compose_command() else {
        missing(
            "docker-compose (or docker compose v2)",
            "the compose files were not checked",
        );
        return None;
    };
    let dir: &Path = &root().join("deploy");
    for f in files {
        cmd.arg("-f").arg(dir.join(f));
    }
    let out = cmd.args(extra).arg("config").output().expect("run compose");
    assert!(
        out.status.success(),
        "docker-compose config: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_yaml::from_slice(&out.stdout).expect("compose YAML"))
}

#[test]
fn compose_services_have_health_checks_restart_policies_and_named_volumes() {
    let Some(c) = compose_config(&["docker-compose.yml"], &["--profile", "swap"]) else {
        return;
    };
    let services = c["services"].as_mapping().expect("services");
    for (n, svc) in services {
        let n = n.as_str().unwrap_or("");
        // A crash restarts the service (learners from their checkpoint, the coordinator on
        // its journal); a clean exit (the campaign is done) does not: `on-failure`, exactly.
        assert_eq!(
            svc["restart"].as_str(),
            Some("on-failure"),
            "{n}: restart policy"
        );
        if n != "actor" {
            assert!(
                svc["healthcheck"]["test"].is_sequence(),
                "{n}: no health check"
            );
        }
        let cmd = format!("{:?}", svc["command"]);
        assert!(cmd.contains("--tls-dir"), "{n}: not on mutual TLS");
        // Nobody publishes a port beyond this host's loopback.
        for p in svc["ports"].as_sequence().into_iter().flatten() {
            let p = p.as_str().unwrap_or("");
            assert!(p.starts_with("127.0.0.1:"), "{n}: port {p} beyond loopback");
        }
    }
    let volumes = c["volumes"].as_mapping().expect("named volumes");
    for v in ["journal", "checkpoints-a", "checkpoints-b"] {
        assert!(volumes.contains_key(v), "no named volume {v}");
    }
    // The actor service carries no fixed name, so --scale can start many.
    let actor = &services["actor"];
    assert!(actor["container_name"].is_null());
    assert!(format!("{:?}", actor["command"]).contains("hostname"));
}

#[test]
fn the_gpu_override_reserves_one_gpu_per_learner_only() {
    let Some(c) = compose_config(&["docker-compose.yml", "docker-compose.gpu.yml"], &[]) else {
        return;
    };
    for (n, svc) in c["services"].as_mapping().expect("services") {
        let n = n.as_str().unwrap_or("");
        let devs = format!(
            "{:?}",
            svc["deploy"]["resources"]["reservations"]["devices"]
        );
        assert_eq!(
            devs.contains("gpu"),
            n.starts_with("learner"),
            "{n}: {devs}"
        );
    }
}
