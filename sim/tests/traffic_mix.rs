//! A scenario with a traffic mix (docs/dense.md#a-mix-of-densities-episode-by-episode): an
//! environment reused across episodes flies each at the multiple its seed draws, exactly as
//! an environment of that multiple's own scenario flies it.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use skysep_sim::metrics::Summary;
use skysep_sim::policy::{Policy, RuleParams, RulePolicy};
use skysep_sim::rollout::Runner;
use skysep_sim::{Env, Scenario};

fn mix() -> Arc<Scenario> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/experiments/dense-grid-4x4-steady-mix-nmac5.toml"
    );
    let text = std::fs::read_to_string(path).unwrap();
    Arc::new(Scenario::from_toml_str(&text, path).unwrap())
}

fn env(sc: &Arc<Scenario>) -> Env {
    let configs = sc
        .fleets
        .iter()
        .map(|f| sc.config(&f.config).unwrap())
        .collect();
    Env::new(Arc::clone(sc), configs)
}

fn rule(n: usize) -> Vec<Box<dyn Policy>> {
    (0..n)
        .map(|_| Box::new(RulePolicy::new(RuleParams::default())) as Box<dyn Policy>)
        .collect()
}

#[test]
fn an_episode_of_a_traffic_mix_is_exactly_the_episode_of_the_multiple_its_seed_draws() {
    let sc = mix();
    let nf = sc.fleets.len();
    let mut reused = env(&sc);
    let mut runner = Runner::default();
    let mut aircraft = Vec::new();
    for seed in 0..6 {
        let own = sc.for_episode(seed).unwrap();
        let record = [true; 4];
        let (got, got_t) = runner.run_recording(&mut reused, &mut rule(nf), &record, seed, seed);
        assert_eq!(reused.aircraft().len(), own.aircraft_count(), "seed {seed}");
        assert_eq!(reused.scenario().horizon_steps, own.horizon_steps);
        let (want, want_t) =
            Runner::default().run_recording(&mut env(own), &mut rule(nf), &record, seed, seed);
        assert_eq!(got, want, "seed {seed}: the same episode");
        assert_eq!(got_t, want_t, "seed {seed}: the same transitions");
        aircraft.push(own.aircraft_count());
    }
    // Both multiples came up, in an order that moved between sizes more than once.
    assert!(
        aircraft.contains(&40) && aircraft.contains(&200),
        "{aircraft:?}"
    );
    assert!(
        aircraft.windows(2).filter(|w| w[0] != w[1]).count() >= 2,
        "{aircraft:?}"
    );
}

#[test]
fn a_summary_over_a_traffic_mix_counts_the_mean_aircraft_per_episode() {
    let sc = mix();
    let mut e = env(&sc);
    let records: Vec<_> = (0..6)
        .map(|seed| Runner::default().run(&mut e, &mut rule(sc.fleets.len()), seed, seed))
        .collect();
    let sizes: Vec<u32> = (0..6)
        .map(|seed| sc.for_episode(seed).unwrap().aircraft_count() as u32)
        .collect();
    assert!(sizes.contains(&40) && sizes.contains(&200), "{sizes:?}");
    let s = Summary::of(&sc, &records);
    let mean = f64::from(sizes.iter().sum::<u32>()) / 6.0;
    assert_eq!(s.aircraft, mean.round() as u32);
    // Each company flies a quarter of every episode's aircraft.
    assert!(
        s.fleets
            .iter()
            .all(|f| f.aircraft == (mean / 4.0).round() as u32)
    );
}
