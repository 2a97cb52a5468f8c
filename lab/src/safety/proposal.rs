//! Importance-sampling proposals over an episode's draws (docs/safety.md#rare-event-estimation):
//! a law of each launch group's slot set and of each route's wind, fitted to the episodes
//! that came near an NMAC by the cross-entropy method, and mixed with the nominal law so no
//! weight exceeds `1 / mix`.
//!
//! - A launch group's `n` slots of `S` follow a **conditional Poisson** law:
//!   `q(A) = Π_{k∈A} w_k / e_n(w)` over the `C(S, n)` sets of size `n`, where `e_n` is the
//!   elementary symmetric polynomial of degree `n` of the weights. All weights equal is the
//!   nominal uniform law `1 / C(S, n)`. It is the exponential family whose sufficient
//!   statistics are the slot indicators, so the cross-entropy update (the weighted maximum-
//!   likelihood fit to the elite episodes) matches each slot's inclusion probability to the
//!   elite's weighted frequency of it.
//! - A route's wind on `[−w, w]` follows a **piecewise-constant** density over equal bins;
//!   equal bin probabilities are the nominal uniform law, and the fit is the elite's weighted
//!   bin frequencies.
//!
//! The fits are smoothed (`new = λ·fit + (1 − λ)·old`, in inclusion probabilities and bin
//! probabilities) and floored, so a stage's few elites never rule out a slot or a bin.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use skysep_sim::Scenario;
use skysep_sim::draws::{Draws, groups};

/// No fitted inclusion or bin probability goes below this (nor, for slots, above 1 − it).
const FLOOR: f64 = 1e-3;

/// An index drawn with the probabilities `probs` (adding up to 1; the last takes what
/// rounding leaves).
fn pick(probs: &[f64], rng: &mut ChaCha8Rng) -> usize {
    let mut u = rng.random::<f64>();
    for (i, &p) in probs.iter().enumerate() {
        if u < p {
            return i;
        }
        u -= p;
    }
    probs.len() - 1
}

/// The conditional Poisson law of one launch group's slot set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlotLaw {
    /// Slots taken (`n`).
    pub take: usize,
    /// Each slot's log-weight (`ln w_k`), centred on 0.
    pub log_w: Vec<f64>,
}

impl SlotLaw {
    /// The uniform law of `take` of `slots` slots.
    pub fn uniform(slots: usize, take: usize) -> Self {
        Self {
            take,
            log_w: vec![0.0; slots],
        }
    }

    fn weights(&self) -> Vec<f64> {
        let m = self.log_w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        self.log_w.iter().map(|&t| (t - m).exp()).collect()
    }

    /// `e[k][j]`: the elementary symmetric polynomial of degree `j` of weights `k..S`.
    fn suffix(w: &[f64], n: usize) -> Vec<Vec<f64>> {
        let s = w.len();
        let mut e = vec![vec![0.0; n + 1]; s + 1];
        e[s][0] = 1.0;
        for k in (0..s).rev() {
            e[k][0] = 1.0;
            for j in 1..=n {
                e[k][j] = e[k + 1][j] + w[k] * e[k + 1][j - 1];
            }
        }
        e
    }

    /// Log-probability of the slot set `set` (distinct slots, `take` of them).
    pub fn log_prob(&self, set: &[u32]) -> f64 {
        let m = self.log_w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let w = self.weights();
        let e = Self::suffix(&w, self.take);
        set.iter().map(|&k| self.log_w[k as usize] - m).sum::<f64>() - e[0][self.take].ln()
    }

    /// A slot set drawn from the law, ascending: slot `k` is taken, with `r` still to take,
    /// with probability `w_k e_{r−1}(k+1..) / e_r(k..)`.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> Vec<u32> {
        let w = self.weights();
        let e = Self::suffix(&w, self.take);
        let mut r = self.take;
        let mut out = Vec::with_capacity(r);
        for k in 0..w.len() {
            if r == 0 {
                break;
            }
            let p = w[k] * e[k + 1][r - 1] / e[k][r];
            if rng.random::<f64>() < p {
                out.push(k as u32);
                r -= 1;
            }
        }
        out
    }

    /// Each slot's probability of being taken (they add up to `take`).
    pub fn inclusion(&self) -> Vec<f64> {
        let w = self.weights();
        let (s, n) = (w.len(), self.take);
        let e = Self::suffix(&w, n);
        // f[j]: degree-j polynomial of the weights before slot k.
        let mut f = vec![0.0; n + 1];
        f[0] = 1.0;
        let mut pi = vec![0.0; s];
        for k in 0..s {
            let without: f64 = (0..n).map(|j| f[j] * e[k + 1][n - 1 - j]).sum();
            pi[k] = w[k] * without / e[0][n];
            for j in (1..=n).rev() {
                f[j] += w[k] * f[j - 1];
            }
        }
        pi
    }

    /// The law of this family whose inclusion probabilities are `target` (floored, and
    /// summing to `take`), found by fixed-point steps on the log-weights.
    pub fn with_inclusion(&self, target: &[f64]) -> Self {
        let t: Vec<f64> = target
            .iter()
            .map(|&x| x.clamp(FLOOR, 1.0 - FLOOR))
            .collect();
        let logit = |p: f64| (p / (1.0 - p)).ln();
        let mut law = self.clone();
        for _ in 0..500 {
            let pi = law.inclusion();
            let mut worst = 0.0f64;
            for (k, (&p, &want)) in pi.iter().zip(&t).enumerate() {
                let p = p.clamp(1e-12, 1.0 - 1e-12);
                worst = worst.max((p - want).abs());
                law.log_w[k] += logit(want) - logit(p);
            }
            let mean = law.log_w.iter().sum::<f64>() / law.log_w.len() as f64;
            law.log_w.iter_mut().for_each(|x| *x -= mean);
            if worst < 1e-10 {
                break;
            }
        }
        law
    }
}

/// The piecewise-constant law of one route's wind on `[−w, w]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindLaw {
    /// The wind level `w`, m/s (0: no wind, nothing drawn).
    pub level_mps: f64,
    /// Probability of each of the equal bins, from `−w` up.
    pub bins: Vec<f64>,
}

impl WindLaw {
    /// The uniform law on `[−w, w]` over `bins` bins (no bins at `w = 0`).
    pub fn uniform(level_mps: f64, bins: usize) -> Self {
        let b = if level_mps > 0.0 { bins.max(1) } else { 0 };
        Self {
            level_mps,
            bins: vec![1.0 / b.max(1) as f64; b],
        }
    }

    /// The bin `x` falls in.
    fn bin(&self, x: f64) -> usize {
        let b = self.bins.len();
        let u = (x + self.level_mps) / (2.0 * self.level_mps);
        ((u * b as f64) as usize).min(b - 1)
    }

    /// Log-density of `x`, per m/s (0 without wind: nothing is drawn).
    pub fn log_density(&self, x: f64) -> f64 {
        if self.bins.is_empty() {
            return 0.0;
        }
        let width = 2.0 * self.level_mps / self.bins.len() as f64;
        (self.bins[self.bin(x)] / width).ln()
    }

    /// A wind drawn from the law.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> f64 {
        if self.bins.is_empty() {
            return 0.0;
        }
        let k = pick(&self.bins, rng);
        let width = 2.0 * self.level_mps / self.bins.len() as f64;
        (-self.level_mps + width * (k as f64 + rng.random::<f64>())).min(self.level_mps)
    }
}

/// One product law over an episode's draws: a slot law per launch group, a wind law per
/// route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Component {
    /// Per launch group.
    pub slots: Vec<SlotLaw>,
    /// Per route.
    pub winds: Vec<WindLaw>,
}

impl Component {
    /// Log-density of `d`.
    pub fn log_density(&self, d: &Draws) -> f64 {
        let s: f64 = self
            .slots
            .iter()
            .zip(&d.slots)
            .map(|(l, x)| l.log_prob(x))
            .sum();
        let w: f64 = self
            .winds
            .iter()
            .zip(&d.wind_mps)
            .map(|(l, &x)| l.log_density(x))
            .sum();
        s + w
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> Draws {
        Draws {
            slots: self.slots.iter().map(|l| l.sample(rng)).collect(),
            wind_mps: self.winds.iter().map(|l| l.sample(rng)).collect(),
        }
    }

    /// The weighted maximum-likelihood fit to `elite`, smoothed by `smoothing` toward this
    /// law (the cross-entropy update of one product law). Unchanged without elite weight.
    pub fn fit(&self, elite: &[(&Draws, f64)], smoothing: f64) -> Self {
        let total: f64 = elite.iter().map(|e| e.1).sum();
        if !(total > 0.0 && total.is_finite()) {
            return self.clone();
        }
        let lam = smoothing.clamp(0.0, 1.0);
        let mut next = self.clone();
        for (g, law) in next.slots.iter_mut().enumerate() {
            let mut freq = vec![0.0; law.log_w.len()];
            for (d, w) in elite {
                for &k in &d.slots[g] {
                    freq[k as usize] += w / total;
                }
            }
            let old = law.inclusion();
            let t: Vec<f64> = freq
                .iter()
                .zip(&old)
                .map(|(f, o)| lam * f + (1.0 - lam) * o)
                .collect();
            *law = law.with_inclusion(&t);
        }
        for (r, law) in next.winds.iter_mut().enumerate() {
            if law.bins.is_empty() {
                continue;
            }
            let mut freq = vec![0.0; law.bins.len()];
            for (d, w) in elite {
                freq[law.bin(d.wind_mps[r])] += w / total;
            }
            for (b, f) in law.bins.iter_mut().zip(&freq) {
                *b = (lam * f + (1.0 - lam) * *b).max(FLOOR);
            }
            let s: f64 = law.bins.iter().sum();
            law.bins.iter_mut().for_each(|b| *b /= s);
        }
        next
    }
}

/// Expectation-maximisation rounds of a mixture fit.
const EM_ROUNDS: usize = 25;

/// A proposal over an episode's draws: the nominal law with weight `mix`, a fitted mixture
/// of product laws with the rest. One component is the classic cross-entropy proposal; more
/// capture failures that need draws to go together (one route's tailwind with another's
/// headwind, two groups' slots in step), which a product law spreads over every
/// combination.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Proposal {
    /// The fitted mixture's components.
    pub components: Vec<Component>,
    /// Their shares, adding up to 1.
    pub shares: Vec<f64>,
    /// Weight of the nominal law in the mixture, in (0, 1]; 1 is plain Monte Carlo.
    pub mix: f64,
    /// The nominal law (uniform), kept to weigh draws.
    nominal: Component,
}

/// `ln Σ exp(x)`.
fn log_sum_exp(xs: &[f64]) -> f64 {
    let m = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + xs.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

impl Proposal {
    /// The nominal law of `sc`'s draws (every weight 1), with `bins` wind bins per route.
    pub fn nominal(sc: &Scenario, bins: usize, mix: f64) -> Self {
        let nominal = Component {
            slots: groups(sc)
                .iter()
                .map(|g| SlotLaw::uniform(sc.spawn.slots as usize, g.aircraft as usize))
                .collect(),
            winds: (0..sc.routes.len())
                .map(|_| WindLaw::uniform(sc.disturbance.wind_mps, bins))
                .collect(),
        };
        Self {
            components: vec![nominal.clone()],
            shares: vec![1.0],
            mix,
            nominal,
        }
    }

    /// Draws from the mixture.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> Draws {
        if rng.random::<f64>() < self.mix {
            return self.nominal.sample(rng);
        }
        self.components[pick(&self.shares, rng)].sample(rng)
    }

    /// Log-density of `d` under the fitted mixture (without the nominal share).
    fn fitted_log_density(&self, d: &Draws) -> f64 {
        let terms: Vec<f64> = self
            .components
            .iter()
            .zip(&self.shares)
            .map(|(c, &s)| s.ln() + c.log_density(d))
            .collect();
        log_sum_exp(&terms)
    }

    /// Log-likelihood of `d` under the nominal law (the same for every draw of a scenario:
    /// its launch slots and winds are uniform).
    pub fn nominal_log_likelihood(&self, d: &Draws) -> f64 {
        self.nominal.log_density(d)
    }

    /// The likelihood ratio `p(d) / q(d)` of nominal to proposal, at most `1 / mix`.
    pub fn weight(&self, d: &Draws) -> f64 {
        let lp = self.nominal_log_likelihood(d);
        let lq = self.fitted_log_density(d);
        1.0 / (self.mix + (1.0 - self.mix) * (lq - lp).exp())
    }

    /// The cross-entropy update with a mixture of `k` components: expectation-maximisation
    /// on `elite` (draws with their weights), each component smoothed by `smoothing` toward
    /// its predecessor. A proposal with another number of components starts its `k` from
    /// elite draws spread over the elite, each a law leaning halfway toward its draw.
    /// Unchanged without elite weight.
    pub fn fit(&self, elite: &[(&Draws, f64)], smoothing: f64, k: usize) -> Self {
        let total: f64 = elite.iter().map(|e| e.1).sum();
        if !(total > 0.0 && total.is_finite()) || elite.is_empty() {
            return self.clone();
        }
        let k = k.clamp(1, elite.len());
        let prev: Vec<Component> = if self.components.len() == k {
            self.components.clone()
        } else if k == 1 {
            vec![self.components[0].clone()]
        } else {
            let mut order: Vec<usize> = (0..elite.len()).collect();
            order.sort_by(|&a, &b| elite[b].1.total_cmp(&elite[a].1));
            (0..k)
                .map(|c| {
                    let d = elite[order[c * order.len() / k]].0;
                    self.nominal.fit(&[(d, 1.0)], 0.5)
                })
                .collect()
        };
        let mut next = Self {
            components: prev.clone(),
            shares: vec![1.0 / k as f64; k],
            ..self.clone()
        };
        let rounds = if k == 1 { 1 } else { EM_ROUNDS };
        for _ in 0..rounds {
            // E: each elite draw's responsibility of each component.
            let resp: Vec<Vec<f64>> = elite
                .iter()
                .map(|(d, _)| {
                    let l: Vec<f64> = next
                        .components
                        .iter()
                        .zip(&next.shares)
                        .map(|(c, &s)| s.ln() + c.log_density(d))
                        .collect();
                    let z = log_sum_exp(&l);
                    l.iter().map(|x| (x - z).exp()).collect()
                })
                .collect();
            // M: each component refitted to its share of the elite.
            for c in 0..k {
                let ew: Vec<(&Draws, f64)> = elite
                    .iter()
                    .zip(&resp)
                    .map(|((d, w), r)| (*d, w * r[c]))
                    .collect();
                let wc: f64 = ew.iter().map(|e| e.1).sum();
                next.shares[c] = (wc / total).max(1e-3);
                next.components[c] = prev[c].fit(&ew, smoothing);
            }
            let s: f64 = next.shares.iter().sum();
            next.shares.iter_mut().for_each(|x| *x /= s);
        }
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Every `take`-subset of `0..s`, ascending.
    fn subsets(s: u32, take: usize) -> Vec<Vec<u32>> {
        (0u32..1 << s)
            .filter(|m| m.count_ones() as usize == take)
            .map(|m| (0..s).filter(|k| m >> k & 1 == 1).collect())
            .collect()
    }

    fn tilted() -> SlotLaw {
        SlotLaw {
            take: 3,
            log_w: vec![1.5, -0.5, 0.0, 2.0, -1.0, 0.3, 0.0],
        }
    }

    #[test]
    fn a_conditional_poisson_law_sums_to_one_and_its_inclusions_are_its_marginals() {
        let law = tilted();
        let sets = subsets(7, 3);
        let probs: Vec<f64> = sets.iter().map(|a| law.log_prob(a).exp()).collect();
        assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let pi = law.inclusion();
        for k in 0..7u32 {
            let marg: f64 = sets
                .iter()
                .zip(&probs)
                .filter(|(a, _)| a.contains(&k))
                .map(|(_, p)| p)
                .sum();
            assert!((pi[k as usize] - marg).abs() < 1e-12, "slot {k}");
        }
        assert!((pi.iter().sum::<f64>() - 3.0).abs() < 1e-12);
        // The uniform law is 1 / C(S, n) for every set.
        let u = SlotLaw::uniform(11, 5);
        assert!((u.log_prob(&[0, 2, 4, 6, 8]) + 462f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn a_conditional_poisson_sampler_draws_each_set_with_its_probability() {
        let law = tilted();
        let sets = subsets(7, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let n = 200_000;
        let mut count = std::collections::HashMap::new();
        for _ in 0..n {
            *count.entry(law.sample(&mut rng)).or_insert(0u32) += 1;
        }
        for a in &sets {
            let p = law.log_prob(a).exp();
            let got = f64::from(*count.get(a).unwrap_or(&0)) / f64::from(n);
            let sd = (p * (1.0 - p) / f64::from(n)).sqrt();
            assert!((got - p).abs() < 5.0 * sd + 1e-9, "{a:?}: {got} vs {p}");
        }
        assert_eq!(count.keys().len(), sets.len());
    }

    #[test]
    fn a_law_fitted_to_inclusion_probabilities_has_them() {
        let t = [0.9, 0.1, 0.5, 0.7, 0.2, 0.3, 0.3];
        let law = SlotLaw::uniform(7, 3).with_inclusion(&t);
        for (p, want) in law.inclusion().iter().zip(t) {
            assert!((p - want).abs() < 1e-8, "{p} vs {want}");
        }
    }

    #[test]
    fn a_wind_law_is_a_density_and_draws_its_bins() {
        let mut law = WindLaw::uniform(3.0, 4);
        law.bins = vec![0.1, 0.2, 0.3, 0.4];
        let integral: f64 = (0..6000)
            .map(|i| {
                law.log_density(-3.0 + 6.0 * (i as f64 + 0.5) / 6000.0)
                    .exp()
                    * 0.001
            })
            .sum();
        assert!((integral - 1.0).abs() < 1e-9, "{integral}");
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut c = [0u32; 4];
        for _ in 0..100_000 {
            let x = law.sample(&mut rng);
            assert!((-3.0..=3.0).contains(&x));
            c[law.bin(x)] += 1;
        }
        for (k, p) in law.bins.iter().enumerate() {
            let got = f64::from(c[k]) / 1e5;
            assert!((got - p).abs() < 0.01, "bin {k}: {got} vs {p}");
        }
    }

    /// The estimator's claim: the weighted mean of an indicator under the proposal is its
    /// probability under the nominal law. Here the event (group 0 takes slots 0 and 1, and
    /// route 0's wind is above 2 m/s) has the exact probability C(9,3)/C(11,5) · 1/6.
    #[test]
    fn weighted_draws_of_a_fitted_proposal_estimate_a_nominal_probability_without_bias() {
        let mut sc = Scenario::frisco();
        sc.disturbance.wind_mps = 3.0;
        let event = |d: &Draws| d.slots[0].starts_with(&[0, 1]) && d.wind_mps[0] > 2.0;
        let exact = 84.0 / 462.0 / 6.0;
        let nominal = Proposal::nominal(&sc, 6, 0.2);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        // Fit toward the event from nominal draws (as a stage's elite would).
        let pool: Vec<Draws> = (0..20_000).map(|_| nominal.sample(&mut rng)).collect();
        let elite: Vec<(&Draws, f64)> = pool
            .iter()
            .filter(|d| event(d))
            .map(|d| (d, nominal.weight(d)))
            .collect();
        assert!(!elite.is_empty());
        for k in [1, 3] {
            let q = nominal.fit(&elite, 0.9, k);
            assert_ne!(q, nominal);
            let n = 40_000;
            let (mut s, mut s2, mut hits, mut wsum) = (0.0, 0.0, 0u32, 0.0);
            for _ in 0..n {
                let d = q.sample(&mut rng);
                let w = q.weight(&d);
                assert!(w <= 1.0 / 0.2 + 1e-9, "a weight above 1/mix: {w}");
                wsum += w;
                if event(&d) {
                    hits += 1;
                    s += w;
                    s2 += w * w;
                }
            }
            let mean = s / f64::from(n);
            let se = ((s2 / f64::from(n) - mean * mean) / f64::from(n)).sqrt();
            assert!(
                (mean - exact).abs() < 4.0 * se,
                "{k}: {mean} ± {se} vs {exact}"
            );
            // The proposal found the event far more often than the nominal law would.
            assert!(f64::from(hits) / f64::from(n) > 10.0 * exact, "{hits}");
            // Weights average to 1 (they are a density ratio).
            assert!(
                (wsum / f64::from(n) - 1.0).abs() < 0.05,
                "{}",
                wsum / f64::from(n)
            );
        }
    }
}
