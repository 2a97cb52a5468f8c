//! The PPOA2C network contract shared by the actors' pure-Rust inference and the learner:
//! sizes ([`NetSpec`]), the tensors and their order ([`Param`]), the feature width, the
//! weights file's version key, safetensors (de)serialisation helpers, and the SIMD kernels.
//! Layer layout and tensor names are documented in docs/learning.md#the-network.

pub mod kernels;

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::Dtype;

pub use crate::observation::FEATURES;
pub use kernels::{dot, gemm};

/// Number of actions (decelerate, hold, accelerate).
pub const ACTIONS: usize = 3;

/// Metadata key holding the policy version in a weights file.
pub const VERSION_KEY: &str = "skysep.version";

/// Sizes of a PPOA2C network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct NetSpec {
    /// Embedding width E of both encoders and the attention.
    pub embed: usize,
    /// Width H of the two hidden layers.
    pub hidden: usize,
}

impl Default for NetSpec {
    fn default() -> Self {
        Self {
            embed: 64,
            hidden: 128,
        }
    }
}

impl NetSpec {
    /// `(name, [out, in] or [out])` of every tensor, in file order ([`Param::ALL`]).
    pub fn tensor_shapes(&self) -> Vec<(&'static str, Vec<usize>)> {
        Param::ALL
            .iter()
            .map(|p| (p.name(), p.shape(*self)))
            .collect()
    }

    /// Number of parameters of the whole network.
    pub fn numel(&self) -> usize {
        Param::ALL.iter().map(|p| p.numel(*self)).sum()
    }

    /// Where each parameter lies in the network's flat vector ([`Param::ALL`] order).
    pub fn offset(&self, p: Param) -> std::ops::Range<usize> {
        let start: usize = Param::ALL[..p as usize]
            .iter()
            .map(|q| q.numel(*self))
            .sum();
        start..start + p.numel(*self)
    }
}

/// One parameter tensor of the network, in file and flat-vector order. Weights use PyTorch's
/// `nn.Linear` layout `[out, in]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Param {
    /// Ownship encoder weight `[E, 4]`.
    OwnEncWeight,
    /// Ownship encoder bias `[E]`.
    OwnEncBias,
    /// Intruder encoder weight `[E, 4]`.
    IntrEncWeight,
    /// Intruder encoder bias `[E]`.
    IntrEncBias,
    /// Attention `[E, E]` (no bias): query = W · ownship embedding.
    Attention,
    /// First hidden layer weight `[H, 2E]`.
    Fc1Weight,
    /// First hidden layer bias `[H]`.
    Fc1Bias,
    /// Second hidden layer weight `[H, H]`.
    Fc2Weight,
    /// Second hidden layer bias `[H]`.
    Fc2Bias,
    /// Actor head weight `[3, H]`.
    ActorWeight,
    /// Actor head bias `[3]`.
    ActorBias,
    /// Critic head weight `[1, H]`.
    CriticWeight,
    /// Critic head bias `[1]`.
    CriticBias,
}

impl Param {
    /// Every parameter, in file order.
    pub const ALL: [Param; 13] = [
        Param::OwnEncWeight,
        Param::OwnEncBias,
        Param::IntrEncWeight,
        Param::IntrEncBias,
        Param::Attention,
        Param::Fc1Weight,
        Param::Fc1Bias,
        Param::Fc2Weight,
        Param::Fc2Bias,
        Param::ActorWeight,
        Param::ActorBias,
        Param::CriticWeight,
        Param::CriticBias,
    ];

    /// Its tensor name in weights files (PyTorch `state_dict` style).
    pub fn name(self) -> &'static str {
        match self {
            Param::OwnEncWeight => "own_enc.weight",
            Param::OwnEncBias => "own_enc.bias",
            Param::IntrEncWeight => "intr_enc.weight",
            Param::IntrEncBias => "intr_enc.bias",
            Param::Attention => "attention.weight",
            Param::Fc1Weight => "fc1.weight",
            Param::Fc1Bias => "fc1.bias",
            Param::Fc2Weight => "fc2.weight",
            Param::Fc2Bias => "fc2.bias",
            Param::ActorWeight => "actor.weight",
            Param::ActorBias => "actor.bias",
            Param::CriticWeight => "critic.weight",
            Param::CriticBias => "critic.bias",
        }
    }

    /// Its shape for network sizes `spec`.
    pub fn shape(self, spec: NetSpec) -> Vec<usize> {
        let (e, h) = (spec.embed, spec.hidden);
        match self {
            Param::OwnEncWeight | Param::IntrEncWeight => vec![e, FEATURES],
            Param::OwnEncBias | Param::IntrEncBias => vec![e],
            Param::Attention => vec![e, e],
            Param::Fc1Weight => vec![h, 2 * e],
            Param::Fc1Bias | Param::Fc2Bias => vec![h],
            Param::Fc2Weight => vec![h, h],
            Param::ActorWeight => vec![ACTIONS, h],
            Param::ActorBias => vec![ACTIONS],
            Param::CriticWeight => vec![1, h],
            Param::CriticBias => vec![1],
        }
    }

    /// Its number of values for network sizes `spec`.
    pub fn numel(self, spec: NetSpec) -> usize {
        self.shape(spec).iter().product()
    }
}

/// Why weights were refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WeightsError {
    /// Not a safetensors file.
    #[error("weights are not valid safetensors: {0}")]
    Format(String),
    /// A required tensor is absent.
    #[error("weights lack tensor `{0}`")]
    Missing(String),
    /// A tensor has an unexpected dtype (f32 is required).
    #[error("tensor `{name}` has dtype {dtype}, expected F32")]
    Dtype {
        /// Tensor name.
        name: String,
        /// Its dtype.
        dtype: String,
    },
    /// A tensor has the wrong shape.
    #[error("tensor `{name}` has shape {got:?}, expected {want:?}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Its shape.
        got: Vec<usize>,
        /// The shape the network needs.
        want: Vec<usize>,
    },
    /// A tensor holds NaN or infinity.
    #[error("tensor `{0}` holds a non-finite value")]
    NonFinite(String),
    /// A tensor not part of the network.
    #[error("unexpected tensor `{0}`")]
    Unexpected(String),
}

/// Serialises weights given as `(name, shape, data)` into safetensors bytes with a version.
pub fn to_safetensors(
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    version: u64,
) -> Result<Vec<u8>, WeightsError> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, d)| d.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| {
            safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| WeightsError::Format(e.to_string()))?;
    let meta = HashMap::from([(VERSION_KEY.to_string(), version.to_string())]);
    safetensors::serialize(views, Some(meta)).map_err(|e| WeightsError::Format(e.to_string()))
}

/// Random weights of `spec` (PyTorch-style uniform init), as safetensors bytes: for tests,
/// benchmarks and a learner's version 0.
pub fn random_weights(spec: NetSpec, seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    spec.tensor_shapes()
        .into_iter()
        .map(|(name, shape)| {
            let fan_in = if shape.len() == 2 { shape[1] } else { shape[0] };
            let bound = 1.0 / (fan_in as f32).sqrt();
            let n: usize = shape.iter().product();
            let data = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
            (name.to_string(), shape, data)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_tile_the_flat_vector_in_file_order() {
        let spec = NetSpec::default();
        let mut at = 0;
        for p in Param::ALL {
            assert_eq!(spec.offset(p).start, at, "{p:?}");
            at = spec.offset(p).end;
        }
        assert_eq!(at, spec.numel());
        assert_eq!(spec.numel(), 38_276);
    }
}
