//! Every seed skysep derives, in one place: the same base seed gives the same episodes,
//! policies, networks and minibatch orders on any machine, in any process layout.
//!
//! Each derivation is a named stream of [`derive`]; changing a stream constant changes every
//! result that depends on it, so they are fixed here and nowhere else.

/// Derives an independent seed from a base seed and a stream index (SplitMix64 finaliser).
pub fn derive(base: u64, stream: u64) -> u64 {
    let mut z = base ^ stream.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stream of evaluation seeds, disjoint from training's.
const EVAL_STREAM: u64 = 0xE7A1_0000_0000_0001;
/// Stream of training seeds.
const TRAIN_STREAM: u64 = 0x7EA1_0000_0000_0002;
/// Stream of a learner's network initialisation.
const NET_INIT_STREAM: u64 = 0x1417;
/// Offset of the per-fleet trainer streams of a run.
const TRAINER_STREAM: u64 = 100;
/// Stream of validation seeds (checkpoint selection), disjoint from training's and evaluation's.
const VALIDATION_STREAM: u64 = 0x7A11_0000_0000_0004;
/// Stream of an episode's disturbance draws (noise, winds).
const DISTURBANCE_STREAM: u64 = 0xD157_0000_0000_0003;
/// Stream of demonstration episodes (imitation's warm start), disjoint from the others.
const DEMO_STREAM: u64 = 0xDE30_0000_0000_0005;
/// Stream of the minibatch order of imitation (a trainer's PPO updates use its versions).
const IMITATION_ORDER_STREAM: u64 = 0x1A17_0000_0000_0006;
/// Stream of an episode's draw from its scenario's traffic mix.
const TRAFFIC_STREAM: u64 = 0x7AF1_0000_0000_0007;
/// Stream of a rare-event estimate's episodes, disjoint from evaluation's: a stage's
/// episodes are independent of plain Monte Carlo's of the same base seed.
const RARE_STREAM: u64 = 0x5A4E_0000_0000_0008;
/// Stream of a rare-event estimate's proposal draws.
const PROPOSAL_STREAM: u64 = 0x960F_0000_0000_0009;
/// Mixed into an episode seed for the company-to-slot draw.
const PAIRING_MIX: u64 = 0x9A1E_D0C5_0000_0001;

/// The draw that picks the multiple of a traffic mix an episode of `seed` flies.
pub fn traffic_draw(seed: u64) -> u64 {
    derive(seed, TRAFFIC_STREAM)
}

/// Seed of evaluation episode `i` of a run with base seed `base`.
pub fn eval_episode(base: u64, i: u64) -> u64 {
    derive(derive(base, EVAL_STREAM), i)
}

/// Seed of episode `i` of stage `stage` of a rare-event estimate with base seed `base`
/// (its noise and its policies' draws; the proposal draws its launch slots and winds).
pub fn rare_episode(base: u64, stage: u64, i: u64) -> u64 {
    derive(derive(derive(base, RARE_STREAM), stage), i)
}

/// Seed of the proposal's draws in stage `stage` of a rare-event estimate with base seed
/// `base`.
pub fn proposal(base: u64, stage: u64) -> u64 {
    derive(derive(base, PROPOSAL_STREAM), stage)
}

/// Seed of training episode `i` of a run with base seed `base`.
pub fn train_episode(base: u64, i: u64) -> u64 {
    derive(derive(base, TRAIN_STREAM), i)
}

/// Seed of demonstration episode `i` of a warm start with base seed `base`.
pub fn demo_episode(base: u64, i: u64) -> u64 {
    derive(derive(base, DEMO_STREAM), i)
}

/// Seed of the minibatch shuffles of a trainer's imitation.
pub fn imitation_order(trainer: u64) -> u64 {
    derive(trainer, IMITATION_ORDER_STREAM)
}

/// Seed with which fleet `f`'s policy is reset for the episode with seed `episode`.
pub fn policy(episode: u64, f: usize) -> u64 {
    derive(episode, 1 + f as u64)
}

/// Seed of fleet `f`'s trainer in a run with base seed `base`.
pub fn trainer(base: u64, f: usize) -> u64 {
    derive(base, TRAINER_STREAM + f as u64)
}

/// Seed of a trainer's initial network weights.
pub fn net_init(trainer: u64) -> u64 {
    derive(trainer, NET_INIT_STREAM)
}

/// Seed of the minibatch shuffle of the update that starts at policy `version`.
pub fn minibatch_order(trainer: u64, version: u64) -> u64 {
    derive(trainer, version)
}

/// Base seed of the validation episodes of a run with base seed `base`: validation episode
/// `i` has seed `eval_episode(validation_base(base), i)`.
pub fn validation_base(base: u64) -> u64 {
    derive(base, VALIDATION_STREAM)
}

/// Seed of the disturbance draws of the episode with seed `episode`.
pub fn disturbance(episode: u64) -> u64 {
    derive(episode, DISTURBANCE_STREAM)
}

/// Seed of the random company-to-slot draw of the episode with seed `episode`.
pub fn pairing(episode: u64) -> u64 {
    episode ^ PAIRING_MIX
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_and_evaluation_seeds_never_meet_in_the_first_hundred_thousand() {
        let train: std::collections::HashSet<u64> =
            (0..100_000).map(|i| train_episode(0, i)).collect();
        assert!((0..100_000).all(|i| !train.contains(&eval_episode(0, i))));
    }

    #[test]
    fn validation_seeds_meet_neither_training_nor_evaluation_seeds() {
        let val: std::collections::HashSet<u64> = (0..10_000)
            .map(|i| eval_episode(validation_base(0), i))
            .collect();
        assert!((0..100_000).all(|i| !val.contains(&train_episode(0, i))));
        assert!((0..100_000).all(|i| !val.contains(&eval_episode(0, i))));
    }

    #[test]
    fn demonstration_seeds_meet_no_evaluation_or_validation_seed() {
        let demo: std::collections::HashSet<u64> =
            (0..10_000).map(|i| demo_episode(0, i)).collect();
        assert!((0..100_000).all(|i| !demo.contains(&eval_episode(0, i))));
        assert!((0..10_000).all(|i| !demo.contains(&eval_episode(validation_base(0), i))));
    }

    #[test]
    fn derivations_are_pinned() {
        // Every recorded result (docs/results) depends on these values.
        assert_eq!(derive(0, 0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(policy(5, 0), derive(5, 1));
        assert_eq!(trainer(3, 1), derive(3, 101));
        assert_eq!(net_init(9), derive(9, 0x1417));
    }
}
