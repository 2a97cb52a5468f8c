//! The hand-written CPU pass (`fused`) against libtorch autograd: same loss, same gradient,
//! same update, up to float reassociation.

#![allow(clippy::unwrap_used)]

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skysep_learner::fused::{self, FlatLayout, LossConfig, Minibatch, Workspace};
use skysep_learner::net::{PackedObs, Ppoa2cNet, tensor_to_vec};
use skysep_learner::ppo::{LossTerms, ppo_loss};
use skysep_learner::{Batch, PpoConfig, Trainer};
use skysep_sim::model::NetSpec;
use tch::{Device, Kind, Tensor};

/// A minibatch with 0, 1, 2, 5 and 19 intruders per sample and old log-probabilities far
/// enough from the new ones that some ratios are clipped.
fn minibatch(net: &Ppoa2cNet, b: usize, seed: u64) -> Minibatch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut mb = Minibatch::default();
    mb.clear();
    mb.b = b;
    for i in 0..b {
        let k = [0, 1, 2, 5, 19][i % 5];
        mb.own
            .extend((0..4).map(|_| rng.random_range(-1.5f32..1.5)));
        mb.intr
            .extend((0..4 * k).map(|_| rng.random_range(-1.5f32..1.5)));
        mb.starts.push(mb.starts[i] + k);
        mb.actions.push(rng.random_range(0..3));
        mb.adv.push(rng.random_range(-2.0f32..2.0));
        mb.ret.push(rng.random_range(-1.0f32..1.0));
    }
    // Old log-probabilities: the current ones, shifted by up to ±0.5 (ratios 0.6–1.6).
    let logits = forward(net, &mb).0.log_softmax(-1, Kind::Float);
    let acts = Tensor::from_slice(&mb.actions.iter().map(|&a| a as i64).collect::<Vec<_>>());
    let logp = tensor_to_vec(&logits.gather(1, &acts.unsqueeze(1), false));
    mb.old_logp = logp
        .iter()
        .map(|l| l + rng.random_range(-0.5f32..0.5))
        .collect();
    mb
}

fn packed(mb: &Minibatch) -> PackedObs {
    let counts: Vec<i64> = mb.starts.windows(2).map(|w| (w[1] - w[0]) as i64).collect();
    let owner: Vec<i64> = (0..mb.b)
        .flat_map(|i| std::iter::repeat_n(i as i64, mb.starts[i + 1] - mb.starts[i]))
        .collect();
    PackedObs {
        own: Tensor::from_slice(&mb.own).view([mb.b as i64, 4]),
        intr: Tensor::from_slice(&mb.intr).view([mb.starts[mb.b] as i64, 4]),
        owner: Tensor::from_slice(&owner),
        counts: Tensor::from_slice(&counts),
    }
}

fn forward(net: &Ppoa2cNet, mb: &Minibatch) -> (Tensor, Tensor) {
    net.forward_packed(&net.params(), &packed(mb))
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn gradient_and_loss_match_autograd() {
    tch::set_num_threads(1);
    let spec = NetSpec::default();
    let cfg = PpoConfig {
        entropy: 0.01,
        ..PpoConfig::default()
    };
    for seed in 0..3 {
        let net = Ppoa2cNet::new(spec, 7 + seed, Device::Cpu);
        let mut mb = minibatch(&net, 203, seed);
        if seed == 2 {
            // Importance weights on the advantages (off-policy batches).
            mb.weight = (0..mb.b).map(|i| 0.25 + (i % 4) as f32 * 0.25).collect();
        }
        let weight = (!mb.weight.is_empty()).then(|| Tensor::from_slice(&mb.weight));
        // Autograd.
        let (logits, value) = forward(&net, &mb);
        let acts: Vec<i64> = mb.actions.iter().map(|&a| a as i64).collect();
        let LossTerms {
            loss,
            policy_loss,
            value_loss,
            entropy,
            ratio,
            ..
        } = ppo_loss(
            &cfg,
            &logits,
            &value,
            &Tensor::from_slice(&acts).unsqueeze(1),
            &Tensor::from_slice(&mb.old_logp),
            &Tensor::from_slice(&mb.adv),
            &Tensor::from_slice(&mb.ret),
            weight.as_ref(),
        );
        loss.backward();
        let want = tensor_to_vec(&net.flat.grad());
        let clipped = tensor_to_vec(&(&ratio - 1.0).abs().gt(cfg.clip).to_kind(Kind::Float));
        let clip_frac = clipped.iter().sum::<f32>() / clipped.len() as f32;
        assert!(clip_frac > 0.1 && clip_frac < 0.9, "{clip_frac}");
        // Fused.
        let lay = FlatLayout::new(spec);
        let params = tensor_to_vec(&net.flat);
        let mut grad = vec![f32::NAN; lay.len()];
        let lc = LossConfig {
            clip: cfg.clip as f32,
            entropy: cfg.entropy as f32,
            value_coef: cfg.value_coef as f32,
            normalize_advantages: true,
        };
        let st = fused::loss_and_grad(
            &params,
            &lay,
            &mb,
            &lc,
            &mut Workspace::default(),
            &mut grad,
        );
        let scale = want.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        let diff = max_abs_diff(&grad, &want);
        assert!(scale > 1e-3, "degenerate gradient {scale}");
        assert!(
            diff <= 1e-5 * scale.max(1.0),
            "seed {seed}: gradient differs by {diff} (largest component {scale})"
        );
        let scalar = |t: &Tensor| t.double_value(&[]);
        for (got, want, what) in [
            (st[0], scalar(&policy_loss), "policy loss"),
            (st[1], scalar(&value_loss), "value loss"),
            (st[2], scalar(&entropy), "entropy"),
            (st[4], clip_frac as f64, "clip fraction"),
        ] {
            assert!((got - want).abs() < 1e-5, "{what}: {got} vs {want}");
        }
    }
}

fn batch(seed: u64) -> Batch {
    common::random_batch(seed, 14, 30..90, 5)
}

#[test]
fn updates_match_autograd() {
    tch::set_num_threads(1);
    let cfg = PpoConfig {
        minibatch: 256,
        epochs: 3,
        ..PpoConfig::default()
    };
    let mut a = Trainer::new(NetSpec::default(), cfg, 3, Device::Cpu);
    let mut b = Trainer::new(NetSpec::default(), cfg, 3, Device::Cpu);
    let before = tensor_to_vec(&a.net.flat);
    for v in 0..2 {
        let batch = batch(v);
        assert!(
            batch.len() > 2 * cfg.minibatch,
            "want a partial last minibatch"
        );
        let sa = a.update_fused(&batch);
        let sb = b.update_autograd(&batch);
        for (x, y, what) in [
            (sa.policy_loss, sb.policy_loss, "policy loss"),
            (sa.value_loss, sb.value_loss, "value loss"),
            (sa.entropy, sb.entropy, "entropy"),
            (sa.approx_kl, sb.approx_kl, "kl"),
            (sa.clip_frac, sb.clip_frac, "clip fraction"),
        ] {
            assert!((x - y).abs() < 1e-5, "update {v}: {what} {x} vs {y}");
        }
    }
    assert_eq!((a.version, a.adam.t), (b.version, b.adam.t));
    let (pa, pb) = (tensor_to_vec(&a.net.flat), tensor_to_vec(&b.net.flat));
    let moved = max_abs_diff(&pa, &before);
    let diff = max_abs_diff(&pa, &pb);
    assert!(moved > 1e-4, "weights hardly moved: {moved}");
    assert!(diff <= 1e-5, "weights differ by {diff} (moved {moved})");
    let (ma, mb) = (tensor_to_vec(&a.adam.m), tensor_to_vec(&b.adam.m));
    assert!(max_abs_diff(&ma, &mb) <= 1e-6);
}
