//! The grid search for neighbours gives the all-pairs search's episodes, value for value, on
//! dense random traffic (with and without disturbed reports).

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skysep_sim::disturbance::Disturbance;
use skysep_sim::neighbours::Neighbours;
use skysep_sim::{Action, Env, Scenario};

/// Frisco with `per_route` aircraft on every route, launched `interval_s` apart at most.
fn dense(per_route: u32, interval_s: f64, disturbed: bool) -> Arc<Scenario> {
    let mut sc = Scenario::frisco();
    for f in &mut sc.fleets {
        f.aircraft_per_route = per_route;
    }
    sc.spawn.slots = sc.spawn.slots.max(per_route + per_route / 4);
    sc.spawn.interval_s = interval_s;
    if disturbed {
        sc.disturbance = Disturbance {
            position_noise_m: 20.0,
            observation_delay_steps: 1,
            command_delay_steps: 1,
            wind_mps: 3.0,
            extrapolate: false,
        };
    }
    Arc::new(sc)
}

/// One uniformly random action per aircraft.
fn random_actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<Action> {
    (0..n)
        .map(|_| [Action::Decelerate, Action::Hold, Action::Accelerate][rng.random_range(0..3)])
        .collect()
}

/// Steps both environments with the same random actions and checks every output agrees.
fn same_episode(sc: &Arc<Scenario>, seed: u64) -> (usize, u64) {
    let cfg: Vec<_> = ["X", "Y"].iter().map(|c| sc.config(c).unwrap()).collect();
    let mut grid = Env::new(Arc::clone(sc), cfg.clone());
    grid.set_neighbours(Neighbours::Grid);
    let mut all = Env::new(Arc::clone(sc), cfg);
    all.set_neighbours(Neighbours::AllPairs);
    grid.reset(seed);
    all.reset(seed);
    let n = grid.aircraft().len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let (mut peak, mut pairs_seen) = (0, 0u64);
    while !grid.is_over() {
        let actions = random_actions(&mut rng, n);
        grid.step(&actions);
        all.step(&actions);
        assert_eq!(grid.is_over(), all.is_over());
        assert_eq!(
            grid.step_nmacs(),
            all.step_nmacs(),
            "NMACs at step {}",
            grid.steps()
        );
        let alive = (0..2).map(|f| grid.fleet_active(f).len()).sum::<usize>();
        peak = peak.max(alive);
        for i in 0..n {
            // Debug prints every float exactly (shortest round trip), so equal text is equal
            // values; the state types are not PartialEq.
            let dbg = |x: &dyn std::fmt::Debug| format!("{x:?}");
            assert_eq!(
                dbg(&grid.aircraft()[i]),
                dbg(&all.aircraft()[i]),
                "aircraft {i}"
            );
            assert_eq!(grid.reward_terms(i), all.reward_terms(i), "reward of {i}");
            assert_eq!(
                grid.intruder_count(i),
                all.intruder_count(i),
                "intruders of {i}"
            );
            assert_eq!(grid.ownship_features(i), all.ownship_features(i));
            assert_eq!(grid.intruder_features(i), all.intruder_features(i));
            assert_eq!(dbg(&grid.front_intruders(i)), dbg(&all.front_intruders(i)));
            assert_eq!(
                dbg(&grid.nearest_follower(i)),
                dbg(&all.nearest_follower(i))
            );
            pairs_seen += grid.intruder_count(i) as u64;
        }
    }
    (peak, pairs_seen)
}

#[test]
fn the_grid_and_all_pairs_give_the_same_nmacs_observations_and_rewards_on_dense_traffic() {
    let mut nmacs_or_pairs = 0;
    for e in 0..100u64 {
        // 100 episodes from 20 to 60 aircraft per route, launched 6 to 30 s apart.
        let per_route = 20 + (e % 5) as u32 * 10;
        let interval = 6.0 + (e % 7) as f64 * 4.0;
        let (peak, pairs) = same_episode(&dense(per_route, interval, e % 4 == 3), e);
        assert!(peak >= 10, "episode {e}: only {peak} aircraft at once");
        nmacs_or_pairs += pairs;
    }
    // The episodes did put aircraft in each other's sensing range, many times.
    assert!(
        nmacs_or_pairs > 10_000,
        "{nmacs_or_pairs} intruder sightings"
    );
}

#[test]
fn a_capped_observation_keeps_the_nearest_front_intruders_of_the_full_one() {
    let full = dense(30, 8.0, false);
    let mut capped = (*full).clone();
    capped.observation.max_intruders = Some(2);
    let capped = Arc::new(capped);
    assert_eq!(capped.max_intruders(), 2);
    let cfg: Vec<_> = ["X", "Y"].iter().map(|c| full.config(c).unwrap()).collect();
    let (mut a, mut b) = (
        Env::new(Arc::clone(&full), cfg.clone()),
        Env::new(capped, cfg),
    );
    a.reset(7);
    b.reset(7);
    let n = a.aircraft().len();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut cut = 0;
    while !a.is_over() {
        let actions = random_actions(&mut rng, n);
        a.step(&actions);
        b.step(&actions);
        for i in 0..n {
            let (fa, fb) = (a.front_intruders(i), b.front_intruders(i));
            let keep = fa.len().min(2);
            let ids =
                |f: &[skysep_sim::FrontEntry]| f.iter().map(|e| (e.id, e.dist)).collect::<Vec<_>>();
            assert_eq!(
                ids(fb),
                ids(&fa[..keep]),
                "aircraft {i} at step {}",
                a.steps()
            );
            assert!(b.intruder_count(i) <= 2);
            assert_eq!(
                b.intruder_features(i)[..keep],
                a.intruder_features(i)[..keep]
            );
            cut += usize::from(fa.len() > 2);
        }
    }
    assert!(cut > 100, "the cap cut only {cut} observations");
}
