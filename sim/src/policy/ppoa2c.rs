//! PPOA2C inference in pure Rust: the learner's attention actor–critic network, evaluated
//! from safetensors weights with no libtorch.
//!
//! Network ([docs/learning.md](../../../docs/learning.md#the-network): tensor names and shapes): ownship encoder
//! `own_enc` (4→E, ReLU), intruder encoder `intr_enc` (4→E, ReLU), multiplicative attention
//! `attention` (E×E, no bias) with the ownship embedding as query over the real intruders
//! only (softmax over them; a zero context with none), concat (2E) → `fc1` (H, ReLU) →
//! `fc2` (H, ReLU) → `actor` (3 logits) and `critic` (1). Weights use PyTorch's
//! `nn.Linear` layout `[out, in]`; E = 64 and H = 128 by default, and other sizes load too.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::{Dtype, SafeTensors};

use crate::model::{ACTIONS, FEATURES, NetSpec, Param, VERSION_KEY, WeightsError, dot, gemm};
use crate::policy::decide::Policy;
use crate::{Action, Env};

/// A dense layer stored transposed (`[in, out]`, row-major) for the batched product, and
/// as given (`[out, in]`) for narrow layers, which are dot products instead.
#[derive(Debug, Clone)]
struct Dense {
    w: Vec<f32>,
    w_t: Vec<f32>,
    b: Vec<f32>,
    fan_in: usize,
    fan_out: usize,
}

impl Dense {
    fn from(w: &[f32], b: Option<&[f32]>, fan_out: usize, fan_in: usize) -> Self {
        let mut w_t = vec![0.0; w.len()];
        for o in 0..fan_out {
            for i in 0..fan_in {
                w_t[i * fan_out + o] = w[o * fan_in + i];
            }
        }
        Self {
            w: w.to_vec(),
            w_t,
            b: b.map_or_else(|| vec![0.0; fan_out], <[f32]>::to_vec),
            fan_in,
            fan_out,
        }
    }

    /// `y[m, out] = act(x[m, in] · Wᵀ + b)`; x rows may be strided by `x_stride`.
    fn forward(&self, x: &[f32], m: usize, x_stride: usize, y: &mut [f32], relu: bool) {
        let n = self.fan_out;
        for row in y[..m * n].chunks_exact_mut(n) {
            row.copy_from_slice(&self.b);
        }
        if n < 8 {
            // The heads: a handful of long dot products per row.
            for (r, row) in y[..m * n].chunks_exact_mut(n).enumerate() {
                let xr = &x[r * x_stride..r * x_stride + self.fan_in];
                for (o, v) in row.iter_mut().enumerate() {
                    *v += dot(xr, &self.w[o * self.fan_in..(o + 1) * self.fan_in]);
                }
            }
        } else {
            gemm(m, self.fan_in, n, x, x_stride, &self.w_t, y);
        }
        if relu {
            for v in &mut y[..m * n] {
                *v = v.max(0.0);
            }
        }
    }
}

/// Validated PPOA2C weights of one version, ready for inference.
#[derive(Debug, Clone)]
pub struct Ppoa2cWeights {
    /// Network sizes.
    pub spec: NetSpec,
    /// Policy version that produced them.
    pub version: u64,
    own: Dense,
    intr: Dense,
    att: Dense,
    fc1: Dense,
    fc2: Dense,
    actor: Dense,
    critic: Dense,
}

impl Ppoa2cWeights {
    /// Parses and validates safetensors bytes (a weights file, or a learner checkpoint whose
    /// `adam.*` optimizer tensors are ignored); sizes are read from the tensors' shapes. The
    /// version comes from the `skysep.version` metadata entry (0 when absent).
    pub fn from_safetensors(bytes: &[u8]) -> Result<Self, WeightsError> {
        let (_, meta) =
            SafeTensors::read_metadata(bytes).map_err(|e| WeightsError::Format(e.to_string()))?;
        let version = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(VERSION_KEY))
            .map_or(Ok(0), |v| v.parse::<u64>())
            .map_err(|e| WeightsError::Format(format!("metadata {VERSION_KEY}: {e}")))?;
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| WeightsError::Format(e.to_string()))?;
        let mut tensors = Vec::with_capacity(Param::ALL.len());
        for p in Param::ALL {
            let name = p.name();
            let view = st
                .tensor(name)
                .map_err(|_| WeightsError::Missing(name.into()))?;
            if view.dtype() != Dtype::F32 {
                return Err(WeightsError::Dtype {
                    name: name.into(),
                    dtype: format!("{:?}", view.dtype()),
                });
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            tensors.push((name.to_string(), view.shape().to_vec(), data));
        }
        let w = Self::from_tensors(&tensors, version)?;
        for name in st.names() {
            // A learner checkpoint also carries its optimizer state; that is not weights.
            if !Param::ALL.iter().any(|p| p.name() == name) && !name.starts_with("adam.") {
                return Err(WeightsError::Unexpected(name.to_string()));
            }
        }
        Ok(w)
    }

    /// Validates weights given as `(name, shape, data)` (what a learner's network exports):
    /// every parameter present once, of its shape for the sizes read from the encoder and
    /// first layer, finite; nothing else. The learner's `Act` decides with these, taken
    /// straight from its tensors rather than through safetensors bytes.
    pub fn from_tensors(
        tensors: &[(String, Vec<usize>, Vec<f32>)],
        version: u64,
    ) -> Result<Self, WeightsError> {
        let find = |name: &str| {
            tensors
                .iter()
                .find(|t| t.0 == name)
                .ok_or_else(|| WeightsError::Missing(name.into()))
        };
        let spec = NetSpec {
            embed: find(Param::OwnEncWeight.name())?
                .1
                .first()
                .copied()
                .unwrap_or(0),
            hidden: find(Param::Fc1Weight.name())?
                .1
                .first()
                .copied()
                .unwrap_or(0),
        };
        let mut t: HashMap<Param, &[f32]> = HashMap::new();
        for p in Param::ALL {
            let (name, want) = (p.name(), p.shape(spec));
            let (_, shape, data) = find(name)?;
            if *shape != want {
                return Err(WeightsError::Shape {
                    name: name.into(),
                    got: shape.clone(),
                    want,
                });
            }
            if data.len() != want.iter().product::<usize>() {
                return Err(WeightsError::Format(format!(
                    "tensor `{name}`: {} values for shape {want:?}",
                    data.len()
                )));
            }
            if data.iter().any(|x| !x.is_finite()) {
                return Err(WeightsError::NonFinite(name.into()));
            }
            t.insert(p, data);
        }
        if let Some((name, _, _)) = tensors
            .iter()
            .find(|(n, _, _)| !Param::ALL.iter().any(|p| p.name() == n))
        {
            return Err(WeightsError::Unexpected(name.clone()));
        }
        if tensors.len() != Param::ALL.len() {
            return Err(WeightsError::Format(format!(
                "{} tensors for the network's {} parameters",
                tensors.len(),
                Param::ALL.len()
            )));
        }
        let (e, h) = (spec.embed, spec.hidden);
        let g = |p: Param| t.get(&p).copied().unwrap_or(&[]);
        use Param::*;
        Ok(Self {
            spec,
            version,
            own: Dense::from(g(OwnEncWeight), Some(g(OwnEncBias)), e, FEATURES),
            intr: Dense::from(g(IntrEncWeight), Some(g(IntrEncBias)), e, FEATURES),
            att: Dense::from(g(Attention), None, e, e),
            fc1: Dense::from(g(Fc1Weight), Some(g(Fc1Bias)), h, 2 * e),
            fc2: Dense::from(g(Fc2Weight), Some(g(Fc2Bias)), h, h),
            actor: Dense::from(g(ActorWeight), Some(g(ActorBias)), ACTIONS, h),
            critic: Dense::from(g(CriticWeight), Some(g(CriticBias)), 1, h),
        })
    }

    /// Forward pass for `own.len()` aircraft. `intr[b]` holds aircraft b's real intruders
    /// (already without padding). Writes `logits[b*3..]` and `values[b]`.
    pub fn forward(
        &self,
        own: &[[f32; FEATURES]],
        intr: &[&[[f32; FEATURES]]],
        ws: &mut Workspace,
        logits: &mut Vec<f32>,
        values: &mut Vec<f32>,
    ) {
        self.forward_iter(own, intr.iter().copied(), ws, logits, values);
    }

    /// [`Ppoa2cWeights::forward`] with aircraft b's intruders as the b-th item of `intr`, so
    /// a caller need not collect them (the policy's hot path allocates nothing).
    pub fn forward_iter<'a>(
        &self,
        own: &[[f32; FEATURES]],
        intr: impl IntoIterator<Item = &'a [[f32; FEATURES]]>,
        ws: &mut Workspace,
        logits: &mut Vec<f32>,
        values: &mut Vec<f32>,
    ) {
        let b = own.len();
        let (e, h) = (self.spec.embed, self.spec.hidden);
        ws.x_own.clear();
        ws.x_own.extend(own.iter().flatten());
        ws.x_intr.clear();
        ws.offsets.clear();
        ws.offsets.push(0);
        for list in intr {
            ws.x_intr.extend(list.iter().flatten());
            ws.offsets.push(ws.x_intr.len() / FEATURES);
        }
        let t = ws.x_intr.len() / FEATURES;
        ws.own_emb.resize(b * e, 0.0);
        ws.intr_emb.resize(t * e, 0.0);
        ws.query.resize(b * e, 0.0);
        ws.joint.resize(b * 2 * e, 0.0);
        ws.h1.resize(b * h, 0.0);
        ws.h2.resize(b * h, 0.0);
        self.own
            .forward(&ws.x_own, b, FEATURES, &mut ws.own_emb, true);
        self.intr
            .forward(&ws.x_intr, t, FEATURES, &mut ws.intr_emb, true);
        self.att.forward(&ws.own_emb, b, e, &mut ws.query, false);
        for k in 0..b {
            let joint = &mut ws.joint[k * 2 * e..(k + 1) * 2 * e];
            joint[..e].copy_from_slice(&ws.own_emb[k * e..(k + 1) * e]);
            let ctx = &mut joint[e..];
            ctx.fill(0.0);
            let (lo, hi) = (ws.offsets[k], ws.offsets[k + 1]);
            if hi == lo {
                continue;
            }
            let q = &ws.query[k * e..(k + 1) * e];
            ws.scores.clear();
            for r in lo..hi {
                let emb = &ws.intr_emb[r * e..(r + 1) * e];
                ws.scores
                    .push(emb.iter().zip(q).map(|(a, b)| a * b).sum::<f32>());
            }
            let max = ws.scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut z = 0.0;
            for s in &mut ws.scores {
                *s = (*s - max).exp();
                z += *s;
            }
            for (r, w) in (lo..hi).zip(&ws.scores) {
                let w = w / z;
                for (c, v) in ctx.iter_mut().zip(&ws.intr_emb[r * e..(r + 1) * e]) {
                    *c += w * v;
                }
            }
        }
        self.fc1.forward(&ws.joint, b, 2 * e, &mut ws.h1, true);
        self.fc2.forward(&ws.h1, b, h, &mut ws.h2, true);
        logits.resize(b * ACTIONS, 0.0);
        values.resize(b, 0.0);
        self.actor.forward(&ws.h2, b, h, logits, false);
        self.critic.forward(&ws.h2, b, h, values, false);
    }
}

/// Reusable buffers for [`Ppoa2cWeights::forward`].
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    x_own: Vec<f32>,
    x_intr: Vec<f32>,
    offsets: Vec<usize>,
    own_emb: Vec<f32>,
    intr_emb: Vec<f32>,
    query: Vec<f32>,
    joint: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    scores: Vec<f32>,
}

/// How a PPOA2C policy turns logits into actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionMode {
    /// Sample from the softmax (training rollouts).
    Sample,
    /// Take the most likely action (evaluation).
    Greedy,
}

/// A fleet policy backed by PPOA2C weights.
#[derive(Debug, Clone)]
pub struct Ppoa2cPolicy {
    weights: std::sync::Arc<Ppoa2cWeights>,
    mode: ActionMode,
    rng: ChaCha8Rng,
    ws: Workspace,
    own: Vec<[f32; FEATURES]>,
    logits: Vec<f32>,
    values: Vec<f32>,
    logp: Vec<f32>,
}

impl Ppoa2cPolicy {
    /// A policy acting with `weights` in `mode`.
    pub fn new(weights: std::sync::Arc<Ppoa2cWeights>, mode: ActionMode) -> Self {
        Self {
            weights,
            mode,
            rng: ChaCha8Rng::seed_from_u64(0),
            ws: Workspace::default(),
            own: Vec::new(),
            logits: Vec::new(),
            values: Vec::new(),
            logp: Vec::new(),
        }
    }

    /// Swaps in newer weights (takes effect at the next decision).
    pub fn set_weights(&mut self, weights: std::sync::Arc<Ppoa2cWeights>) {
        self.weights = weights;
    }

    /// The weights in use.
    pub fn weights(&self) -> &std::sync::Arc<Ppoa2cWeights> {
        &self.weights
    }

    /// Log-probability of the chosen action and the value estimate for each aircraft of the
    /// last [`Policy::act`] call.
    pub fn last_outputs(&self) -> (&[f32], &[f32]) {
        (&self.logp, &self.values)
    }
}

impl Policy for Ppoa2cPolicy {
    fn name(&self) -> &str {
        "ppoa2c"
    }

    fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
        Some(self.last_outputs())
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    fn act(&mut self, env: &Env, ids: &[usize], out: &mut [Action]) {
        self.own.clear();
        self.own
            .extend(ids.iter().map(|&i| *env.ownship_features(i)));
        let intr = ids
            .iter()
            .map(|&i| &env.intruder_features(i)[..env.intruder_count(i)]);
        self.weights.forward_iter(
            &self.own,
            intr,
            &mut self.ws,
            &mut self.logits,
            &mut self.values,
        );
        self.logp.clear();
        for (k, o) in out.iter_mut().enumerate().take(ids.len()) {
            let (a, logp) = choose(
                &self.logits[k * ACTIONS..(k + 1) * ACTIONS],
                self.mode,
                &mut self.rng,
            );
            self.logp.push(logp);
            *o = Action::ALL[a];
        }
    }
}

/// One episode's action draws, reproducible per episode: a learner's `Act` and an actor's
/// batched forward decide each episode's rows with one of these, seeded as local inference
/// is, so one seed and one set of weights give the same actions wherever the forward runs.
#[derive(Debug, Clone)]
pub struct Sampler {
    mode: ActionMode,
    rng: ChaCha8Rng,
}

impl Sampler {
    /// `mode`'s draws, seeded with the episode's policy seed.
    pub fn new(mode: ActionMode, seed: u64) -> Self {
        Self {
            mode,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Actions and their log-probabilities for each row of `logits` (`rows × 3`), in order.
    pub fn decide(&mut self, logits: &[f32]) -> (Vec<u32>, Vec<f32>) {
        logits
            .chunks_exact(ACTIONS)
            .map(|l| {
                let (a, logp) = choose(l, self.mode, &mut self.rng);
                (a as u32, logp)
            })
            .unzip()
    }
}

/// The action `mode` takes from one aircraft's `logits` (drawing from `rng` when sampling),
/// with its log-probability. Local inference and a learner's `Act` both decide here, so one
/// seed and one set of weights give the same actions either way.
pub fn choose(logits: &[f32], mode: ActionMode, rng: &mut ChaCha8Rng) -> (usize, f32) {
    let l = logits;
    let max = l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = l.iter().map(|x| (x - max).exp()).sum();
    let a = match mode {
        ActionMode::Greedy => (0..l.len()).fold(0, |best, j| if l[j] > l[best] { j } else { best }),
        ActionMode::Sample => {
            let u: f32 = rng.random::<f32>() * z;
            let mut acc = 0.0;
            let mut pick = l.len() - 1;
            for (j, x) in l.iter().enumerate() {
                acc += (x - max).exp();
                if u < acc {
                    pick = j;
                    break;
                }
            }
            pick
        }
    };
    (a, l[a] - max - z.ln())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{random_weights, to_safetensors};

    fn weights(seed: u64) -> Ppoa2cWeights {
        let bytes = to_safetensors(&random_weights(NetSpec::default(), seed), 7).unwrap();
        Ppoa2cWeights::from_safetensors(&bytes).unwrap()
    }

    #[test]
    fn round_trips_with_version() {
        let w = weights(1);
        assert_eq!(w.version, 7);
        assert_eq!(w.spec, NetSpec::default());
    }

    #[test]
    fn rejects_bad_weights_precisely() {
        let mut t = random_weights(NetSpec::default(), 1);
        t[4].2[3] = f32::NAN;
        let e = Ppoa2cWeights::from_safetensors(&to_safetensors(&t, 1).unwrap()).unwrap_err();
        assert_eq!(e, WeightsError::NonFinite("attention.weight".into()));
        let mut t = random_weights(NetSpec::default(), 1);
        t[7] = ("fc2.weight".into(), vec![128, 127], vec![0.0; 128 * 127]);
        let e = Ppoa2cWeights::from_safetensors(&to_safetensors(&t, 1).unwrap()).unwrap_err();
        assert!(
            matches!(e, WeightsError::Shape { ref name, .. } if name == "fc2.weight"),
            "{e}"
        );
        let mut t = random_weights(NetSpec::default(), 1);
        t.remove(12);
        let e = Ppoa2cWeights::from_safetensors(&to_safetensors(&t, 1).unwrap()).unwrap_err();
        assert_eq!(e, WeightsError::Missing("critic.bias".into()));
        assert!(matches!(
            Ppoa2cWeights::from_safetensors(b"not a file"),
            Err(WeightsError::Format(_))
        ));
    }

    #[test]
    fn weights_from_tensors_decide_as_their_safetensors_bytes_and_bad_ones_are_named() {
        let t = random_weights(NetSpec::default(), 3);
        let direct = Ppoa2cWeights::from_tensors(&t, 9).unwrap();
        let parsed = Ppoa2cWeights::from_safetensors(&to_safetensors(&t, 9).unwrap()).unwrap();
        assert_eq!((direct.version, direct.spec), (parsed.version, parsed.spec));
        let own = [[0.5, 0.4, 0.5, 0.0], [0.1, 0.2, -0.3, 1.0]];
        let a: [[f32; 4]; 2] = [[0.3, 0.5, 0.5, 0.0], [0.9, 0.1, 0.0, -1.0]];
        let mut ws = Workspace::default();
        let (mut l1, mut v1, mut l2, mut v2) = (vec![], vec![], vec![], vec![]);
        direct.forward(&own, &[&a, &[]], &mut ws, &mut l1, &mut v1);
        parsed.forward(&own, &[&a, &[]], &mut ws, &mut l2, &mut v2);
        assert_eq!((l1, v1), (l2, v2));

        let mut short = t.clone();
        short[0].2.pop();
        assert!(matches!(
            Ppoa2cWeights::from_tensors(&short, 1),
            Err(WeightsError::Format(m)) if m.contains("values for shape")
        ));
        let mut twice = t.clone();
        twice.push(t[1].clone());
        assert!(matches!(
            Ppoa2cWeights::from_tensors(&twice, 1),
            Err(WeightsError::Format(_))
        ));
        let mut extra = t.clone();
        extra.push(("head.weight".into(), vec![1], vec![0.0]));
        assert_eq!(
            Ppoa2cWeights::from_tensors(&extra, 1).unwrap_err(),
            WeightsError::Unexpected("head.weight".into())
        );
        let mut inf = t;
        inf[2].2[0] = f32::INFINITY;
        assert!(matches!(
            Ppoa2cWeights::from_tensors(&inf, 1),
            Err(WeightsError::NonFinite(_))
        ));
    }

    #[test]
    fn no_intruders_means_zero_context_and_order_does_not_matter() {
        let w = weights(2);
        let mut ws = Workspace::default();
        let (mut l1, mut v1, mut l2, mut v2) = (vec![], vec![], vec![], vec![]);
        let own = [[0.5, 0.4, 0.5, 0.0], [0.1, 0.2, -0.3, 1.0]];
        let a: [[f32; 4]; 2] = [[0.3, 0.5, 0.5, 0.0], [0.9, 0.1, 0.0, -1.0]];
        let b: [[f32; 4]; 2] = [a[1], a[0]];
        w.forward(&own, &[&a, &[]], &mut ws, &mut l1, &mut v1);
        w.forward(&own, &[&b, &[]], &mut ws, &mut l2, &mut v2);
        for (x, y) in l1.iter().zip(&l2) {
            assert!((x - y).abs() < 1e-6, "attention is permutation-invariant");
        }
        // Batch composition does not change a row's output.
        let (mut l3, mut v3) = (vec![], vec![]);
        w.forward(&own[1..], &[&[]], &mut ws, &mut l3, &mut v3);
        assert!((l3[0] - l1[3]).abs() < 1e-6 && (v3[0] - v1[1]).abs() < 1e-6);
    }
}
