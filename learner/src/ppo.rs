//! PPO-clip training of one fleet's PPOA2C policy: episodes gathered into batches, GAE (or
//! V-trace) under the acting or the current critic, minibatch epochs with an optional KL stop,
//! Adam. Read top to bottom: [`Trainer::learn`] → [`Trainer::prepare`] → [`Trainer::update`].

use std::ops::ControlFlow;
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
    /// Anneal the learning rate linearly from `lr` to 0 over this many versions (0: constant).
    /// A version is one episode trained on (one update when `batch_episodes` is 1), so the
    /// schedule means the same whatever the batch; annealing lets the last update settle
    /// instead of stopping wherever the last step took it.
    pub lr_anneal_updates: u64,
    /// Anneal the entropy bonus linearly from `entropy` to 0 over this many versions (0:
    /// constant), so the policy the greedy evaluation flies is the one training converged
    /// to rather than the argmax of a deliberately wide distribution.
    pub entropy_anneal_updates: u64,
    /// Episodes per update: the learner holds each episode until it has this many, then runs
    /// one update on all of them (the versions in between publish unchanged weights, so in
    /// lockstep every episode of a batch was flown by the same weights).
    pub batch_episodes: usize,
    /// Stop an update's epochs at the first minibatch whose approximate KL from the proximal
    /// policy exceeds 1.5 × this (0 disables; Stable-Baselines3's rule).
    pub target_kl: f64,
    /// How an update treats experience from older weights (docs/learning.md#learning-under-lag).
    pub off_policy: OffPolicy,
    /// Truncation ρ̄ of the importance weights (`off_policy` other than `none`).
    pub rho_bar: f64,
}

/// How an update treats experience that older weights flew (policy lag).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OffPolicy {
    /// As recorded: GAE from the acting policy's values, the PPO ratio against the acting
    /// policy (the paper's PPO; exact only without lag).
    #[default]
    None,
    /// Values and log-probabilities recomputed under the current weights when the update
    /// starts: GAE from the current critic, the PPO ratio against the current policy (the
    /// proximal policy), the advantage weighted by min(ρ̄, π_current / π_acting) — decoupled
    /// PPO (Hilton et al., 2022).
    Recompute,
    /// As `recompute`, with IMPALA's V-trace returns and advantages (ρ̄ and c̄ = ρ̄, λ as GAE's)
    /// instead of GAE.
    Vtrace,
}

impl PpoConfig {
    /// The learning rate of update `v` (0-based).
    pub fn lr_at(&self, v: u64) -> f64 {
        anneal(self.lr, self.lr_anneal_updates, v)
    }

    /// The entropy bonus at version `v`.
    pub fn entropy_at(&self, v: u64) -> f64 {
        anneal(self.entropy, self.entropy_anneal_updates, v)
    }

    /// Checks every field's range; the error names the field. A settings file is the
    /// operator's input, and `batch_episodes` decides how many episodes a learner holds.
    pub fn validate(&self) -> Result<(), String> {
        let unit = |name: &str, x: f64| {
            (x.is_finite() && (0.0..=1.0).contains(&x))
                .then_some(())
                .ok_or(format!("{name}: must be in [0, 1], got {x}"))
        };
        let non_negative = |name: &str, x: f64| {
            (x.is_finite() && x >= 0.0)
                .then_some(())
                .ok_or(format!("{name}: must be finite and >= 0, got {x}"))
        };
        unit("gamma", self.gamma)?;
        unit("lambda", self.lambda)?;
        non_negative("clip", self.clip)?;
        non_negative("entropy", self.entropy)?;
        non_negative("value_coef", self.value_coef)?;
        non_negative("lr", self.lr)?;
        non_negative("max_grad_norm", self.max_grad_norm)?;
        non_negative("target_kl", self.target_kl)?;
        if !(self.rho_bar.is_finite() && self.rho_bar > 0.0) {
            return Err(format!(
                "rho_bar: must be finite and > 0, got {}",
                self.rho_bar
            ));
        }
        if self.minibatch == 0 || self.epochs == 0 {
            return Err("minibatch, epochs: must be at least 1".into());
        }
        if !(1..=MAX_BATCH_EPISODES).contains(&self.batch_episodes) {
            return Err(format!(
                "batch_episodes: must be in 1..={MAX_BATCH_EPISODES}, got {}",
                self.batch_episodes
            ));
        }
        Ok(())
    }
}

/// Most episodes one update may gather (a learner holds them in memory until it trains).
pub const MAX_BATCH_EPISODES: usize = 256;

/// `x` annealed linearly to 0 over `over` versions at version `v` (`over` 0: constant).
fn anneal(x: f64, over: u64, v: u64) -> f64 {
    if over == 0 {
        x
    } else {
        x * (1.0 - v as f64 / over as f64).max(0.0)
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
            entropy_anneal_updates: 0,
            batch_episodes: 1,
            target_kl: 0.0,
            off_policy: OffPolicy::None,
            rho_bar: 1.0,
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

/// V-trace (Espeholt et al., 2018) of one aircraft's whole flight, terminal like [`gae`]:
/// with ρ_t = min(ρ̄, π/μ) from `log_ratio` (log π − log μ) and c_t = λ·min(ρ̄, π/μ),
/// v_t = V_t + δ_t + γ c_t (v_{t+1} − V_{t+1}), δ_t = ρ_t (r_t + γ V_{t+1} − V_t); `ret` gets
/// v_t and `adv` the policy-gradient advantage r_t + γ v_{t+1} − V_t (its ρ_t is the
/// importance weight the loss applies). With π = μ and ρ̄ ≥ 1 it is GAE exactly.
#[allow(clippy::too_many_arguments)]
pub fn vtrace(
    reward: &[f32],
    value: &[f32],
    log_ratio: &[f32],
    gamma: f64,
    lambda: f64,
    rho_bar: f64,
    adv: &mut [f32],
    ret: &mut [f32],
) {
    let (mut next_value, mut next_vs, mut acc) = (0.0f64, 0.0f64, 0.0f64);
    for t in (0..reward.len()).rev() {
        let is = (log_ratio[t] as f64).exp().min(rho_bar);
        let (r, v) = (reward[t] as f64, value[t] as f64);
        let delta = is * (r + gamma * next_value - v);
        acc = delta + gamma * lambda * is * acc;
        adv[t] = (r + gamma * next_vs - v) as f32;
        ret[t] = (v + acc) as f32;
        next_value = v;
        next_vs = v + acc;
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
    /// Log-probability of each row's action under the proximal policy, the one the PPO
    /// ratio is taken against: the acting policy's (`transitions.logp`) unless the update
    /// recomputed it under the current weights.
    pub prox_logp: Vec<f32>,
    /// Importance weight of each row's advantage (empty: 1 everywhere).
    pub weight: Vec<f32>,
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
            prox_logp: transitions.logp.clone(),
            transitions,
            adv,
            ret,
            weight: Vec::new(),
        }
    }

    /// The batch of these transitions with values and log-probabilities recomputed under
    /// the current weights (`value`, `logp` per row) and `cfg.off_policy`'s returns.
    pub fn off_policy(
        transitions: Transitions,
        value: Vec<f32>,
        logp: Vec<f32>,
        cfg: &PpoConfig,
    ) -> Self {
        let n = transitions.len();
        let (mut adv, mut ret) = (vec![0.0f32; n], vec![0.0f32; n]);
        let log_ratio: Vec<f32> = logp
            .iter()
            .zip(&transitions.logp)
            .map(|(p, mu)| p - mu)
            .collect();
        for r in transitions.flights() {
            let (rw, v) = (&transitions.reward[r.clone()], &value[r.clone()]);
            if cfg.off_policy == OffPolicy::Vtrace {
                let lr = &log_ratio[r.clone()];
                let (a, rt) = (&mut adv[r.clone()], &mut ret[r]);
                vtrace(rw, v, lr, cfg.gamma, cfg.lambda, cfg.rho_bar, a, rt);
            } else {
                gae(
                    rw,
                    v,
                    cfg.gamma,
                    cfg.lambda,
                    &mut adv[r.clone()],
                    &mut ret[r],
                );
            }
        }
        let weight = log_ratio
            .iter()
            .map(|l| (*l as f64).exp().min(cfg.rho_bar) as f32)
            .collect();
        Self {
            intruder_starts: transitions.intruder_starts(),
            transitions,
            adv,
            ret,
            prox_logp: logp,
            weight,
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
/// as sample indices; `step` returns `Break` to end the update there (the KL stop). Returns
/// the number of minibatches stepped.
pub(crate) fn for_each_minibatch(
    n: usize,
    cfg: &PpoConfig,
    seed: u64,
    mut step: impl FnMut(&[usize]) -> ControlFlow<()>,
) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx: Vec<usize> = (0..n).collect();
    let mut count = 0;
    for _ in 0..cfg.epochs {
        idx.shuffle(&mut rng);
        for chunk in idx.chunks(cfg.minibatch.max(1)) {
            if step(chunk).is_break() {
                return count;
            }
            count += 1;
        }
    }
    count
}

/// Whether a minibatch's approximate KL ends the update (`target_kl` > 0 and KL over 1.5 ×).
fn kl_stop(cfg: &PpoConfig, kl: f64) -> bool {
    cfg.target_kl > 0.0 && kl > 1.5 * cfg.target_kl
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
#[allow(clippy::too_many_arguments)]
pub fn ppo_loss(
    cfg: &PpoConfig,
    logits: &Tensor,
    value: &Tensor,
    actions: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    ret: &Tensor,
    weight: Option<&Tensor>,
) -> LossTerms {
    let c = cfg.clip;
    let logp_all = logits.log_softmax(-1, Kind::Float);
    let logp = logp_all.gather(1, actions, false).squeeze_dim(1);
    let a = if cfg.normalize_advantages && adv.size()[0] > 1 {
        (adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8)
    } else {
        adv.shallow_clone()
    };
    let a = match weight {
        Some(w) => a * w,
        None => a,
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
    /// Minibatch steps taken (fewer than epochs × minibatches when the KL stop ended it).
    pub minibatches: usize,
    /// Episodes in the update.
    pub episodes: usize,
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
    /// Episodes held for the next update (fewer than `cfg.batch_episodes`); not in
    /// checkpoints: a learner that stops mid-batch has consumed them untrained.
    pub pending: Vec<Transitions>,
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
            pending: Vec::new(),
        }
    }

    /// Takes one episode of this fleet's transitions: held until `cfg.batch_episodes` are
    /// here (the version advances, the weights stay: `None`), then one update on all of
    /// them (`Some`). The version counts episodes either way.
    pub fn learn(&mut self, episode: Transitions) -> Option<UpdateStats> {
        self.pending.push(episode);
        if self.pending.len() < self.cfg.batch_episodes.max(1) {
            self.version += 1;
            return None;
        }
        let mut all = Transitions::default();
        for ep in self.pending.drain(..) {
            all.append_episode(&ep);
        }
        let episodes = self.cfg.batch_episodes.max(1);
        let batch = self.prepare(all);
        let mut stats = self.update(&batch);
        stats.episodes = episodes;
        Some(stats)
    }

    /// The batch an update trains on: GAE from the recorded values, or, off policy, from
    /// values and log-probabilities the current weights give (one forward over all rows).
    pub fn prepare(&self, transitions: Transitions) -> Batch {
        if self.cfg.off_policy == OffPolicy::None || transitions.is_empty() {
            return Batch::new(transitions, &self.cfg);
        }
        let (value, logp) = self.evaluate(&transitions);
        Batch::off_policy(transitions, value, logp, &self.cfg)
    }

    /// Value and log-probability of each row's action under the current weights (the CPU
    /// forward of [`crate::fused`], in chunks).
    pub fn evaluate(&self, t: &Transitions) -> (Vec<f32>, Vec<f32>) {
        let (mut value, mut logp) = (Vec::with_capacity(t.len()), Vec::with_capacity(t.len()));
        self.heads_each(t, |i, z, v| {
            let zmax = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let lse = zmax + z.iter().map(|v| (v - zmax).exp()).sum::<f32>().ln();
            logp.push(z[t.actions[i] as usize] - lse);
            value.push(v);
        });
        (value, logp)
    }

    /// Calls `f(row, logits, value)` for every row of `t` in order, under the current weights
    /// (the CPU forward of [`crate::fused`], in chunks).
    pub fn heads_each(&self, t: &Transitions, mut f: impl FnMut(usize, &[f32], f32)) {
        const CHUNK: usize = 1024;
        let lay = FlatLayout::new(self.net.spec);
        let params = crate::net::tensor_to_vec(&self.net.flat);
        let starts = t.intruder_starts();
        let (mut ws, mut mb) = (Workspace::default(), Minibatch::default());
        let nh = skysep_sim::model::ACTIONS + 1;
        for lo in (0..t.len()).step_by(CHUNK) {
            let hi = (lo + CHUNK).min(t.len());
            mb.clear();
            mb.b = hi - lo;
            mb.own
                .extend_from_slice(&t.own[lo * FEATURES..hi * FEATURES]);
            mb.intr
                .extend_from_slice(&t.intruders[starts[lo] * FEATURES..starts[hi] * FEATURES]);
            mb.starts
                .extend(starts[lo + 1..=hi].iter().map(|s| s - starts[lo]));
            let head = fused::forward(&params, &lay, &mb, &mut ws);
            for (k, row) in head.chunks_exact(nh).enumerate() {
                f(lo + k, &row[..nh - 1], row[nh - 1]);
            }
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
            minibatches: count,
            episodes: 1,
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
            entropy: self.cfg.entropy_at(self.version) as f32,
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
                mb.old_logp.push(batch.prox_logp[i]);
                mb.adv.push(batch.adv[i]);
                mb.ret.push(batch.ret[i]);
                if let Some(&w) = batch.weight.get(i) {
                    mb.weight.push(w);
                }
            }
            let st = fused::loss_and_grad(&params, &lay, &mb, &lc, &mut ws, &mut grad);
            if kl_stop(&cfg, st[3]) {
                return ControlFlow::Break(());
            }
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
            ControlFlow::Continue(())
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
        let cols = DeviceColumns::new(batch, dev);
        let actions: Vec<i64> = t.actions.iter().map(|&a| a as i64).collect();
        let actions = Tensor::from_slice(&actions).to_device(dev);
        let old_logp = Tensor::from_slice(&batch.prox_logp).to_device(dev);
        let weight =
            (!batch.weight.is_empty()).then(|| Tensor::from_slice(&batch.weight).to_device(dev));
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
        let cfg = PpoConfig {
            entropy: self.cfg.entropy_at(self.version),
            ..self.cfg
        };
        let (net, adam) = (&mut self.net, &mut self.adam);
        let count = for_each_minibatch(batch.len(), &cfg, seed, |chunk| {
            let (obs, sel) = cols.pack(batch, chunk);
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
                weight.as_ref().map(|w| w.index_select(0, &sel)).as_ref(),
            );
            // The KL stop reads one number per minibatch: a host sync only when it is on.
            if cfg.target_kl > 0.0 {
                let kl = tch::no_grad(|| (&old - &logp).mean(Kind::Float).double_value(&[]));
                if kl_stop(&cfg, kl) {
                    return ControlFlow::Break(());
                }
            }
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
            ControlFlow::Continue(())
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

/// A batch's observation columns on the update's device, from which minibatches are packed
/// (the autograd paths: PPO's and imitation's).
pub(crate) struct DeviceColumns {
    own: Tensor,
    intr: Tensor,
    dev: Device,
}

impl DeviceColumns {
    /// `batch`'s ownship and intruder features on `dev`.
    pub(crate) fn new(batch: &Batch, dev: Device) -> Self {
        let t = &batch.transitions;
        let rows = batch.intruder_starts[batch.len()] as i64;
        Self {
            own: Tensor::from_slice(&t.own)
                .view([batch.len() as i64, FEATURES as i64])
                .to_device(dev),
            intr: Tensor::from_slice(&t.intruders)
                .view([rows, FEATURES as i64])
                .to_device(dev),
            dev,
        }
    }

    /// The packed observations of samples `chunk` and their indices as a tensor.
    pub(crate) fn pack(&self, batch: &Batch, chunk: &[usize]) -> (PackedObs, Tensor) {
        let dev = self.dev;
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
            own: self.own.index_select(0, &sel),
            intr: self
                .intr
                .index_select(0, &Tensor::from_slice(&rows).to_device(dev)),
            owner: Tensor::from_slice(&owner).to_device(dev),
            counts: Tensor::from_slice(&counts).to_device(dev),
        };
        (obs, sel)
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
    fn the_tune_file_resumes_the_steady_settings_at_version_2500_at_two_thirds_of_their_first_rate_and_ends_at_zero()
     {
        let read = |s: &str| -> PpoConfig { toml::from_str(s).unwrap() };
        let steady = read(include_str!("../../docs/experiments/ppoa2c-steady.toml"));
        let tune = read(include_str!(
            "../../docs/experiments/ppoa2c-steady-tune.toml"
        ));
        tune.validate().unwrap();
        assert_eq!(steady.lr_at(2500), 0.0, "why the tune file exists");
        assert!((tune.lr_at(2500) - 2.0 / 3.0 * steady.lr).abs() < 1e-12);
        assert_eq!(tune.lr_at(3000), 0.0);
        let only_the_rate = PpoConfig {
            lr: steady.lr,
            lr_anneal_updates: steady.lr_anneal_updates,
            ..tune
        };
        assert_eq!(only_the_rate, steady, "the rest is the steady file's");
    }

    #[test]
    fn the_entropy_bonus_anneals_on_its_own_schedule() {
        let c = PpoConfig {
            entropy: 0.01,
            entropy_anneal_updates: 200,
            lr_anneal_updates: 0,
            ..Default::default()
        };
        assert_eq!(c.entropy_at(0), 0.01);
        assert!((c.entropy_at(100) - 0.005).abs() < 1e-12);
        assert_eq!(c.entropy_at(300), 0.0);
        assert_eq!(c.lr_at(300), c.lr);
    }

    #[test]
    fn settings_out_of_range_are_refused_naming_the_field() {
        assert_eq!(PpoConfig::default().validate(), Ok(()));
        let bad = |c: PpoConfig, field: &str| {
            let e = c.validate().unwrap_err();
            assert!(e.starts_with(field), "{e}");
        };
        bad(
            PpoConfig {
                batch_episodes: 0,
                ..Default::default()
            },
            "batch_episodes",
        );
        bad(
            PpoConfig {
                batch_episodes: MAX_BATCH_EPISODES + 1,
                ..Default::default()
            },
            "batch_episodes",
        );
        bad(
            PpoConfig {
                target_kl: f64::NAN,
                ..Default::default()
            },
            "target_kl",
        );
        bad(
            PpoConfig {
                rho_bar: 0.0,
                ..Default::default()
            },
            "rho_bar",
        );
        bad(
            PpoConfig {
                gamma: 1.5,
                ..Default::default()
            },
            "gamma",
        );
        bad(
            PpoConfig {
                lr: -1e-4,
                ..Default::default()
            },
            "lr",
        );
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
            ControlFlow::Continue(())
        });
        assert_eq!(count, 3 * 8);
        assert!(seen.iter().all(|&s| s == 3));
    }

    #[test]
    fn vtrace_on_policy_is_gae() {
        let (r, v) = ([0.1f32, -0.2, 1.0, 0.3], [0.5f32, 0.4, 0.9, 0.2]);
        let (mut a1, mut r1, mut a2, mut r2) = ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 4]);
        gae(&r, &v, 0.97, 0.9, &mut a1, &mut r1);
        vtrace(&r, &v, &[0.0; 4], 0.97, 0.9, 1.0, &mut a2, &mut r2);
        for t in 0..4 {
            assert!((r1[t] - r2[t]).abs() < 1e-6, "returns differ at {t}");
        }
        // V-trace's policy advantage is the one-step r + γ v_{t+1} − V_t on those returns.
        assert!((a2[3] - (0.3 - 0.2)).abs() < 1e-6);
        assert!((a2[0] - (0.1 + 0.97 * r2[1] - 0.5)).abs() < 1e-6);
    }

    #[test]
    fn vtrace_truncates_a_large_importance_ratio_to_rho_bar() {
        // One terminal step: v = V + min(ρ̄, π/μ)·(r − V).
        let (mut a, mut ret) = ([0.0f32], [0.0f32]);
        vtrace(
            &[1.0],
            &[0.0],
            &[3.0f32.ln()],
            0.9,
            1.0,
            1.0,
            &mut a,
            &mut ret,
        );
        assert!((ret[0] - 1.0).abs() < 1e-6);
        vtrace(
            &[1.0],
            &[0.0],
            &[0.5f32.ln()],
            0.9,
            1.0,
            1.0,
            &mut a,
            &mut ret,
        );
        assert!((ret[0] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn the_kl_stop_needs_a_target_and_one_and_a_half_times_it() {
        let mut c = PpoConfig::default();
        assert!(!kl_stop(&c, 10.0));
        c.target_kl = 0.02;
        assert!(!kl_stop(&c, 0.03));
        assert!(kl_stop(&c, 0.031));
    }

    #[test]
    fn a_minibatch_step_that_breaks_ends_the_update_there() {
        let cfg = PpoConfig {
            epochs: 4,
            minibatch: 10,
            ..Default::default()
        };
        let mut calls = 0;
        let count = for_each_minibatch(50, &cfg, 1, |_| {
            calls += 1;
            if calls == 7 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        assert_eq!((calls, count), (7, 6));
    }
}
