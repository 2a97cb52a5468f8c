//! The PPOA2C network in libtorch, as functional ops over one flat parameter tensor.
//!
//! Keeping every parameter in one leaf tensor makes the optimizer a handful of whole-tensor
//! ops (instead of a dozen small ones per layer) and its state two tensors that checkpoint
//! exactly. Layers are views into it, in the tensor order and PyTorch layout of
//! [`NetSpec::tensor_shapes`], so exported weights load into `nn.Linear` modules unchanged.

use skysep_sim::model::Param::{self, *};
use skysep_sim::model::{NetSpec, WeightsError, random_weights, to_safetensors};
use tch::{Device, Kind, Tensor};

/// The network: sizes, flat parameters and their layout.
#[derive(Debug)]
pub struct Ppoa2cNet {
    /// Sizes.
    pub spec: NetSpec,
    /// All parameters, concatenated in layout order (a leaf that requires grad).
    pub flat: Tensor,
    layout: Vec<(String, Vec<i64>, i64, i64)>,
}

/// Parameter views, in layout order (see [`Ppoa2cNet::params`]).
#[derive(Debug)]
pub struct Params(Vec<Tensor>);

/// concat(own, context) → fc1 → fc2 → actor logits `[B, 3]` and critic values `[B]`.
fn heads(params: &Params, own: Tensor, ctx: Tensor) -> (Tensor, Tensor) {
    let p = |q: Param| &params.0[q as usize];
    let h = Tensor::cat(&[own, ctx], 1)
        .linear(p(Fc1Weight), Some(p(Fc1Bias)))
        .relu()
        .linear(p(Fc2Weight), Some(p(Fc2Bias)))
        .relu();
    let logits = h.linear(p(ActorWeight), Some(p(ActorBias)));
    let value = h
        .linear(p(CriticWeight), Some(p(CriticBias)))
        .squeeze_dim(-1);
    (logits, value)
}

/// A batch of observations with only the real intruders, packed: ownship `[B, 4]`, intruder
/// rows `[M, 4]` and the sample each row belongs to, `owner` `[M]` (int64). A batch has ~1–2
/// real intruders per sample against a padded width of up to 20, so packing keeps every
/// intruder-sized tensor of the forward and backward passes about tenfold smaller than
/// padding would.
#[derive(Debug)]
pub struct PackedObs {
    /// Ownship features.
    pub own: Tensor,
    /// Real intruders' features.
    pub intr: Tensor,
    /// Sample index of each intruder row (rows are grouped by sample, in order).
    pub owner: Tensor,
    /// Intruder rows of each sample, `[B]` int64.
    pub counts: Tensor,
}

impl Ppoa2cNet {
    /// A freshly initialised network (PyTorch-style uniform init from `seed`).
    pub fn new(spec: NetSpec, seed: u64, device: Device) -> Self {
        Self::from_tensors(spec, &random_weights(spec, seed), device)
    }

    /// A network holding these `(name, shape, data)` tensors (in [`NetSpec::tensor_shapes`]
    /// order, already validated).
    pub fn from_tensors(
        spec: NetSpec,
        tensors: &[(String, Vec<usize>, Vec<f32>)],
        device: Device,
    ) -> Self {
        let mut flat = Vec::new();
        let mut layout = Vec::new();
        for (name, shape, data) in tensors {
            layout.push((
                name.clone(),
                shape.iter().map(|&d| d as i64).collect(),
                flat.len() as i64,
                data.len() as i64,
            ));
            flat.extend_from_slice(data);
        }
        let flat = Tensor::from_slice(&flat)
            .to_device(device)
            .set_requires_grad(true);
        Self { spec, flat, layout }
    }

    /// Number of parameters.
    pub fn numel(&self) -> i64 {
        self.layout.iter().map(|l| l.3).sum()
    }

    /// Device of the parameters.
    pub fn device(&self) -> Device {
        self.flat.device()
    }

    /// Views of every layer's parameters into the flat tensor. They stay valid across
    /// optimizer steps (which update `flat` in place), so an update builds them once.
    pub fn params(&self) -> Params {
        Params(
            self.layout
                .iter()
                .map(|(_, shape, off, n)| self.flat.narrow(0, *off, *n).view(shape.as_slice()))
                .collect(),
        )
    }

    /// Logits `[B, 3]` and values `[B]` of packed observations, with prebuilt parameter views
    /// (the pure-Rust forward computes the same: `learner/tests/parity.rs`).
    pub fn forward_packed(&self, params: &Params, obs: &PackedObs) -> (Tensor, Tensor) {
        let p = |q: Param| &params.0[q as usize];
        let b = obs.own.size()[0];
        let own = obs.own.linear(p(OwnEncWeight), Some(p(OwnEncBias))).relu();
        let intr = obs
            .intr
            .linear(p(IntrEncWeight), Some(p(IntrEncBias)))
            .relu();
        let q = own.linear::<&Tensor>(p(Attention), None);
        let scores =
            (&intr * q.index_select(0, &obs.owner)).sum_dim_intlist(-1, false, Kind::Float);
        // Softmax per sample over its rows; the per-sample max only stabilises exp, so it is
        // taken without gradient (the softmax does not depend on it).
        let max = tch::no_grad(|| {
            Tensor::segment_reduce(
                &scores,
                "max",
                Some(&obs.counts),
                None::<&Tensor>,
                None::<&Tensor>,
                0,
                false,
                f64::NEG_INFINITY,
            )
        });
        let e = (&scores - max.index_select(0, &obs.owner)).exp();
        let denom = Tensor::zeros([b], (Kind::Float, e.device())).index_add(0, &obs.owner, &e);
        let w = &e / denom.index_select(0, &obs.owner);
        // Samples without intruders get no rows, so their context stays zero.
        let ctx = Tensor::zeros([b, intr.size()[1]], (Kind::Float, intr.device())).index_add(
            0,
            &obs.owner,
            &(w.unsqueeze(1) * &intr),
        );
        heads(params, own, ctx)
    }

    /// The parameters as `(name, shape, data)` on the CPU.
    pub fn export(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let flat = tensor_to_vec(&self.flat);
        self.layout
            .iter()
            .map(|(name, shape, off, n)| {
                (
                    name.clone(),
                    shape.iter().map(|&d| d as usize).collect(),
                    flat[*off as usize..(*off + *n) as usize].to_vec(),
                )
            })
            .collect()
    }

    /// The weights as safetensors bytes tagged with `version`.
    pub fn to_safetensors(&self, version: u64) -> Result<Vec<u8>, WeightsError> {
        to_safetensors(&self.export(), version)
    }
}

/// Copies a float tensor to a `Vec<f32>` (any device).
pub fn tensor_to_vec(t: &Tensor) -> Vec<f32> {
    let t = t
        .detach()
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view(-1);
    let n = t.numel();
    let mut out = vec![0.0f32; n];
    t.copy_data(&mut out, n);
    out
}
