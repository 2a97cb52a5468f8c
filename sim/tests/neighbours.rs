//! The grid search for neighbours gives the all-pairs search's episodes, value for value, on
//! dense random traffic (with and without disturbed reports); the shortcuts beside it (the
//! route relation an observation skips unrelated aircraft by, the nearest-bottleneck grid)
//! give what the full tests give.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skysep_sim::disturbance::Disturbance;
use skysep_sim::geometry::Vec2;
use skysep_sim::neighbours::Neighbours;
use skysep_sim::observation::{Kin, front_of};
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

/// A random-routes layout: merges and crossings at shared points, and many route pairs that
/// share nothing.
fn random_layout(seed: u64) -> Scenario {
    let text = skysep_sim::layout::RandomLayout {
        name: "relation-test".into(),
        seed,
        points: 30,
        routes: 40,
        hops: 3,
        area_m: 12_000.0,
        traffic: skysep_sim::layout::Traffic {
            companies: 4,
            aircraft_per_route: 3,
            slots: 6,
            interval_s: 10.0,
            max_intruders: Some(8),
        },
    }
    .to_toml()
    .unwrap();
    Scenario::from_toml_str(&text, "relation-test").unwrap()
}

/// Aircraft at the start, a third, two thirds and the end of every leg of every route.
fn kins_along_routes(sc: &Scenario) -> Vec<Kin> {
    let mut out = Vec::new();
    for (route, r) in sc.routes.iter().enumerate() {
        for leg in 0..r.geom.legs.len() {
            let (s0, s1) = (r.geom.cum[leg], r.geom.cum[leg + 1]);
            for f in [0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0 - 1e-9] {
                out.push(Kin {
                    id: out.len(),
                    route,
                    leg,
                    s: s0 + f * (s1 - s0),
                });
            }
        }
    }
    out
}

#[test]
fn aircraft_of_routes_that_share_no_leg_or_bottleneck_are_never_in_front_of_or_behind_each_other() {
    for seed in [1, 2, 3] {
        let sc = random_layout(seed);
        let kins = kins_along_routes(&sc);
        let clearance = sc.observation.clearance_m;
        let (mut unrelated, mut related_seen) = (0, 0);
        for o in &kins {
            for j in &kins {
                let related = sc.routes_related(o.route, j.route);
                assert_eq!(related, sc.routes_related(j.route, o.route), "symmetric");
                let seen = front_of(&sc, o, j, clearance).is_some()
                    || front_of(&sc, j, o, clearance).is_some();
                if !related {
                    unrelated += 1;
                    assert!(
                        !seen,
                        "seed {seed}: routes {} and {} share nothing, yet one aircraft sees the other",
                        o.route, j.route
                    );
                } else if o.route != j.route {
                    related_seen += usize::from(seen);
                }
            }
        }
        // The relation passes over pairs, and keeps pairs of different routes that matter.
        assert!(
            unrelated > kins.len() * kins.len() / 2,
            "{unrelated} unrelated pairs"
        );
        assert!(related_seen > 1000, "{related_seen} related pairs seen");
    }
}

#[test]
fn the_nearest_bottleneck_from_the_grid_is_the_one_a_scan_of_all_finds() {
    let sc = random_layout(4);
    assert!(
        sc.bottlenecks.len() > 32,
        "the grid search, not the short scan"
    );
    let scan = |p: Vec2| {
        let d2 = |b: usize| (sc.waypoints[sc.bottlenecks[b].waypoint].pos - p).norm2();
        // The first of the nearest, as the scan the simulator had kept it.
        (0..sc.bottlenecks.len()).min_by(|&x, &y| d2(x).total_cmp(&d2(y)))
    };
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for k in 0..20_000 {
        // Inside the layout, around it, far away, and exactly on bottlenecks.
        let p = match k % 4 {
            0 => sc.waypoints[sc.bottlenecks[k % sc.bottlenecks.len()].waypoint].pos,
            1 => Vec2::new(rng.random_range(-2e4..2e4), rng.random_range(-2e4..2e4)),
            2 => Vec2::new(rng.random_range(-1e7..1e7), rng.random_range(-1e7..1e7)),
            _ => Vec2::new(rng.random_range(-1e3..1e3), rng.random_range(-1e3..1e3)),
        };
        assert_eq!(sc.nearest_bottleneck(p), scan(p), "at {p:?}");
    }
    // Midpoints halfway between two bottlenecks: a tie, which the lower index wins.
    for b in 1..sc.bottlenecks.len() {
        let (p, q) = (
            sc.waypoints[sc.bottlenecks[b - 1].waypoint].pos,
            sc.waypoints[sc.bottlenecks[b].waypoint].pos,
        );
        let mid = Vec2::new((p.x + q.x) / 2.0, (p.y + q.y) / 2.0);
        assert_eq!(
            sc.nearest_bottleneck(mid),
            scan(mid),
            "between {} and {b}",
            b - 1
        );
    }
    assert_eq!(
        sc.nearest_bottleneck(Vec2::new(f64::NAN, 0.0)),
        scan(Vec2::new(f64::NAN, 0.0))
    );
}
