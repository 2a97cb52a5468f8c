//! The episode set-up (`sim::setup`): it flies what a hand-built environment and policy set
//! fly, applies the progress weights, and refuses what cannot be flown, naming the slot.

use std::sync::Arc;

use skysep_sim::policy::{ActionMode, Policy, PolicyKind, PolicySpec, RuleParams, SpecError};
use skysep_sim::rollout::Runner;
use skysep_sim::setup::{EpisodeSetup, SetupError};
use skysep_sim::{Env, Scenario};

/// Why a set-up was refused (the built policies have no Debug, so no `unwrap_err`).
fn refused(s: &EpisodeSetup) -> SetupError {
    s.build().err().expect("refused")
}

fn frisco() -> Arc<Scenario> {
    Arc::new(Scenario::frisco())
}

fn rule_vs_random(sc: &Arc<Scenario>) -> EpisodeSetup {
    EpisodeSetup::new(Arc::clone(sc), RuleParams::default())
        .slot(
            PolicySpec::new(PolicyKind::RuleBased, "X"),
            None,
            ActionMode::Greedy,
        )
        .slot(
            PolicySpec::new(PolicyKind::Random, "Y"),
            None,
            ActionMode::Greedy,
        )
}

#[test]
fn a_setup_flies_the_episode_a_hand_built_env_and_policies_fly() {
    let sc = frisco();
    let setup = rule_vs_random(&sc);
    let (mut env, mut pols) = setup.build().unwrap();
    let a = Runner::default().run(&mut env, &mut pols, 3, 17);
    let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
    let mut env = Env::new(Arc::clone(&sc), configs);
    let mut pols: Vec<Box<dyn Policy>> = vec![
        PolicySpec::new(PolicyKind::RuleBased, "X")
            .build(RuleParams::default(), None, ActionMode::Greedy)
            .unwrap(),
        PolicySpec::new(PolicyKind::Random, "Y")
            .build(RuleParams::default(), None, ActionMode::Greedy)
            .unwrap(),
    ];
    let b = Runner::default().run(&mut env, &mut pols, 3, 17);
    assert_eq!(a, b);
}

#[test]
fn progress_weights_change_the_episodes_rewards() {
    let mut shaped = Scenario::frisco();
    shaped.reward.psi_progress = 1.0;
    let sc = Arc::new(shaped);
    let plain = rule_vs_random(&sc);
    let weighted = rule_vs_random(&sc).with_progress_scales(vec![4.0, 0.25]);
    let run = |s: &EpisodeSetup| {
        let (mut env, mut pols) = s.build().unwrap();
        Runner::default().run(&mut env, &mut pols, 0, 5)
    };
    assert_ne!(run(&plain), run(&weighted));
    assert_eq!(run(&weighted), run(&weighted.clone()));
}

#[test]
fn a_wrong_slot_count_an_unknown_config_missing_weights_or_scales_are_refused() {
    let sc = frisco();
    let one = EpisodeSetup::new(Arc::clone(&sc), RuleParams::default()).slot(
        PolicySpec::new(PolicyKind::RuleBased, "X"),
        None,
        ActionMode::Greedy,
    );
    assert!(matches!(
        refused(&one),
        SetupError::Slots { got: 1, want: 2 }
    ));
    let unknown = one.clone().slot(
        PolicySpec::new(PolicyKind::RuleBased, "Z"),
        None,
        ActionMode::Greedy,
    );
    let e = refused(&unknown);
    assert!(
        e.to_string()
            .starts_with("fleet slot 1: unknown aircraft configuration `Z`"),
        "{e}"
    );
    let unweighted = one.clone().slot(
        PolicySpec::new(PolicyKind::Ppoa2c, "Y"),
        None,
        ActionMode::Greedy,
    );
    assert!(matches!(
        refused(&unweighted),
        SetupError::Spec {
            slot: 1,
            source: SpecError::NoWeights { .. }
        }
    ));
    let scales = rule_vs_random(&sc).with_progress_scales(vec![1.0]);
    assert!(matches!(
        refused(&scales),
        SetupError::ProgressScales { got: 1, want: 2 }
    ));
}
