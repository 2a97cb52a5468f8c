//! Which company flies which scenario fleet slot in an episode.

use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;

use crate::spec::Pairing;

/// Company index for each of `slots` slots in episode `episode` with seed `seed`.
pub fn pair(rule: Pairing, companies: usize, slots: usize, episode: u64, seed: u64) -> Vec<usize> {
    match rule {
        Pairing::Fixed => (0..slots).collect(),
        Pairing::RoundRobin => (0..slots)
            .map(|s| (episode as usize + s) % companies.max(1))
            .collect(),
        Pairing::RandomPairs => {
            let mut rng = ChaCha8Rng::seed_from_u64(skysep_sim::seed::pairing(seed));
            sample(&mut rng, companies, slots.min(companies)).into_vec()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_pairing_is_the_identity() {
        assert_eq!(pair(Pairing::Fixed, 2, 2, 7, 1), vec![0, 1]);
    }

    #[test]
    fn random_pairs_are_distinct_cover_everyone_and_repeat_per_seed() {
        let mut seen = [[0u32; 3]; 2];
        for e in 0..600 {
            let p = pair(Pairing::RandomPairs, 3, 2, e, e * 7919);
            assert_eq!(p.len(), 2);
            assert_ne!(p[0], p[1]);
            assert_eq!(p, pair(Pairing::RandomPairs, 3, 2, e, e * 7919));
            seen[0][p[0]] += 1;
            seen[1][p[1]] += 1;
        }
        // Every company flies every slot often (expected 200 each).
        assert!(seen.iter().flatten().all(|&c| c > 140), "{seen:?}");
    }

    #[test]
    fn round_robin_rotates() {
        assert_eq!(pair(Pairing::RoundRobin, 3, 2, 0, 0), vec![0, 1]);
        assert_eq!(pair(Pairing::RoundRobin, 3, 2, 2, 0), vec![2, 0]);
    }
}
