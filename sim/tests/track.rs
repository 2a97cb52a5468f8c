//! A tracked episode (`Runner::run_tracked`, the replays' recording) is the same episode as an
//! untracked one, and its track draws every aircraft only while it flies.

use std::sync::Arc;

use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};
use skysep_sim::rollout::Runner;
use skysep_sim::{Env, Outcome, Scenario};

/// Frisco with random fleets on X and Y.
fn random_episode() -> (Env, Vec<Box<dyn skysep_sim::policy::Policy>>) {
    let sc = Arc::new(Scenario::frisco());
    let configs: Vec<_> = ["X", "Y"]
        .iter()
        .map(|c| sc.config(c).expect("frisco has X and Y"))
        .collect();
    let policies = ["random:X", "random:Y"]
        .iter()
        .map(|s| {
            s.parse::<PolicySpec>()
                .expect("spec")
                .build(RuleParams::default(), None, ActionMode::Greedy)
                .expect("random builds")
        })
        .collect();
    (Env::new(sc, configs), policies)
}

fn tracked(seed: u64) -> (skysep_sim::metrics::EpisodeRecord, skysep_sim::track::Track) {
    let (mut env, mut policies) = random_episode();
    Runner::default().run_tracked(&mut env, &mut policies, 0, seed)
}

#[test]
fn a_tracked_episode_has_the_same_record_as_an_untracked_one() {
    let (mut env, mut policies) = random_episode();
    let plain = Runner::default().run(&mut env, &mut policies, 0, 7);
    let (rec, _) = tracked(7);
    assert_eq!(plain, rec);
}

#[test]
fn a_track_has_a_frame_per_step_and_every_outcome_and_nmac_of_its_record() {
    let (rec, track) = tracked(3);
    assert_eq!(track.frames.len(), rec.steps as usize + 1);
    assert!(track.frames.last().is_some_and(|f| f.aircraft.is_empty()));
    assert_eq!(track.nmacs, rec.nmac_events);
    let arrived = track
        .aircraft
        .iter()
        .filter(|a| a.outcome == Some(Outcome::Success))
        .count() as u32;
    assert_eq!(arrived, rec.successes());
    for f in &track.frames {
        for p in &f.aircraft {
            let a = &track.aircraft[p.id];
            assert!(
                a.spawn_s <= f.t_s + 1e-9,
                "aircraft {} drawn before its spawn",
                p.id
            );
            assert!(
                a.end_s.is_some_and(|e| e >= f.t_s),
                "aircraft {} drawn after its end",
                p.id
            );
            assert!(
                p.observed
                    .iter()
                    .all(|&j| j != p.id && j < track.aircraft.len())
            );
        }
    }
}

#[test]
fn a_speed_profile_stays_within_the_fleets_speed_bounds() {
    let (_, track) = tracked(5);
    let sc = Scenario::frisco();
    for (id, a) in track.aircraft.iter().enumerate() {
        let cfg = sc.config(["X", "Y"][a.fleet]).expect("config");
        let prof = track.speed_profile(id);
        if prof.is_empty() {
            // Only an aircraft removed before its first decision step is in no frame.
            let first = (a.spawn_s / track.dt_s).ceil() * track.dt_s;
            assert!(
                a.end_s.is_some_and(|e| e <= first + 1e-9),
                "aircraft {id} never drawn"
            );
        }
        for (_, v) in prof {
            assert!(v >= cfg.speed_min_mps - 1e-9 && v <= cfg.speed_max_mps + 1e-9);
        }
    }
}
