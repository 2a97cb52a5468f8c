//! Adam over one flat parameter tensor, with its state in two tensors so checkpoints hold it
//! exactly (libtorch's optimizer state is not reachable through tch).

use tch::{Device, Kind, Tensor};

/// Adam (Kingma & Ba) with bias correction.
#[derive(Debug)]
pub struct Adam {
    /// First-moment estimate.
    pub m: Tensor,
    /// Second-moment estimate.
    pub v: Tensor,
    /// Steps taken.
    pub t: i64,
    /// Learning rate.
    pub lr: f64,
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
}

impl Adam {
    /// Zero state for `numel` parameters.
    pub fn new(numel: i64, lr: f64, device: Device) -> Self {
        Self {
            m: Tensor::zeros([numel], (Kind::Float, device)),
            v: Tensor::zeros([numel], (Kind::Float, device)),
            t: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// One step: `p ← p − lr · m̂ / (√v̂ + ε)`. Call under `no_grad`.
    pub fn step(&mut self, p: &mut Tensor, g: &Tensor) {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let _ = self.m.g_mul_scalar_(b1).g_add_(&(g * (1.0 - b1)));
        let _ = self.v.g_mul_scalar_(b2).g_add_(&(g.square() * (1.0 - b2)));
        let bc1 = 1.0 - b1.powi(self.t as i32);
        let bc2 = 1.0 - b2.powi(self.t as i32);
        let denom = (&self.v / bc2).sqrt() + self.eps;
        let _ = p.g_sub_(&(&self.m / denom * (self.lr / bc1)));
    }
}
