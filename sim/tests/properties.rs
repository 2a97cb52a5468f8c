//! Simulator invariants over random seeds, configurations and action sequences.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skysep_sim::policy::{Policy, RandomPolicy, RulePolicy};
use skysep_sim::rollout::Runner;
use skysep_sim::{Action, Env, Scenario};
use skysep_sim::{Outcome, Status};

fn env(cfg_a: &str, cfg_b: &str) -> Env {
    let sc = Arc::new(Scenario::frisco());
    let cfg = vec![sc.config(cfg_a).unwrap(), sc.config(cfg_b).unwrap()];
    Env::new(sc, cfg)
}

fn configs() -> impl Strategy<Value = (&'static str, &'static str)> {
    prop_oneof![
        Just(("X", "Y")),
        Just(("X", "X")),
        Just(("Y", "Y")),
        Just(("Y", "X"))
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Speeds stay in range, progress never decreases, status only moves forward, and every
    /// aircraft ends exactly once as success, NMAC or truncation; NMAC losses pair up.
    #[test]
    fn episode_invariants(seed in any::<u64>(), act_seed in any::<u64>(), (ca, cb) in configs(), bias in 0.0f64..1.0) {
        let mut e = env(ca, cb);
        e.reset(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(act_seed);
        let n = e.aircraft().len();
        let mut prev: Vec<_> = e.aircraft().to_vec();
        let mut ended = vec![0u32; n];
        let mut steps = 0;
        while !e.is_over() {
            // Biased action mix so some runs mostly brake and some mostly accelerate.
            let actions: Vec<Action> = (0..n)
                .map(|_| {
                    let u: f64 = rng.random();
                    if u < bias * 0.5 { Action::Decelerate } else if u > 1.0 - (1.0 - bias) * 0.5 { Action::Accelerate } else { Action::Hold }
                })
                .collect();
            e.step(&actions);
            steps += 1;
            prop_assert!(steps <= 360);
            for (i, (a, p)) in e.aircraft().iter().zip(&prev).enumerate() {
                let cfg = e.config(a.fleet);
                if a.status == Status::Active {
                    prop_assert!(a.v >= cfg.speed_min_mps && a.v <= cfg.speed_max_mps, "speed {}", a.v);
                }
                if matches!(p.status, Status::Active) {
                    prop_assert!(a.s >= p.s, "aircraft {i} went back from {} to {}", p.s, a.s);
                }
                match (p.status, a.status) {
                    (Status::Done(x), y) => prop_assert_eq!(Status::Done(x), y),
                    (Status::Active, Status::Pending) => prop_assert!(false, "un-spawned"),
                    (s, Status::Done(_)) if !matches!(s, Status::Done(_)) => ended[i] += 1,
                    _ => {}
                }
                let len = e.scenario().routes[a.route].geom.length;
                prop_assert!(a.s <= len - 50.0 + 1e-9);
            }
            prev = e.aircraft().to_vec();
        }
        prop_assert!(ended.iter().all(|&c| c == 1), "{ended:?}");
        let lost = e.aircraft().iter().filter(|a| a.status == Status::Done(Outcome::Nmac)).count();
        prop_assert_eq!(lost, 2 * e.nmacs().len());
        for a in e.aircraft() {
            if a.status == Status::Done(Outcome::Success) {
                prop_assert!(a.end_s > a.spawn_s);
                let len = e.scenario().routes[a.route].geom.length;
                prop_assert!((a.s - (len - 50.0)).abs() < 1e-9);
            }
        }
    }

    /// Same seed, same record, for both baselines.
    #[test]
    fn episodes_are_deterministic(seed in any::<u64>()) {
        let mut e = env("X", "Y");
        let mut runner = Runner::default();
        let mut random: Vec<Box<dyn Policy>> = vec![Box::new(RandomPolicy::new(1)), Box::new(RandomPolicy::new(2))];
        let a = runner.run(&mut e, &mut random, 0, seed);
        let b = runner.run(&mut e, &mut random, 0, seed);
        prop_assert_eq!(a, b);
        let mut rule: Vec<Box<dyn Policy>> = vec![Box::new(RulePolicy::default()), Box::new(RulePolicy::default())];
        let a = runner.run(&mut e, &mut rule, 0, seed);
        let b = runner.run(&mut env("X", "Y"), &mut rule, 0, seed);
        prop_assert_eq!(a, b);
    }
}
