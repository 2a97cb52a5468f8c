//! Disturbances (docs/scenario.md#disturbances): each changes what aircraft know or do as
//! documented, repeats exactly per seed, and leaves the truth (NMACs, arrivals) exact.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use skysep_sim::disturbance::Disturbance;
use skysep_sim::policy::{Policy, RuleParams, RulePolicy};
use skysep_sim::rollout::Runner;
use skysep_sim::{Action, Env, Scenario};

fn env_with(d: Disturbance) -> Env {
    let sc = Arc::new(Scenario::frisco().with_disturbance(d).unwrap());
    let cfg = vec![sc.config("X").unwrap(), sc.config("X").unwrap()];
    Env::new(sc, cfg)
}

fn step_all(e: &mut Env, a: Action) {
    let actions = vec![a; e.aircraft().len()];
    e.step(&actions);
}

#[test]
fn an_observation_delay_shows_the_others_where_they_were_that_many_steps_ago() {
    let mut e = env_with(Disturbance {
        observation_delay_steps: 2,
        ..Default::default()
    });
    e.reset(1);
    // Aircraft 1 leads aircraft 0 on route I by 600 m; both hold 20 m/s.
    e.stage(&[(0, 1000.0, 20.0), (1, 1600.0, 40.0)]);
    let mut leader = vec![e.aircraft()[1].pos];
    for _ in 0..4 {
        step_all(&mut e, Action::Hold);
        leader.push(e.aircraft()[1].pos);
        let k = e.steps() as usize;
        let seen = leader[k.saturating_sub(2)];
        let d = (e.aircraft()[0].pos - seen).norm();
        let front = e.front_intruders(0);
        assert_eq!(front.len(), 1);
        assert!(
            (front[0].dist - d).abs() < 1e-9,
            "step {k}: sees {} m, the leader 2 steps ago was {d} m away",
            front[0].dist
        );
    }
}

#[test]
fn dead_reckoning_sees_a_constant_speed_intruder_where_it_is_despite_the_delay() {
    let mut e = env_with(Disturbance {
        observation_delay_steps: 2,
        extrapolate: true,
        ..Default::default()
    });
    e.reset(1);
    e.stage(&[(0, 1000.0, 20.0), (1, 1600.0, 25.0)]);
    for _ in 0..4 {
        step_all(&mut e, Action::Hold);
        let truth = (e.aircraft()[0].pos - e.aircraft()[1].pos).norm();
        let seen = e.front_intruders(0)[0].dist;
        assert!(
            (seen - truth).abs() < 1e-6,
            "sees {seen} m, truth {truth} m"
        );
    }
}

#[test]
fn position_noise_perturbs_what_is_seen_by_about_sigma_and_repeats_per_seed() {
    let run = |seed| {
        let mut e = env_with(Disturbance {
            position_noise_m: 10.0,
            ..Default::default()
        });
        e.reset(seed);
        // 8 m/s for 100 steps stays on the first leg.
        e.stage(&[(0, 100.0, 8.0), (1, 700.0, 8.0)]);
        let mut errors = Vec::new();
        for _ in 0..100 {
            step_all(&mut e, Action::Hold);
            let truth = (e.aircraft()[0].pos - e.aircraft()[1].pos).norm();
            errors.push(e.front_intruders(0)[0].dist - truth);
        }
        errors
    };
    let a = run(5);
    assert_eq!(a, run(5), "same seed, same noise");
    assert_ne!(a, run(6));
    let rms = (a.iter().map(|x| x * x).sum::<f64>() / a.len() as f64).sqrt();
    // Along the shared leg the distance error is one axis of the 2-D error: σ = 10 m.
    assert!((7.0..13.0).contains(&rms), "rms distance error {rms}");
}

#[test]
fn a_command_delay_flies_each_command_that_many_steps_late() {
    let mut e = env_with(Disturbance {
        command_delay_steps: 1,
        ..Default::default()
    });
    e.reset(1);
    e.stage(&[(0, 1000.0, 20.0)]);
    let a_f = e.config(0).accel_mps2;
    step_all(&mut e, Action::Accelerate);
    assert_eq!(
        e.aircraft()[0].v,
        20.0,
        "the first command is still in flight"
    );
    assert!(
        e.reward_terms(0).action < 0.0,
        "the decided command is what is penalised"
    );
    step_all(&mut e, Action::Hold);
    assert!((e.aircraft()[0].v - (20.0 + 3.0 * a_f)).abs() < 1e-9);
    step_all(&mut e, Action::Hold);
    assert!((e.aircraft()[0].v - (20.0 + 3.0 * a_f)).abs() < 1e-9);
}

#[test]
fn wind_changes_ground_speed_and_not_airspeed() {
    let mut e = env_with(Disturbance {
        wind_mps: 8.0,
        ..Default::default()
    });
    e.reset(3);
    let w = e.route_wind(0);
    assert!(w != 0.0 && w.abs() <= 8.0);
    e.stage(&[(0, 1000.0, 20.0)]);
    step_all(&mut e, Action::Hold);
    let a = e.aircraft()[0];
    assert_eq!(a.v, 20.0);
    assert!((a.s - (1000.0 + 3.0 * (20.0 + w))).abs() < 1e-9);
}

#[test]
fn a_headwind_above_the_airspeed_holds_the_aircraft_in_place() {
    let mut e = env_with(Disturbance {
        wind_mps: 30.0,
        ..Default::default()
    });
    let r = (0..200)
        .find(|&seed| {
            e.reset(seed);
            e.route_wind(0) < -25.0
        })
        .unwrap();
    e.reset(r);
    e.stage(&[(0, 1000.0, 20.0)]);
    step_all(&mut e, Action::Hold);
    assert_eq!(e.aircraft()[0].s, 1000.0);
    assert!(e.aircraft()[0].v >= 20.0 - 1e-9);
}

#[test]
fn disturbed_episodes_repeat_per_seed_and_differ_from_exact_ones() {
    let d = Disturbance {
        position_noise_m: 20.0,
        observation_delay_steps: 1,
        command_delay_steps: 1,
        wind_mps: 3.0,
        extrapolate: false,
    };
    let run = |d: Disturbance, seed| {
        let mut e = env_with(d);
        let mut p: Vec<Box<dyn Policy>> = vec![
            Box::new(RulePolicy::new(RuleParams::default())),
            Box::new(RulePolicy::new(RuleParams::default())),
        ];
        let rec = Runner::default().run(&mut e, &mut p, 0, seed);
        format!("{rec:?}")
    };
    assert_eq!(run(d, 11), run(d, 11));
    assert_ne!(run(d, 11), run(Disturbance::default(), 11));
}

#[test]
fn sampled_detection_misses_a_crossing_between_samples_that_exact_detection_sees() {
    for (sample, nmacs) in [(None, 1), (Some(3.0), 0), (Some(1.0), 1)] {
        let sc = Scenario::frisco().with_detection_sample(sample).unwrap();
        let sc = Arc::new(sc);
        let cfg = vec![sc.config("X").unwrap(), sc.config("X").unwrap()];
        let mut e = Env::new(sc, cfg);
        let v = 44.88;
        let s_in = e.scenario().routes[0].geom.cum[2];
        // Aircraft 0 reaches WP9 at t = 1 s, aircraft 5 (crossing) at t = 2 s.
        e.stage(&[(0, s_in - v, v), (5, s_in - 2.0 * v, v)]);
        step_all(&mut e, Action::Hold);
        assert_eq!(e.step_nmacs().len(), nmacs, "sampling every {sample:?} s");
    }
}

#[test]
fn disturbance_levels_out_of_range_are_refused_naming_the_field() {
    let text =
        skysep_sim::scenario::FRISCO_TOML.to_string() + "\n[disturbance]\nposition_noise_m = -3\n";
    let err = Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
    assert!(err.contains("disturbance.position_noise_m"), "{err}");
    let text = skysep_sim::scenario::FRISCO_TOML.to_string() + "\n[disturbance]\nnoise = 3\n";
    let err = Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
    assert!(err.contains("noise"), "{err}");
    let ok = skysep_sim::scenario::FRISCO_TOML.to_string()
        + "\n[disturbance]\nposition_noise_m = 10\nobservation_delay_steps = 1\n";
    let sc = Scenario::from_toml_str(&ok, "t").unwrap();
    assert_eq!(sc.disturbance.observation_delay_steps, 1);
    // Recorded in the scenario a run writes, and read back the same.
    let again = Scenario::from_toml_str(&sc.to_toml(), "again").unwrap();
    assert_eq!(again.disturbance, sc.disturbance);
}

#[test]
fn in_wind_an_aircraft_launches_at_the_initial_ground_speed() {
    let mut e = env_with(Disturbance {
        wind_mps: 5.0,
        ..Default::default()
    });
    e.reset(9);
    let w = e.route_wind(0);
    assert!(w != 0.0);
    while e.aircraft()[0].status != skysep_sim::Status::Active {
        step_all(&mut e, Action::Hold);
    }
    // It spawned inside the last step and has not acted: its ground speed is the launch speed.
    assert!((e.aircraft()[0].v + w - 20.0).abs() < 1e-9);
}
