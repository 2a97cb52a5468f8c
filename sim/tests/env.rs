//! Hand-made situations in the Frisco scenario, checked against the study's rules
//! (docs/study.md#3-dynamics-and-episode-rules).
//!
//! Aircraft ids in Frisco: fleet A flies route I (ids 0–4) and III (5–9); fleet B route II
//! (10–14) and IV (15–19).

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use skysep_sim::{Action, Env, Scenario};
use skysep_sim::{Outcome, Status};

const IN: usize = 2; // bottleneck index of WP9

fn env(a: &str, b: &str) -> Env {
    let sc = Arc::new(Scenario::frisco());
    let cfg = vec![sc.config(a).unwrap(), sc.config(b).unwrap()];
    Env::new(sc, cfg)
}

fn hold(env: &mut Env) {
    let actions = vec![Action::Hold; env.aircraft().len()];
    env.step(&actions);
}

/// Along-route distance of WP9 on route I (and III: same leg lengths).
fn s_wp9(env: &Env) -> f64 {
    env.scenario().routes[0].geom.cum[2]
}

#[test]
fn wp9_crossing_between_samples_is_an_nmac() {
    let mut e = env("X", "X");
    let v = 44.88;
    let s_in = s_wp9(&e);
    // Aircraft 0 (route I, eastbound) reaches WP9 at t = 1 s, aircraft 5 (route III,
    // northbound) at t = 2 s: at t = 0 and t = 3 they are 100.35 m apart, at t = 1.5 s 31.7 m.
    e.stage(&[(0, s_in - v, v), (5, s_in - 2.0 * v, v)]);
    let r = &e.scenario().routes;
    let d0 = (r[0].geom.pos(s_in - v) - r[2].geom.pos(s_in - 2.0 * v)).norm();
    let d3 = (r[0].geom.pos(s_in + 2.0 * v) - r[2].geom.pos(s_in + v)).norm();
    assert!(
        d0 > 100.0 && d3 > 100.0,
        "samples {d0:.2} and {d3:.2} m must both miss"
    );
    hold(&mut e);
    let ev = e.step_nmacs();
    assert_eq!(ev.len(), 1, "the true closest approach is 31.7 m");
    assert_eq!(ev[0].aircraft, (0, 5));
    assert_eq!(ev[0].bottleneck, Some(IN));
    assert!((ev[0].d_min_m - v * 0.5f64.sqrt()).abs() < 1e-6);
    assert_eq!(e.aircraft()[0].status, Status::Done(Outcome::Nmac));
    assert_eq!(e.aircraft()[5].status, Status::Done(Outcome::Nmac));
    assert_eq!(e.reward_terms(0).los, -1.0);
}

#[test]
fn wp9_crossing_with_clearance_is_not_an_nmac() {
    let mut e = env("X", "X");
    let v = 44.88;
    let s_in = s_wp9(&e);
    // 3.2 s apart at the crossing: closest approach 44.88 × 3.2 / √2 = 101.6 m.
    e.stage(&[(0, s_in - 0.5 * v, v), (5, s_in - 3.7 * v, v)]);
    for _ in 0..3 {
        hold(&mut e);
        assert!(e.step_nmacs().is_empty());
    }
}

#[test]
fn nmac_is_strictly_below_100_m() {
    let mut e = env("X", "Y");
    // Same route, same speed, exactly 100 m apart: never an NMAC.
    e.stage(&[(0, 1000.0, 20.0), (1, 1100.0, 20.0)]);
    for _ in 0..5 {
        hold(&mut e);
        assert!(e.step_nmacs().is_empty());
    }
    assert!(
        (e.reward_terms(0).los + 0.1).abs() < 1e-9,
        "at 100 m the ramp is −α"
    );
    let mut e = env("X", "Y");
    e.stage(&[(0, 1000.0, 20.0), (1, 1099.9, 20.0)]);
    hold(&mut e);
    assert_eq!(e.step_nmacs().len(), 1);
    assert_eq!(e.step_nmacs()[0].t_s, 0.0);
    assert_eq!(e.step_nmacs()[0].fleets, (0, 0));
}

#[test]
fn spawn_rule() {
    let mut e = env("X", "Y");
    let mut draws = std::collections::BTreeSet::new();
    for seed in 0..40 {
        e.reset(seed);
        for r in 0..4 {
            let times: Vec<f64> = e
                .aircraft()
                .iter()
                .filter(|a| a.route == r)
                .map(|a| a.spawn_s)
                .collect();
            assert_eq!(times.len(), 5);
            for w in times.windows(2) {
                assert!(w[1] > w[0], "distinct slots, in id order: {times:?}");
            }
            for t in &times {
                let k = (t - 35.0) / 5.0;
                assert!(
                    k.fract() == 0.0 && (0.0..=10.0).contains(&k),
                    "spawn {t} is not 35 + 5k"
                );
            }
            draws.insert(format!("{times:?}"));
        }
        assert!(e.aircraft().iter().all(|a| a.status == Status::Pending));
    }
    assert!(
        draws.len() > 100,
        "seeds must vary the draw ({} distinct)",
        draws.len()
    );
    // Same seed, same draw.
    e.reset(7);
    let a: Vec<f64> = e.aircraft().iter().map(|a| a.spawn_s).collect();
    e.reset(7);
    let b: Vec<f64> = e.aircraft().iter().map(|a| a.spawn_s).collect();
    assert_eq!(a, b);
}

#[test]
fn aircraft_appear_at_their_spawn_time_at_initial_speed() {
    let mut e = env("X", "Y");
    e.reset(3);
    let first = e
        .aircraft()
        .iter()
        .map(|a| a.spawn_s)
        .fold(f64::INFINITY, f64::min);
    while e.time_s() < first {
        assert!(e.aircraft().iter().all(|a| a.status == Status::Pending));
        hold(&mut e);
    }
    for a in e.aircraft() {
        if a.spawn_s <= e.time_s() {
            assert_eq!(a.status, Status::Active);
            assert!(
                (a.s - 20.0 * (e.time_s() - a.spawn_s)).abs() < 1e-9,
                "flies from s = 0 at 20 m/s"
            );
        } else {
            assert_eq!(a.status, Status::Pending);
        }
    }
}

#[test]
fn los_uses_closest_aircraft_of_any_fleet() {
    let mut e = env("X", "Y");
    // Fleet A on route I and fleet B on route IV, both past WP9 (no shared leg, cleared).
    let s_in = s_wp9(&e);
    e.stage(&[(0, s_in + 400.0, 20.0), (15, s_in + 500.0, 20.0)]);
    hold(&mut e);
    assert!(e.front_intruders(0).is_empty() && e.front_intruders(15).is_empty());
    let d = (e.aircraft()[0].pos - e.aircraft()[15].pos).norm();
    assert!(d < 1000.0 && d > 500.0);
    assert_eq!(e.reward_terms(0).los, 0.0);
    let mut e = env("X", "Y");
    e.stage(&[(0, s_in + 200.0, 20.0), (15, s_in + 250.0, 20.0)]);
    hold(&mut e);
    let d = (e.aircraft()[0].pos - e.aircraft()[15].pos).norm();
    assert!(d > 100.0 && d < 500.0, "{d}");
    let want = 0.1 * (-1.0 + (d - 100.0) / 400.0);
    assert!((e.reward_terms(0).los - want).abs() < 1e-12);
    assert!((e.reward_terms(15).los - want).abs() < 1e-12);
}

#[test]
fn arrival_gives_the_mission_bonus_and_mission_time() {
    let mut e = env("X", "Y");
    let len = e.scenario().routes[0].geom.length;
    e.stage(&[(0, len - 60.0, 20.0)]);
    hold(&mut e);
    let a = e.aircraft()[0];
    assert_eq!(a.status, Status::Done(Outcome::Success));
    assert!(
        (a.end_s - 0.5).abs() < 1e-9,
        "arrives 10 m / 20 m/s into the step"
    );
    assert!(
        (a.s - (len - 50.0)).abs() < 1e-9,
        "cannot overshoot the arrival point"
    );
    let r = e.reward_terms(0);
    assert_eq!(r.mission, 0.1);
    assert!((r.total() - (0.1 - 1e-4)).abs() < 1e-12);
    assert!(e.is_over() || e.aircraft().iter().all(|a| a.status != Status::Active));
}

#[test]
fn horizon_truncates_after_360_steps() {
    let mut e = env("X", "Y");
    e.stage(&[(0, 1000.0, 0.0)]);
    for k in 1..=360 {
        hold(&mut e);
        let a = e.aircraft()[0];
        if k < 360 {
            assert_eq!(a.status, Status::Active, "step {k}");
            assert_eq!(e.reward_terms(0).time, -1e-4);
        } else {
            assert_eq!(a.status, Status::Done(Outcome::Truncated));
            assert_eq!(e.reward_terms(0).time, -1.0);
            assert_eq!(e.time_s(), 1080.0);
        }
    }
    assert!(e.is_over());
}

#[test]
fn front_intruders_respect_sensing_range_and_mask() {
    // Fleet A flies X (1000 m sensing): an aircraft 900 m ahead on the same route is seen.
    let mut e = env("X", "Y");
    e.stage(&[(0, 1000.0, 20.0), (1, 1900.0, 30.0)]);
    let f = e.front_intruders(0);
    assert_eq!(f.len(), 1);
    assert_eq!(f[0].id, 1);
    assert_eq!(e.intruder_count(0), 1);
    let slots = e.intruder_features(0);
    assert_eq!(slots.len(), 19);
    let hdg = e.scenario().routes[0].geom.heading[0] as f32 / 180.0;
    let want = [0.9, (30.0 / 44.88) as f32, hdg, 0.0];
    for (got, want) in slots[0].iter().zip(want) {
        assert!((got - want).abs() < 1e-6, "{:?}", slots[0]);
    }
    assert!(slots[1..].iter().all(|s| *s == [0.0; 4]), "padding is zero");
    assert_eq!(e.nearest_follower(1).map(|f| f.id), Some(0));
    assert!(e.front_intruders(1).is_empty());
    // With configuration Y (750 m sensing) the same aircraft is out of range.
    let mut e = env("Y", "Y");
    e.stage(&[(0, 1000.0, 20.0), (1, 1900.0, 20.0)]);
    assert!(e.front_intruders(0).is_empty());
    assert_eq!(e.intruder_count(0), 0);
    assert_eq!(e.nearest_follower(1).map(|f| f.id), None);
}

#[test]
fn intruders_are_sorted_closest_first() {
    let mut e = env("X", "Y");
    let m1 = e.scenario().routes[0].geom.cum[1];
    // Ownship 0 on route I, 600 m before M1; route II aircraft 500 and 200 m before M1, and
    // one on route I 300 m ahead.
    e.stage(&[
        (0, m1 - 600.0, 20.0),
        (10, m1 - 500.0, 20.0),
        (11, m1 - 200.0, 20.0),
        (1, m1 - 300.0, 20.0),
    ]);
    let ids: Vec<usize> = e.front_intruders(0).iter().map(|f| f.id).collect();
    assert_eq!(ids.len(), 3);
    let d: Vec<f64> = e.front_intruders(0).iter().map(|f| f.dist).collect();
    assert!(d.windows(2).all(|w| w[0] <= w[1]), "{d:?}");
    assert_eq!(e.intruder_count(0), 3);
}

#[test]
fn pending_follower_fills_the_follower_slot_until_a_real_one_exists() {
    let with = |extra: &str| {
        let text = skysep_sim::scenario::FRISCO_TOML.to_string()
            + "\n[observation]\ninclude_follower = true\n"
            + extra;
        let sc = Arc::new(Scenario::from_toml_str(&text, "test").unwrap());
        let cfg = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        Env::new(sc, cfg)
    };
    let (mut on, mut off) = (with("pending_follower_s = 6.0\n"), with(""));
    let scale = on.scenario().observation.intruder_distance_scale_m;
    let v0 = on.scenario().spawn.initial_speed_mps;
    let mut seen = 0;
    for seed in 0..4 {
        on.reset(seed);
        off.reset(seed);
        let hold = vec![Action::Hold; on.aircraft().len()];
        while !on.is_over() {
            for (i, a) in on.aircraft().iter().enumerate() {
                if a.status != Status::Active {
                    continue;
                }
                let n_off = off.intruder_count(i);
                let n_on = on.intruder_count(i);
                // Same front intruders and real follower; at most the pending one more.
                assert_eq!(on.front_intruders(i).len(), off.front_intruders(i).len());
                let t = on.time_s();
                let next = on
                    .aircraft()
                    .iter()
                    .filter(|b| b.route == a.route && b.status == Status::Pending)
                    .map(|b| b.spawn_s)
                    .fold(f64::INFINITY, f64::min);
                let origin = on.scenario().routes[a.route].geom.points[0];
                let d = (a.pos - origin).norm();
                let expect = off.nearest_follower(i).is_none()
                    && next - t <= 6.0
                    && d <= on.config(a.fleet).sensing_m
                    && n_off < on.max_intruders();
                assert_eq!(
                    n_on,
                    n_off + usize::from(expect),
                    "seed {seed} t {t} ac {i}"
                );
                if expect {
                    seen += 1;
                    let f = on.intruder_features(i)[n_on - 1];
                    assert!((f64::from(f[0]) + d / scale).abs() < 1e-5, "{f:?} d {d}");
                    assert!(f[0] <= 0.0);
                    let sc = on.scenario();
                    assert!((f64::from(f[1]) - v0 / sc.observation.speed_scale_mps).abs() < 1e-6);
                }
            }
            on.step(&hold);
            off.step(&hold);
        }
    }
    assert!(seen > 20, "the pending follower showed {seen} times");
}

#[test]
fn follower_slot_is_optional_and_negative() {
    let text = skysep_sim::scenario::FRISCO_TOML.to_string()
        + "\n[observation]\ninclude_follower = true\n";
    let sc = Arc::new(Scenario::from_toml_str(&text, "test").unwrap());
    let cfg = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
    let mut e = Env::new(sc, cfg);
    e.stage(&[(0, 1000.0, 20.0), (1, 1300.0, 20.0)]);
    // Aircraft 1 sees nobody ahead but its follower 300 m behind, as distance −0.3.
    assert!(e.front_intruders(1).is_empty());
    assert_eq!(e.intruder_count(1), 1);
    assert!((e.intruder_features(1)[0][0] + 0.3).abs() < 1e-6);
    // Aircraft 0 sees aircraft 1 ahead and no follower.
    assert_eq!(e.intruder_count(0), 1);
    assert!((e.intruder_features(0)[0][0] - 0.3).abs() < 1e-6);
    // Off by default.
    let mut e = env("X", "Y");
    e.stage(&[(0, 1000.0, 20.0), (1, 1300.0, 20.0)]);
    assert_eq!(e.intruder_count(1), 0);
}

#[test]
fn route_attribution_counts_a_same_route_collision_past_wp9_for_the_routes_merge() {
    use skysep_sim::scenario::Attribution;
    for (a, want) in [(Attribution::Nearest, IN), (Attribution::Routes, 0)] {
        let sc = Arc::new(Scenario::frisco().with_attribution(a).unwrap());
        let cfg = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let mut e = Env::new(sc, cfg);
        let s = s_wp9(&e) + 500.0;
        // Two aircraft of route I, 50 m apart, 500 m past WP9.
        e.stage(&[(0, s - 50.0, 20.0), (1, s, 20.0)]);
        hold(&mut e);
        assert_eq!(e.step_nmacs().len(), 1);
        assert_eq!(e.step_nmacs()[0].bottleneck, Some(want), "{a:?}");
    }
    // A crossing pair (route I and route IV) counts for WP9 under either rule.
    let sc = Arc::new(
        Scenario::frisco()
            .with_attribution(Attribution::Routes)
            .unwrap(),
    );
    assert_eq!(sc.route_bottleneck[3], Some(IN));
    assert_eq!(
        sc.route_bottleneck[4 + 1],
        Some(0),
        "routes I and II merge at WP3 (M1)"
    );
}
