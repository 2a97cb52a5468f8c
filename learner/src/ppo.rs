//! PPO-clip training of one fleet's PPOA2C policy: GAE, minibatch epochs, Adam.

use std::time::Instant;

use rand::{SeedableRng, seq::SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use skysep_sim::model::FEATURES;
use skysep_sim::model::NetSpec;
use skysep_sim::seed;
use skysep_sim::trajectory::Transitions;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::fused::{self, AdamBuffers, FlatLayout, LossConfig, Minibatch, Workspace};
use crate::net::{PackedObs, Ppoa2cNet};

/// Training hyperparameters (the study's defaults, docs/study.md#5-policies; docs/learning.md says what we
/// changed and why).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ.
    pub lambda: f64,
    /// PPO clip ε.
    pub clip: f64,
    /// Entropy bonus β.
    pub entropy: f64,
    /// Weight of the value loss (return − V)².
    pub value_coef: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Minibatch size.
    pub minibatch: usize,
    /// Epochs per update.
    pub epochs: usize,
    /// Global gradient-norm clip (0 disables).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch.
    pub normalize_advantages: bool,
    /// Anneal the learning rate linearly from `lr` to 0 over this many updates (0: constant).
    /// Each PPO update here is 8 epochs on one episode, so the policy moves every episode;
    /// annealing lets the last one settle instead of stopping wherever the last step took it.
    pub lr_anneal_updates: u64,
}

impl PpoConfig {
    /// The learning rate of update `v` (0-based).
    pub fn lr_at(&self, v: u64) -> f64 {
        if self.lr_anneal_updates == 0 {
            self.lr
        } else {
            self.lr * (1.0 - v as f64 / self.lr_anneal_updates as f64).max(0.0)
        }
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.2,
            entropy: 1e-3,
            value_coef: 0.5,
            lr: 1e-4,
            minibatch: 512,
            epochs: 8,
            max_grad_norm: 0.5,
            normalize_advantages: true,
            lr_anneal_updates: 0,
        }
    }
}

/// Advantages and returns of one aircraft's whole flight from its `reward` and `value`
/// columns (it ends terminal: arrival, NMAC or truncation all remove the aircraft, so
/// nothing is bootstrapped past the last step), written into `adv` and `ret`.
pub fn gae(
    reward: &[f32],
    value: &[f32],
    gamma: f64,
    lambda: f64,
    adv: &mut [f32],
    ret: &mut [f32],
) {
    let mut next_value = 0.0f64;
    let mut acc = 0.0f64;
    for t in (0..reward.len()).rev() {
        let delta = reward[t] as f64 + gamma * next_value - value[t] as f64;
        acc = delta + gamma * lambda * acc;
        adv[t] = acc as f32;
        ret[t] = (acc + value[t] as f64) as f32;
        next_value = value[t] as f64;
    }
}

/// What one update trains on: a fleet's committed transitions, as they arrived (see
/// [`skysep_sim::trajectory`]), with the two columns training adds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// The transitions.
    pub transitions: Transitions,
    /// Row t's intruders are `intruder_starts[t]..intruder_starts[t + 1]`.
    pub intruder_starts: Vec<usize>,
    /// GAE advantage of each row.
    pub adv: Vec<f32>,
    /// Return (advantage + value) of each row.
    pub ret: Vec<f32>,
}

impl Batch {
    /// The batch of these transitions, with GAE per flight under `cfg`'s γ and λ.
    pub fn new(transitions: Transitions, cfg: &PpoConfig) -> Self {
        let n = transitions.len();
        let (mut adv, mut ret) = (vec![0.0f32; n], vec![0.0f32; n]);
        for r in transitions.flights() {
            gae(
                &transitions.reward[r.clone()],
                &transitions.value[r.clone()],
                cfg.gamma,
                cfg.lambda,
                &mut adv[r.clone()],
                &mut ret[r],
            );
        }
        Self {
            intruder_starts: transitions.intruder_starts(),
            transitions,
            adv,
            ret,
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.transitions.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    /// Intruder features of sample `i` (`F` per intruder).
    pub fn intruders(&self, i: usize) -> &[f32] {
        let (a, b) = (self.intruder_starts[i], self.intruder_starts[i + 1]);
        &self.transitions.intruders[a * FEATURES..b * FEATURES]
    }
}

/// The epoch loop both update paths share: `cfg.epochs` passes over a fresh shuffle (seeded
/// by `seed`) of `n` samples, each cut into minibatches of `cfg.minibatch` handed to `step`
/// as sample indices. Returns the number of minibatches.
fn for_each_minibatch(
    n: usize,
    cfg: &PpoConfig,
    seed: u64,
    mut step: impl FnMut(&[usize]),
) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx: Vec<usize> = (0..n).collect();
    let mut count = 0;
    for _ in 0..cfg.epochs {
        idx.shuffle(&mut rng);
        for chunk in idx.chunks(cfg.minibatch.max(1)) {
            step(chunk);
            count += 1;
        }
    }
    count
}

/// The PPO loss of one minibatch and the terms it is made of.
pub struct LossTerms {
    /// policy_loss + value_coef · value_loss − entropy_coef · entropy.
    pub loss: Tensor,
    /// Clipped surrogate loss.
    pub policy_loss: Tensor,
    /// (return − V)².
    pub value_loss: Tensor,
    /// Mean policy entropy.
    pub entropy: Tensor,
    /// Log-probability of each taken action `[B]`.
    pub logp: Tensor,
    /// New over old probability of each taken action `[B]`.
    pub ratio: Tensor,
}

/// PPO-clip loss with entropy bonus and value loss from the network's `logits` `[B, 3]`
/// and `value` `[B]`; `actions` is `[B, 1]` int64.
pub fn ppo_loss(
    cfg: &PpoConfig,
    logits: &Tensor,
    value: &Tensor,
    actions: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    ret: &Tensor,
) -> LossTerms {
    let c = cfg.clip;
    let logp_all = logits.log_softmax(-1, Kind::Float);
    let logp = logp_all.gather(1, actions, false).squeeze_dim(1);
    let a = if cfg.normalize_advantages && adv.size()[0] > 1 {
        (adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8)
    } else {
        adv.shallow_clone()
    };
    let ratio = (&logp - old_logp).exp();
    let surr = (&ratio * &a).minimum(&(ratio.clamp(1.0 - c, 1.0 + c) * &a));
    let policy_loss = -surr.mean(Kind::Float);
    let entropy = -(logp_all.exp() * &logp_all)
        .sum_dim_intlist(-1, false, Kind::Float)
        .mean(Kind::Float);
    let value_loss = (ret - value).square().mean(Kind::Float);
    let loss = &policy_loss + cfg.value_coef * &value_loss - cfg.entropy * &entropy;
    LossTerms {
        loss,
        policy_loss,
        value_loss,
        entropy,
        logp,
        ratio,
    }
}

/// What one update did (means over its minibatches).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct UpdateStats {
    /// Samples trained on.
    pub samples: usize,
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// (return − V)².
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Approximate KL(old ‖ new), mean of (logp_old − logp_new).
    pub approx_kl: f64,
    /// Fraction of samples whose ratio was clipped.
    pub clip_frac: f64,
    /// Wall time, milliseconds.
    pub ms: f64,
    /// The update was skipped: its loss, gradients or new weights were not finite, so the
    /// weights and optimizer state stayed as they were (the version still advanced).
    pub skipped: bool,
}

/// One fleet's trainable policy: network, optimizer, version.
#[derive(Debug)]
pub struct Trainer {
    /// The network.
    pub net: Ppoa2cNet,
    /// The optimizer.
    pub adam: Adam,
    /// Hyperparameters.
    pub cfg: PpoConfig,
    /// Policy version: the number of updates applied.
    pub version: u64,
    /// Seed of minibatch shuffling (update v shuffles with a seed derived from it and v).
    pub seed: u64,
}

impl Trainer {
    /// A fresh trainer on `device`.
    pub fn new(spec: NetSpec, cfg: PpoConfig, seed: u64, device: Device) -> Self {
        let net = Ppoa2cNet::new(spec, seed::net_init(seed), device);
        let adam = Adam::new(net.numel(), cfg.lr, device);
        Self {
            net,
            adam,
            cfg,
            version: 0,
            seed,
        }
    }

    /// Runs the configured epochs of minibatch PPO on `batch` and bumps the version: on the
    /// CPU with the hand-written pass of [`crate::fused`], elsewhere with libtorch autograd.
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        if self.net.device() == Device::Cpu {
            self.update_fused(batch)
        } else {
            self.update_autograd(batch)
        }
    }

    /// An update that changed nothing: the version advances (lockstep campaigns and policy-lag
    /// accounting wait for it) with the weights as they were.
    fn skip(&mut self, batch: &Batch, start: Instant) -> UpdateStats {
        self.version += 1;
        UpdateStats {
            samples: batch.len(),
            skipped: true,
            ms: start.elapsed().as_secs_f64() * 1e3,
            ..UpdateStats::default()
        }
    }

    /// What [`Trainer::update`] reports, from per-minibatch sums of the five statistics.
    fn finish(
        &mut self,
        batch: &Batch,
        sums: [f64; 5],
        count: usize,
        start: Instant,
    ) -> UpdateStats {
        self.version += 1;
        let mean = |i: usize| sums[i] / count.max(1) as f64;
        UpdateStats {
            samples: batch.len(),
            policy_loss: mean(0),
            value_loss: mean(1),
            entropy: mean(2),
            approx_kl: mean(3),
            clip_frac: mean(4),
            ms: start.elapsed().as_secs_f64() * 1e3,
            skipped: false,
        }
    }

    /// [`Trainer::update`] through the hand-written CPU pass ([`crate::fused`]).
    pub fn update_fused(&mut self, batch: &Batch) -> UpdateStats {
        let start = Instant::now();
        if batch.is_empty() {
            return UpdateStats::default();
        }
        self.adam.lr = self.cfg.lr_at(self.version);
        let lay = FlatLayout::new(self.net.spec);
        let mut params = crate::net::tensor_to_vec(&self.net.flat);
        let mut m = crate::net::tensor_to_vec(&self.adam.m);
        let mut v = crate::net::tensor_to_vec(&self.adam.v);
        let mut grad = vec![0.0f32; lay.len()];
        let lc = LossConfig {
            clip: self.cfg.clip as f32,
            entropy: self.cfg.entropy as f32,
            value_coef: self.cfg.value_coef as f32,
            normalize_advantages: self.cfg.normalize_advantages,
        };
        let t = &batch.transitions;
        let mut ws = Workspace::default();
        let mut mb = Minibatch::default();
        let mut sums = [0.0f64; 5];
        let seed = seed::minibatch_order(self.seed, self.version);
        let t0 = self.adam.t;
        let (cfg, adam) = (self.cfg, &mut self.adam);
        let count = for_each_minibatch(batch.len(), &cfg, seed, |chunk| {
            mb.clear();
            mb.b = chunk.len();
            for &i in chunk {
                mb.own
                    .extend_from_slice(&t.own[i * FEATURES..(i + 1) * FEATURES]);
                let intr = batch.intruders(i);
                mb.intr.extend_from_slice(intr);
                mb.starts
                    .push(mb.starts[mb.starts.len() - 1] + intr.len() / FEATURES);
                mb.actions.push(t.actions[i]);
                mb.old_logp.push(t.logp[i]);
                mb.adv.push(batch.adv[i]);
                mb.ret.push(batch.ret[i]);
            }
            let st = fused::loss_and_grad(&params, &lay, &mb, &lc, &mut ws, &mut grad);
            for (s, x) in sums.iter_mut().zip(st) {
                *s += x;
            }
            if cfg.max_grad_norm > 0.0 {
                fused::clip_grad_norm(&mut grad, cfg.max_grad_norm);
            }
            adam.t += 1;
            AdamBuffers {
                m: &mut m,
                v: &mut v,
            }
            .step(&mut params, &grad, adam);
        });
        // Nothing is written back until the whole update is known to be finite.
        let finite = |x: &[f32]| x.iter().all(|v| v.is_finite());
        if !(sums.iter().all(|s| s.is_finite()) && finite(&params) && finite(&m) && finite(&v)) {
            self.adam.t = t0;
            return self.skip(batch, start);
        }
        tch::no_grad(|| {
            self.net.flat.copy_(&Tensor::from_slice(&params));
            self.adam.m.copy_(&Tensor::from_slice(&m));
            self.adam.v.copy_(&Tensor::from_slice(&v));
        });
        self.finish(batch, sums, count, start)
    }

    /// [`Trainer::update`] through libtorch autograd (any device).
    pub fn update_autograd(&mut self, batch: &Batch) -> UpdateStats {
        let start = Instant::now();
        let dev = self.net.device();
        if batch.is_empty() {
            return UpdateStats::default();
        }
        self.adam.lr = self.cfg.lr_at(self.version);
        let t = &batch.transitions;
        let n = batch.len() as i64;
        let rows_all = batch.intruder_starts[batch.len()] as i64;
        let own_all = Tensor::from_slice(&t.own)
            .view([n, FEATURES as i64])
            .to_device(dev);
        let intr_all = Tensor::from_slice(&t.intruders)
            .view([rows_all, FEATURES as i64])
            .to_device(dev);
        let actions: Vec<i64> = t.actions.iter().map(|&a| a as i64).collect();
        let actions = Tensor::from_slice(&actions).to_device(dev);
        let old_logp = Tensor::from_slice(&t.logp).to_device(dev);
        let adv = Tensor::from_slice(&batch.adv).to_device(dev);
        let ret = Tensor::from_slice(&batch.ret).to_device(dev);
        let c = self.cfg.clip;
        let mut sums = Tensor::zeros([5], (Kind::Float, dev));
        // Restored if the update turns out not to be finite (the steps below are in place).
        let backup = tch::no_grad(|| {
            (
                self.net.flat.copy(),
                self.adam.m.copy(),
                self.adam.v.copy(),
                self.adam.t,
            )
        });
        let params = self.net.params();
        let seed = seed::minibatch_order(self.seed, self.version);
        let cfg = self.cfg;
        let (net, adam) = (&mut self.net, &mut self.adam);
        let count = for_each_minibatch(batch.len(), &cfg, seed, |chunk| {
            let (mut idx, mut rows, mut owner, mut counts) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for (local, &i) in chunk.iter().enumerate() {
                let (a, b) = (
                    batch.intruder_starts[i] as i64,
                    batch.intruder_starts[i + 1] as i64,
                );
                idx.push(i as i64);
                rows.extend(a..b);
                owner.extend(std::iter::repeat_n(local as i64, (b - a) as usize));
                counts.push(b - a);
            }
            let sel = Tensor::from_slice(&idx).to_device(dev);
            let obs = PackedObs {
                own: own_all.index_select(0, &sel),
                intr: intr_all.index_select(0, &Tensor::from_slice(&rows).to_device(dev)),
                owner: Tensor::from_slice(&owner).to_device(dev),
                counts: Tensor::from_slice(&counts).to_device(dev),
            };
            let (logits, value) = net.forward_packed(&params, &obs);
            let old = old_logp.index_select(0, &sel);
            let LossTerms {
                loss,
                policy_loss,
                value_loss,
                entropy,
                logp,
                ratio,
            } = ppo_loss(
                &cfg,
                &logits,
                &value,
                &actions.index_select(0, &sel).unsqueeze(1),
                &old,
                &adv.index_select(0, &sel),
                &ret.index_select(0, &sel),
            );
            net.flat.zero_grad();
            loss.backward();
            tch::no_grad(|| {
                let mut g = net.flat.grad();
                if cfg.max_grad_norm > 0.0 {
                    // Scale without a host sync: min(1, max_norm / ‖g‖).
                    let f = (g.norm() + 1e-6).reciprocal() * cfg.max_grad_norm;
                    let _ = g.g_mul_(&f.clamp_max(1.0));
                }
                adam.step(&mut net.flat, &g);
                let kl = (&old - &logp).mean(Kind::Float);
                let clipped = (&ratio - 1.0)
                    .abs()
                    .gt(c)
                    .to_kind(Kind::Float)
                    .mean(Kind::Float);
                let row = Tensor::stack(
                    &[
                        policy_loss.detach(),
                        value_loss.detach(),
                        entropy.detach(),
                        kl,
                        clipped,
                    ],
                    0,
                );
                let _ = sums.g_add_(&row);
            });
        });
        let s: Vec<f32> = crate::net::tensor_to_vec(&sums);
        let sums: [f64; 5] = std::array::from_fn(|i| s[i] as f64);
        let finite = |t: &Tensor| crate::net::tensor_to_vec(t).iter().all(|v| v.is_finite());
        if !(sums.iter().all(|s| s.is_finite())
            && finite(&self.net.flat)
            && finite(&self.adam.m)
            && finite(&self.adam.v))
        {
            let (flat, m, v, t) = backup;
            tch::no_grad(|| {
                self.net.flat.copy_(&flat);
                self.adam.m.copy_(&m);
                self.adam.v.copy_(&v);
            });
            self.adam.t = t;
            return self.skip(batch, start);
        }
        self.finish(batch, sums, count, start)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_anneals_linearly_to_zero() {
        let c = PpoConfig {
            lr: 1e-3,
            lr_anneal_updates: 100,
            ..Default::default()
        };
        assert_eq!(c.lr_at(0), 1e-3);
        assert!((c.lr_at(50) - 5e-4).abs() < 1e-12);
        assert_eq!(c.lr_at(100), 0.0);
        assert_eq!(c.lr_at(1000), 0.0);
        assert_eq!(PpoConfig::default().lr_at(1000), 1e-4);
    }

    #[test]
    fn gae_matches_hand_computation() {
        // Two steps, γ = 0.5, λ = 0.5: δ1 = 1 − 0.5 = 0.5 (terminal), δ0 = 0 + 0.5·0.5 − 1 = −0.75.
        let (mut adv, mut ret) = ([0.0; 2], [0.0; 2]);
        gae(&[0.0, 1.0], &[1.0, 0.5], 0.5, 0.5, &mut adv, &mut ret);
        assert!((adv[1] - 0.5).abs() < 1e-7);
        assert!((adv[0] - (-0.75 + 0.25 * 0.5)).abs() < 1e-7);
        assert!((ret[1] - 1.0).abs() < 1e-7);
        assert!((ret[0] - (adv[0] + 1.0)).abs() < 1e-7);
    }

    #[test]
    fn gae_restarts_at_each_flight() {
        let mut t = Transitions::default();
        for (f, r) in [(0, 1.0), (0, 2.0), (1, 4.0)] {
            t.push(f, &[0.0; FEATURES], &[], 1, 0.0, 0.0, r);
        }
        let b = Batch::new(
            t,
            &PpoConfig {
                gamma: 0.5,
                lambda: 1.0,
                ..Default::default()
            },
        );
        // Flight 0: 1 + 0.5·2 = 2, then 2; flight 1 alone: 4 (nothing leaks across flights).
        assert_eq!(b.ret, vec![2.0, 2.0, 4.0]);
        assert_eq!(b.intruder_starts, vec![0, 0, 0, 0]);
    }

    #[test]
    fn every_sample_is_in_exactly_one_minibatch_per_epoch() {
        let cfg = PpoConfig {
            epochs: 3,
            minibatch: 7,
            ..Default::default()
        };
        let mut seen = [0u32; 50];
        let count = for_each_minibatch(50, &cfg, 1, |c| {
            assert!(c.len() <= 7);
            c.iter().for_each(|&i| seen[i] += 1);
        });
        assert_eq!(count, 3 * 8);
        assert!(seen.iter().all(|&s| s == 3));
    }
}
