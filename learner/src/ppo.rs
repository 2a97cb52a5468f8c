//! PPO-clip training of one fleet's PPOA2C policy: GAE, minibatch epochs, Adam.

use std::time::Instant;

use rand::{SeedableRng, seq::SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use skysep_sim::model::FEATURES;
use skysep_sim::model::NetSpec;
use skysep_sim::seed;
pub use skysep_sim::trajectory::Step;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::fused::{self, AdamBuffers, FlatLayout, LossConfig, Minibatch, Workspace};
use crate::net::{PackedObs, Ppoa2cNet};

/// Training hyperparameters (SPEC §5 defaults; see docs/learning.md for what we changed).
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

/// Advantages and returns of one aircraft's whole flight (it ends terminal: arrival, NMAC or
/// truncation all remove the aircraft, so nothing is bootstrapped past the last step).
pub fn gae(steps: &[Step], gamma: f64, lambda: f64) -> (Vec<f32>, Vec<f32>) {
    let n = steps.len();
    let mut adv = vec![0.0f32; n];
    let mut ret = vec![0.0f32; n];
    let mut next_value = 0.0f64;
    let mut acc = 0.0f64;
    for t in (0..n).rev() {
        let delta = steps[t].reward as f64 + gamma * next_value - steps[t].value as f64;
        acc = delta + gamma * lambda * acc;
        adv[t] = acc as f32;
        ret[t] = (acc + steps[t].value as f64) as f32;
        next_value = steps[t].value as f64;
    }
    (adv, ret)
}

/// A training batch in host memory, intruders padded to the batch's largest count.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// Samples.
    pub n: usize,
    /// Intruder slots per sample (≥ 1).
    pub k: usize,
    /// `[n, 4]`.
    pub own: Vec<f32>,
    /// `[n, k, 4]`.
    pub intr: Vec<f32>,
    /// `[n, k]`.
    pub mask: Vec<f32>,
    /// `[n]`.
    pub actions: Vec<i64>,
    /// `[n]`.
    pub logp: Vec<f32>,
    /// `[n]`.
    pub adv: Vec<f32>,
    /// `[n]`.
    pub ret: Vec<f32>,
}

impl Batch {
    /// The batch of these aircraft flights (each a complete trajectory).
    pub fn from_trajectories(flights: &[Vec<Step>], cfg: &PpoConfig) -> Self {
        let n: usize = flights.iter().map(Vec::len).sum();
        let k = flights
            .iter()
            .flatten()
            .map(|s| s.intr.len())
            .max()
            .unwrap_or(0)
            .max(1);
        let mut b = Batch {
            n,
            k,
            ..Default::default()
        };
        b.intr = vec![0.0; n * k * FEATURES];
        b.mask = vec![0.0; n * k];
        let mut row = 0;
        for f in flights {
            let (adv, ret) = gae(f, cfg.gamma, cfg.lambda);
            for (t, s) in f.iter().enumerate() {
                b.own.extend_from_slice(&s.own);
                for (j, x) in s.intr.iter().enumerate() {
                    let at = (row * k + j) * FEATURES;
                    b.intr[at..at + FEATURES].copy_from_slice(x);
                    b.mask[row * k + j] = 1.0;
                }
                b.actions.push(s.action as i64);
                b.logp.push(s.logp);
                b.adv.push(adv[t]);
                b.ret.push(ret[t]);
                row += 1;
            }
        }
        b
    }
}

/// Real intruders only, packed by sample (see `PackedObs`): sample i's rows are
/// `starts[i]..starts[i + 1]` of the returned `[rows, 4]` features.
fn pack(batch: &Batch) -> (Vec<i64>, Vec<f32>) {
    let k = batch.k;
    let mut starts = Vec::with_capacity(batch.n + 1);
    let mut packed = Vec::new();
    starts.push(0i64);
    for i in 0..batch.n {
        let c = batch.mask[i * k..(i + 1) * k]
            .iter()
            .take_while(|&&m| m > 0.0)
            .count();
        packed.extend_from_slice(&batch.intr[i * k * FEATURES..(i * k + c) * FEATURES]);
        starts.push(starts[i] + c as i64);
    }
    (starts, packed)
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

    /// [`Trainer::update`] through the hand-written CPU pass ([`crate::fused`]).
    pub fn update_fused(&mut self, batch: &Batch) -> UpdateStats {
        let start = Instant::now();
        if batch.n == 0 {
            return UpdateStats::default();
        }
        self.adam.lr = self.cfg.lr_at(self.version);
        let (starts, packed) = pack(batch);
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
        let mut rng = ChaCha8Rng::seed_from_u64(seed::minibatch_order(self.seed, self.version));
        let mut idx: Vec<usize> = (0..batch.n).collect();
        let mut ws = Workspace::default();
        let mut mb = Minibatch::default();
        let mut sums = [0.0f64; 5];
        let mut count = 0;
        let size = self.cfg.minibatch.max(1);
        for _ in 0..self.cfg.epochs {
            idx.shuffle(&mut rng);
            for chunk in idx.chunks(size) {
                mb.clear();
                mb.b = chunk.len();
                for &i in chunk {
                    mb.own
                        .extend_from_slice(&batch.own[i * FEATURES..(i + 1) * FEATURES]);
                    let (a, b) = (starts[i] as usize, starts[i + 1] as usize);
                    mb.intr
                        .extend_from_slice(&packed[a * FEATURES..b * FEATURES]);
                    mb.starts.push(mb.starts[mb.starts.len() - 1] + (b - a));
                    mb.actions.push(batch.actions[i] as u8);
                    mb.old_logp.push(batch.logp[i]);
                    mb.adv.push(batch.adv[i]);
                    mb.ret.push(batch.ret[i]);
                }
                let st = fused::loss_and_grad(&params, &lay, &mb, &lc, &mut ws, &mut grad);
                for (s, x) in sums.iter_mut().zip(st) {
                    *s += x;
                }
                count += 1;
                if self.cfg.max_grad_norm > 0.0 {
                    fused::clip_grad_norm(&mut grad, self.cfg.max_grad_norm);
                }
                self.adam.t += 1;
                AdamBuffers {
                    m: &mut m,
                    v: &mut v,
                }
                .step(&mut params, &grad, &self.adam);
            }
        }
        tch::no_grad(|| {
            self.net.flat.copy_(&Tensor::from_slice(&params));
            self.adam.m.copy_(&Tensor::from_slice(&m));
            self.adam.v.copy_(&Tensor::from_slice(&v));
        });
        self.version += 1;
        let mean = |i: usize| sums[i] / count.max(1) as f64;
        UpdateStats {
            samples: batch.n,
            policy_loss: mean(0),
            value_loss: mean(1),
            entropy: mean(2),
            approx_kl: mean(3),
            clip_frac: mean(4),
            ms: start.elapsed().as_secs_f64() * 1e3,
        }
    }

    /// [`Trainer::update`] through libtorch autograd (any device).
    pub fn update_autograd(&mut self, batch: &Batch) -> UpdateStats {
        let start = Instant::now();
        let dev = self.net.device();
        let n = batch.n as i64;
        if n == 0 {
            return UpdateStats::default();
        }
        self.adam.lr = self.cfg.lr_at(self.version);
        let (starts, packed) = pack(batch);
        let own_all = Tensor::from_slice(&batch.own)
            .view([n, FEATURES as i64])
            .to_device(dev);
        let intr_all = Tensor::from_slice(&packed)
            .view([packed.len() as i64 / FEATURES as i64, FEATURES as i64])
            .to_device(dev);
        let actions = Tensor::from_slice(&batch.actions).to_device(dev);
        let old_logp = Tensor::from_slice(&batch.logp).to_device(dev);
        let adv = Tensor::from_slice(&batch.adv).to_device(dev);
        let ret = Tensor::from_slice(&batch.ret).to_device(dev);
        let mut rng = ChaCha8Rng::seed_from_u64(seed::minibatch_order(self.seed, self.version));
        let mut idx: Vec<i64> = (0..n).collect();
        let c = self.cfg.clip;
        let mut sums = Tensor::zeros([5], (Kind::Float, dev));
        let mut count = 0;
        let params = self.net.params();
        let mb = self.cfg.minibatch.max(1) as i64;
        for _ in 0..self.cfg.epochs {
            // One gather per tensor per epoch; minibatches are then contiguous views.
            idx.shuffle(&mut rng);
            let perm = Tensor::from_slice(&idx).to_device(dev);
            let own_e = own_all.index_select(0, &perm);
            let act_e = actions.index_select(0, &perm).unsqueeze(1);
            let old_e = old_logp.index_select(0, &perm);
            let adv_e = adv.index_select(0, &perm);
            let ret_e = ret.index_select(0, &perm);
            let mut lo = 0;
            while lo < n {
                let len = mb.min(n - lo);
                let (mut rows, mut owner, mut counts) = (Vec::new(), Vec::new(), Vec::new());
                for (local, &i) in idx[lo as usize..(lo + len) as usize].iter().enumerate() {
                    let (a, b) = (starts[i as usize], starts[i as usize + 1]);
                    rows.extend(a..b);
                    owner.extend(std::iter::repeat_n(local as i64, (b - a) as usize));
                    counts.push(b - a);
                }
                let obs = PackedObs {
                    own: own_e.narrow(0, lo, len),
                    intr: intr_all.index_select(0, &Tensor::from_slice(&rows).to_device(dev)),
                    owner: Tensor::from_slice(&owner).to_device(dev),
                    counts: Tensor::from_slice(&counts).to_device(dev),
                };
                let (logits, value) = self.net.forward_packed(&params, &obs);
                let old = old_e.narrow(0, lo, len);
                let LossTerms {
                    loss,
                    policy_loss,
                    value_loss,
                    entropy,
                    logp,
                    ratio,
                } = ppo_loss(
                    &self.cfg,
                    &logits,
                    &value,
                    &act_e.narrow(0, lo, len),
                    &old,
                    &adv_e.narrow(0, lo, len),
                    &ret_e.narrow(0, lo, len),
                );
                self.net.flat.zero_grad();
                loss.backward();
                tch::no_grad(|| {
                    let mut g = self.net.flat.grad();
                    if self.cfg.max_grad_norm > 0.0 {
                        // Scale without a host sync: min(1, max_norm / ‖g‖).
                        let f = (g.norm() + 1e-6).reciprocal() * self.cfg.max_grad_norm;
                        let _ = g.g_mul_(&f.clamp_max(1.0));
                    }
                    self.adam.step(&mut self.net.flat, &g);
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
                count += 1;
                lo += len;
            }
        }
        self.version += 1;
        let s: Vec<f32> = crate::net::tensor_to_vec(&sums);
        let m = |i: usize| s[i] as f64 / count.max(1) as f64;
        UpdateStats {
            samples: batch.n,
            policy_loss: m(0),
            value_loss: m(1),
            entropy: m(2),
            approx_kl: m(3),
            clip_frac: m(4),
            ms: start.elapsed().as_secs_f64() * 1e3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(r: f32, v: f32) -> Step {
        Step {
            reward: r,
            value: v,
            ..Default::default()
        }
    }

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
        let (adv, ret) = gae(&[step(0.0, 1.0), step(1.0, 0.5)], 0.5, 0.5);
        assert!((adv[1] - 0.5).abs() < 1e-7);
        assert!((adv[0] - (-0.75 + 0.25 * 0.5)).abs() < 1e-7);
        assert!((ret[1] - 1.0).abs() < 1e-7);
        assert!((ret[0] - (adv[0] + 1.0)).abs() < 1e-7);
    }

    #[test]
    fn batch_pads_to_the_largest_intruder_count() {
        let mut a = step(1.0, 0.0);
        a.intr = vec![[1.0; 4], [2.0; 4]];
        let b = Batch::from_trajectories(&[vec![a, step(0.0, 0.0)]], &PpoConfig::default());
        assert_eq!((b.n, b.k), (2, 2));
        assert_eq!(b.mask, vec![1.0, 1.0, 0.0, 0.0]);
        assert_eq!(&b.intr[4..8], &[2.0; 4]);
        assert_eq!(&b.intr[8..], &[0.0; 8]);
    }
}
