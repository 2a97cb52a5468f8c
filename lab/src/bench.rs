//! `skysep bench sim`: simulator speed, the policy's own time excluded.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use skysep_sim::policy::{Policy, RandomPolicy};
use skysep_sim::scenario::AircraftConfig;
use skysep_sim::seed;
use skysep_sim::trajectory::Transitions;
use skysep_sim::{Action, Env, Scenario};

/// What `bench sim` measured.
#[derive(Debug, Clone)]
pub struct SimBench {
    /// Episodes run.
    pub episodes: u64,
    /// Decision steps stepped.
    pub steps: u64,
    /// Aircraft-steps (decisions) taken.
    pub aircraft_steps: u64,
    /// Time inside the simulator (reset + step: dynamics, separation, reward, observations).
    pub sim_time: Duration,
    /// Per number of aircraft deciding at a step: steps and their time inside `Env::step`.
    pub by_alive: BTreeMap<usize, (u64, Duration)>,
}

impl SimBench {
    /// Nanoseconds per decision step.
    pub fn ns_per_step(&self) -> f64 {
        self.sim_time.as_nanos() as f64 / self.steps.max(1) as f64
    }
    /// Nanoseconds per aircraft-step.
    pub fn ns_per_aircraft_step(&self) -> f64 {
        self.sim_time.as_nanos() as f64 / self.aircraft_steps.max(1) as f64
    }
    /// Simulated episodes per second of simulator time.
    pub fn episodes_per_s(&self) -> f64 {
        self.episodes as f64 / self.sim_time.as_secs_f64()
    }
    /// The most aircraft deciding at one step.
    pub fn peak_alive(&self) -> usize {
        self.by_alive.keys().next_back().copied().unwrap_or(0)
    }
    /// Steps with `n` aircraft deciding, give or take a quarter (0.8 n to 1.25 n): how many,
    /// their mean number of aircraft, and their nanoseconds per aircraft-step.
    pub fn near_alive(&self, n: usize) -> Option<(u64, f64, f64)> {
        let (lo, hi) = ((n as f64 * 0.8).ceil() as usize, (n as f64 * 1.25) as usize);
        let (mut steps, mut ac, mut t) = (0u64, 0u64, Duration::ZERO);
        for (&a, &(s, d)) in self.by_alive.range(lo.max(1)..=hi) {
            steps += s;
            ac += a as u64 * s;
            t += d;
        }
        (steps > 0).then(|| {
            (
                steps,
                ac as f64 / steps as f64,
                t.as_nanos() as f64 / ac as f64,
            )
        })
    }
}

/// Runs `episodes` random-policy episodes on one thread, timing only the simulator.
pub fn sim(
    sc: Arc<Scenario>,
    configs: Vec<AircraftConfig>,
    episodes: u64,
    seed: u64,
    neighbours: skysep_sim::neighbours::Neighbours,
) -> SimBench {
    let nf = sc.fleets.len();
    let mut env = Env::new(sc, configs);
    env.set_neighbours(neighbours);
    let mut policies: Vec<RandomPolicy> = (0..nf).map(|f| RandomPolicy::new(f as u64)).collect();
    let mut actions = vec![Action::Hold; env.aircraft().len()];
    let mut out = Vec::new();
    let mut r = SimBench {
        episodes,
        steps: 0,
        aircraft_steps: 0,
        sim_time: Duration::ZERO,
        by_alive: BTreeMap::new(),
    };
    for e in 0..episodes {
        let t = Instant::now();
        env.reset(seed::eval_episode(seed, e));
        r.sim_time += t.elapsed();
        while !env.is_over() {
            let mut alive = 0;
            for (f, p) in policies.iter_mut().enumerate() {
                let ids = env.fleet_active(f);
                out.clear();
                out.resize(ids.len(), Action::Hold);
                p.act(&env, ids, &mut out);
                for (&i, &a) in ids.iter().zip(&out) {
                    actions[i] = a;
                }
                alive += ids.len();
            }
            let t = Instant::now();
            env.step(&actions);
            let dt = t.elapsed();
            r.sim_time += dt;
            r.steps += 1;
            r.aircraft_steps += alive as u64;
            let b = r.by_alive.entry(alive).or_default();
            b.0 += 1;
            b.1 += dt;
        }
    }
    r
}

/// Rule-based rollouts until `samples` real observations are collected (what a learner
/// sees), with uniform-policy log-probabilities and small rewards.
fn real_transitions(samples: usize) -> Transitions {
    use skysep_sim::policy::RulePolicy;
    let sc = Arc::new(Scenario::frisco());
    let configs = vec![
        sc.config("X").unwrap_or(sc.configs["X"]),
        sc.config("Y").unwrap_or(sc.configs["Y"]),
    ];
    let mut env = Env::new(sc, configs);
    let mut rule = RulePolicy::default();
    let n = env.aircraft().len();
    let mut actions = vec![Action::Hold; n];
    let mut all = Transitions::default();
    let mut flights = 0u32;
    let mut total = 0;
    let mut ep = 0;
    while total < samples {
        env.reset(seed::eval_episode(99, ep));
        ep += 1;
        let mut cur = vec![Transitions::default(); n];
        while !env.is_over() && total < samples {
            for f in 0..2 {
                let ids = env.fleet_active(f).to_vec();
                let mut out = vec![Action::Hold; ids.len()];
                rule.act(&env, &ids, &mut out);
                for (&i, &a) in ids.iter().zip(&out) {
                    actions[i] = a;
                    let intr = &env.intruder_features(i)[..env.intruder_count(i)];
                    cur[i].push(
                        0,
                        env.ownship_features(i),
                        intr,
                        a.index() as u8,
                        -(3f32.ln()),
                        0.0,
                        -1e-3,
                    );
                    total += 1;
                }
            }
            env.step(&actions);
        }
        for c in cur.iter().filter(|c| !c.is_empty()) {
            all.append_as_flight(flights, c);
            flights += 1;
        }
    }
    all
}

/// `skysep bench learner`: ms per PPO update on CPU with the learner's and libtorch's default
/// threads, 1 and 2 threads, and on CUDA.
pub fn learner(
    updates: usize,
    samples: usize,
    device: skysep_learner::device::DeviceChoice,
) -> anyhow::Result<()> {
    use skysep_learner::{Batch, PpoConfig, Trainer};
    use skysep_sim::model::NetSpec;
    let cfg = PpoConfig::default();
    let batch = Batch::new(real_transitions(samples), &cfg);
    let most = batch
        .transitions
        .intruder_counts
        .iter()
        .max()
        .copied()
        .unwrap_or(0);
    println!(
        "PPO update: {} samples (real rule-based observations, up to {most} intruders), {} epochs of {}-sample minibatches",
        batch.len(),
        cfg.epochs,
        cfg.minibatch
    );
    // (label, device, threads, hand-written CPU pass rather than autograd)
    let mut settings: Vec<(String, tch::Device, i32, bool)> = Vec::new();
    if device != skysep_learner::device::DeviceChoice::Cuda {
        // The learner's default (the CPUs this process may use, its CPU quota included)
        // beside libtorch's own (every core of the host): they differ in a container.
        let ours = skysep_learner::device::default_threads();
        let torch = tch::get_num_threads();
        let same = if ours == torch { ", = libtorch's" } else { "" };
        settings.push((
            format!("cpu fused, learner default = {ours} thread(s){same}"),
            tch::Device::Cpu,
            ours,
            true,
        ));
        // Timed again only where it differs (a CPU quota or affinity mask).
        if ours != torch {
            settings.push((
                format!("cpu fused, libtorch default = {torch} thread(s)"),
                tch::Device::Cpu,
                torch,
                true,
            ));
        }
        for (threads, fused) in [(1, true), (2, true), (1, false), (2, false)] {
            let path = if fused { "fused (default)" } else { "autograd" };
            let s = if threads == 1 { "" } else { "s" };
            settings.push((
                format!("cpu {path}, {threads} thread{s}"),
                tch::Device::Cpu,
                threads,
                fused,
            ));
        }
    }
    if device != skysep_learner::device::DeviceChoice::Cpu && tch::Cuda::is_available() {
        settings.push(("cuda:0".into(), tch::Device::Cuda(0), 1, false));
    } else if device == skysep_learner::device::DeviceChoice::Cuda {
        anyhow::bail!("--device cuda: no CUDA device is available to libtorch");
    }
    for (label, dev, threads, fused) in settings {
        tch::set_num_threads(threads);
        let mut t = Trainer::new(NetSpec::default(), cfg, 1, dev);
        let update = |t: &mut Trainer| {
            if fused {
                t.update_fused(&batch).ms
            } else {
                t.update_autograd(&batch).ms
            }
        };
        update(&mut t); // warm-up: allocator, kernels, caches
        let mut ms: Vec<f64> = (0..updates.max(1)).map(|_| update(&mut t)).collect();
        ms.sort_by(f64::total_cmp);
        let med = ms[ms.len() / 2];
        println!(
            "{label}: median {med:.1} ms per update (min {:.1}, max {:.1}, {} updates)",
            ms[0],
            ms[ms.len() - 1],
            ms.len()
        );
    }
    Ok(())
}

/// `skysep bench policy`: µs per pure-Rust PPOA2C forward of one fleet-size batch of real
/// observations (a mid-episode state with all 20 aircraft flying).
pub fn policy(iters: usize) -> anyhow::Result<()> {
    use skysep_sim::model::{NetSpec, random_weights, to_safetensors};
    use skysep_sim::policy::RulePolicy;
    use skysep_sim::policy::ppoa2c::{Ppoa2cWeights, Workspace};
    let sc = Arc::new(Scenario::frisco());
    let configs = vec![sc.configs["X"], sc.configs["Y"]];
    let mut env = Env::new(Arc::clone(&sc), configs);
    let mut rule = RulePolicy::default();
    let n = env.aircraft().len();
    let mut actions = vec![Action::Hold; n];
    env.reset(seed::eval_episode(0, 0));
    type Snapshot = (Vec<[f32; 4]>, Vec<Vec<[f32; 4]>>);
    let mut best: Option<Snapshot> = None;
    while !env.is_over() {
        let active: Vec<usize> = (0..2).flat_map(|f| env.fleet_active(f).to_vec()).collect();
        if best.as_ref().is_none_or(|b| active.len() > b.0.len()) {
            let own = active.iter().map(|&i| *env.ownship_features(i)).collect();
            let intr = active
                .iter()
                .map(|&i| env.intruder_features(i)[..env.intruder_count(i)].to_vec())
                .collect();
            best = Some((own, intr));
        }
        for f in 0..2 {
            let ids = env.fleet_active(f).to_vec();
            let mut out = vec![Action::Hold; ids.len()];
            rule.act(&env, &ids, &mut out);
            for (&i, &a) in ids.iter().zip(&out) {
                actions[i] = a;
            }
        }
        env.step(&actions);
    }
    let (own, intr) = best.unwrap_or_default();
    let lists: Vec<&[[f32; 4]]> = intr.iter().map(Vec::as_slice).collect();
    let w = Ppoa2cWeights::from_safetensors(&to_safetensors(
        &random_weights(NetSpec::default(), 1),
        0,
    )?)?;
    let mut ws = Workspace::default();
    let (mut l, mut v) = (Vec::new(), Vec::new());
    for _ in 0..100 {
        w.forward(&own, &lists, &mut ws, &mut l, &mut v);
    }
    // Twenty timed rounds, reported by their median: one slow round (another process taking
    // the core) then moves the minimum and maximum, not the figure.
    const ROUNDS: usize = 20;
    let per_round = iters.div_ceil(ROUNDS).max(1);
    let mut us: Vec<f64> = (0..ROUNDS)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..per_round {
                w.forward(std::hint::black_box(&own), &lists, &mut ws, &mut l, &mut v);
            }
            t.elapsed().as_secs_f64() * 1e6 / per_round as f64
        })
        .collect();
    us.sort_by(f64::total_cmp);
    let real: usize = intr.iter().map(Vec::len).sum();
    println!(
        "PPOA2C forward (pure Rust, 1 thread): {} aircraft, {real} real intruders in all",
        own.len()
    );
    println!(
        "policy: median {:.2} µs per forward of {} aircraft (min {:.2}, max {:.2}, {ROUNDS} rounds of {per_round})",
        us[ROUNDS / 2],
        own.len(),
        us[0],
        us[ROUNDS - 1]
    );
    Ok(())
}
