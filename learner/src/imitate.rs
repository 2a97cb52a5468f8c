//! Behaviour cloning into a PPOA2C network: PPO's warm start from a demonstrator's decisions
//! (the rule-based policy's; docs/learning.md#a-warm-start-from-the-rule-based-policy).
//!
//! The actor head learns the demonstrated action (cross-entropy) and the critic the
//! discounted return the demonstrations earned under the training reward, so the first PPO
//! updates take advantages from a critic that already knows the demonstrator's returns
//! instead of from noise. Adam's moments are zeroed and the version stays where it was
//! afterwards: PPO starts from the cloned weights as from fresh ones.

use std::ops::ControlFlow;

use serde::{Deserialize, Serialize};
use skysep_sim::seed;
use skysep_sim::trajectory::Transitions;
use tch::{Kind, Tensor};

use crate::adam::Adam;
use crate::ppo::{Batch, DeviceColumns, PpoConfig, Trainer, for_each_minibatch};

/// How long and how hard to clone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImitationConfig {
    /// Passes over the demonstrations.
    pub epochs: usize,
    /// Minibatch size.
    pub minibatch: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Weight of the critic's (return − V)² against the actor's cross-entropy.
    pub value_coef: f64,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        Self {
            epochs: 40,
            minibatch: 512,
            lr: 1e-3,
            value_coef: 0.5,
        }
    }
}

impl ImitationConfig {
    /// Why these settings cannot clone anything, if they cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.epochs == 0 || self.minibatch == 0 {
            return Err("epochs and minibatch must be at least 1".into());
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr <= 1.0) {
            return Err(format!("lr must be in (0, 1], not {}", self.lr));
        }
        if !(self.value_coef.is_finite() && (0.0..=100.0).contains(&self.value_coef)) {
            return Err(format!(
                "value_coef must be in [0, 100], not {}",
                self.value_coef
            ));
        }
        Ok(())
    }
}

/// What a cloning did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ImitationStats {
    /// Demonstrated decisions trained on.
    pub samples: usize,
    /// Minibatch steps taken.
    pub minibatches: usize,
    /// Mean cross-entropy over the last epoch.
    pub cross_entropy: f64,
    /// Mean (return − V)² over the last epoch.
    pub value_loss: f64,
    /// Share of the demonstrations whose greedy action the network now takes.
    pub agreement: f64,
}

/// Clones the decisions in `demos` (each row's action is the demonstrator's, its reward the
/// training reward) into `trainer`'s network; γ for the critic's returns is the trainer's.
/// Leaves the weights untouched and returns `None` if the clone turns out not finite.
pub fn imitate(
    trainer: &mut Trainer,
    demos: Transitions,
    cfg: &ImitationConfig,
) -> Option<ImitationStats> {
    if demos.is_empty() {
        return Some(ImitationStats::default());
    }
    // λ = 1 over zero values: each row's return is its flight's discounted reward to go.
    let mc = PpoConfig {
        lambda: 1.0,
        epochs: cfg.epochs,
        minibatch: cfg.minibatch,
        ..trainer.cfg
    };
    let zeroed = Transitions {
        value: vec![0.0; demos.len()],
        ..demos
    };
    let batch = Batch::new(zeroed, &mc);
    let dev = trainer.net.device();
    let cols = DeviceColumns::new(&batch, dev);
    let actions: Vec<i64> = batch
        .transitions
        .actions
        .iter()
        .map(|&a| i64::from(a))
        .collect();
    let actions = Tensor::from_slice(&actions).to_device(dev);
    let ret = Tensor::from_slice(&batch.ret).to_device(dev);
    let backup = tch::no_grad(|| trainer.net.flat.copy());
    let mut adam = Adam::new(trainer.net.numel(), cfg.lr, dev);
    let params = trainer.net.params();
    let per_epoch = batch.len().div_ceil(cfg.minibatch);
    let mut last = Tensor::zeros([2], (Kind::Float, dev));
    let mut steps = 0usize;
    let net = &mut trainer.net;
    for_each_minibatch(
        batch.len(),
        &mc,
        seed::imitation_order(trainer.seed),
        |chunk| {
            let (obs, sel) = cols.pack(&batch, chunk);
            let (logits, value) = net.forward_packed(&params, &obs);
            let ce = logits
                .log_softmax(-1, Kind::Float)
                .gather(1, &actions.index_select(0, &sel).unsqueeze(1), false)
                .mean(Kind::Float)
                .neg();
            let vl = (ret.index_select(0, &sel) - value)
                .square()
                .mean(Kind::Float);
            let loss = &ce + cfg.value_coef * &vl;
            net.flat.zero_grad();
            loss.backward();
            tch::no_grad(|| {
                let g = net.flat.grad();
                adam.step(&mut net.flat, &g);
                if steps.is_multiple_of(per_epoch) {
                    let _ = last.zero_();
                }
                let _ = last.g_add_(&Tensor::stack(&[ce.detach(), vl.detach()], 0));
            });
            steps += 1;
            ControlFlow::Continue(())
        },
    );
    let last = crate::net::tensor_to_vec(&last);
    let in_last = steps - (steps - 1) / per_epoch * per_epoch;
    let finite = crate::net::tensor_to_vec(&trainer.net.flat)
        .iter()
        .all(|v| v.is_finite());
    if !(finite && last.iter().all(|v| v.is_finite())) {
        tch::no_grad(|| trainer.net.flat.copy_(&backup));
        return None;
    }
    trainer.adam = Adam::new(trainer.net.numel(), trainer.cfg.lr, dev);
    let t = &batch.transitions;
    Some(ImitationStats {
        samples: batch.len(),
        minibatches: steps,
        cross_entropy: f64::from(last[0]) / in_last as f64,
        value_loss: f64::from(last[1]) / in_last as f64,
        agreement: agreement(trainer, t),
    })
}

/// Share of `t`'s rows whose recorded action is the network's greedy one (ties: the lowest
/// action, as [`skysep_sim::policy`]'s greedy choice takes).
pub fn agreement(trainer: &Trainer, t: &Transitions) -> f64 {
    if t.is_empty() {
        return 0.0;
    }
    let mut same = 0usize;
    trainer.heads_each(t, |i, z, _| {
        let best = (0..z.len()).fold(0, |b, k| if z[k] > z[b] { k } else { b });
        same += usize::from(best == t.actions[i] as usize);
    });
    same as f64 / t.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::model::{FEATURES, NetSpec};
    use tch::Device;

    /// Flights whose demonstrator accelerates when the first ownship feature is positive and
    /// decelerates otherwise, with a reward of 1 per step.
    fn demos(n: usize) -> Transitions {
        let mut t = Transitions::default();
        for i in 0..n {
            let x = if i % 2 == 0 { 0.8 } else { -0.8 };
            let own: [f32; FEATURES] = std::array::from_fn(|k| if k == 0 { x } else { 0.1 });
            t.push(
                (i / 10) as u32,
                &own,
                &[],
                if x > 0.0 { 0 } else { 2 },
                0.0,
                0.0,
                1.0,
            );
        }
        t
    }

    fn trainer() -> Trainer {
        Trainer::new(NetSpec::default(), PpoConfig::default(), 7, Device::Cpu)
    }

    #[test]
    fn a_clone_takes_the_demonstrated_action_and_its_critic_learns_the_return() {
        let mut t = trainer();
        let d = demos(400);
        let before = agreement(&t, &d);
        let cfg = ImitationConfig {
            epochs: 60,
            minibatch: 64,
            ..ImitationConfig::default()
        };
        let s = imitate(&mut t, d.clone(), &cfg).expect("finite");
        assert_eq!(s.samples, 400);
        assert!(
            s.agreement > 0.99,
            "agreement {} (before {before})",
            s.agreement
        );
        assert!(s.cross_entropy < 0.1, "cross-entropy {}", s.cross_entropy);
        // A reward of 1 per step over ten-step flights: the first row's return is
        // Σ γ^k, k < 10, and the critic learns it per row from the features alone only on
        // average, so the loss falls below the returns' own spread.
        let (values, _) = t.evaluate(&d);
        let mean: f32 = values.iter().sum::<f32>() / values.len() as f32;
        let g = t.cfg.gamma as f32;
        let mean_ret: f32 = (0..10)
            .map(|k| (0..10 - k).map(|j| g.powi(j)).sum::<f32>())
            .sum::<f32>()
            / 10.0;
        assert!((mean - mean_ret).abs() < 0.5, "mean V {mean} vs {mean_ret}");
        assert_eq!(t.version, 0);
        assert_eq!(t.adam.t, 0);
    }

    #[test]
    fn cloning_nothing_changes_nothing() {
        let mut t = trainer();
        let before = crate::net::tensor_to_vec(&t.net.flat);
        let s = imitate(&mut t, Transitions::default(), &ImitationConfig::default());
        assert_eq!(s, Some(ImitationStats::default()));
        assert_eq!(crate::net::tensor_to_vec(&t.net.flat), before);
    }

    #[test]
    fn settings_that_cannot_clone_are_refused_with_the_field_named() {
        let bad = |c: ImitationConfig| c.validate().unwrap_err();
        let d = ImitationConfig::default();
        assert!(bad(ImitationConfig { epochs: 0, ..d }).contains("epochs"));
        assert!(bad(ImitationConfig { lr: f64::NAN, ..d }).contains("lr"));
        assert!(bad(ImitationConfig { lr: 2.0, ..d }).contains("lr"));
        assert!(
            bad(ImitationConfig {
                value_coef: -1.0,
                ..d
            })
            .contains("value_coef")
        );
        assert!(d.validate().is_ok());
    }
}
