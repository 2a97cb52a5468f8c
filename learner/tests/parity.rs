//! The actors' pure-Rust inference computes what the learner's libtorch network computes
//! (its packed forward, the one training differentiates).

#![allow(clippy::unwrap_used)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skysep_learner::Ppoa2cNet;
use skysep_learner::net::{PackedObs, tensor_to_vec};
use skysep_sim::model::NetSpec;
use skysep_sim::policy::ppoa2c::{Ppoa2cWeights, Workspace};
use tch::{Device, Tensor};

const K: usize = 19;

fn check(spec: NetSpec, seed: u64) {
    let net = Ppoa2cNet::new(spec, seed, Device::Cpu);
    let weights = Ppoa2cWeights::from_safetensors(&net.to_safetensors(3).unwrap()).unwrap();
    assert_eq!(weights.version, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Batches mixing 0, 1 and 19 real intruders.
    let counts: Vec<usize> = (0..24)
        .map(|i| [0, 1, K, rng.random_range(0..K)][i % 4])
        .collect();
    let b = counts.len();
    let own: Vec<[f32; 4]> = (0..b)
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
        .collect();
    let intr: Vec<Vec<[f32; 4]>> = counts
        .iter()
        .map(|&c| {
            (0..c)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect()
        })
        .collect();
    let flat_own: Vec<f32> = own.iter().flatten().copied().collect();
    // The packed form training uses: the real intruders back to back, each row's sample.
    let rows: Vec<f32> = intr.iter().flatten().flatten().copied().collect();
    let owner: Vec<i64> = (0..b)
        .flat_map(|r| std::iter::repeat_n(r as i64, counts[r]))
        .collect();
    let packed = PackedObs {
        own: Tensor::from_slice(&flat_own).view([b as i64, 4]),
        intr: Tensor::from_slice(&rows).view([owner.len() as i64, 4]),
        owner: Tensor::from_slice(&owner),
        counts: Tensor::from_slice(&counts.iter().map(|&c| c as i64).collect::<Vec<_>>()),
    };
    let (logits, values) = tch::no_grad(|| net.forward_packed(&net.params(), &packed));
    let (want_l, want_v) = (tensor_to_vec(&logits), tensor_to_vec(&values));
    let lists: Vec<&[[f32; 4]]> = intr.iter().map(Vec::as_slice).collect();
    let (mut got_l, mut got_v) = (Vec::new(), Vec::new());
    weights.forward(
        &own,
        &lists,
        &mut Workspace::default(),
        &mut got_l,
        &mut got_v,
    );
    let max_l = got_l
        .iter()
        .zip(&want_l)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    let max_v = got_v
        .iter()
        .zip(&want_v)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        max_l <= 1e-5 && max_v <= 1e-5,
        "{spec:?}: max |Δlogit| {max_l:e}, max |Δvalue| {max_v:e}"
    );
}

#[test]
fn pure_rust_inference_matches_libtorch() {
    for seed in 0..5 {
        check(NetSpec::default(), seed);
    }
}

#[test]
fn other_network_sizes_match_too() {
    check(
        NetSpec {
            embed: 32,
            hidden: 96,
        },
        9,
    );
}
