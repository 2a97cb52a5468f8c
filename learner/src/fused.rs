//! The PPO minibatch step written out by hand for the CPU: forward pass, PPO loss, backward
//! pass, gradient clipping and Adam over plain `f32` buffers, with libtorch's BLAS for the
//! dense products only.
//!
//! Eager autograd spends most of a CPU update dispatching ~150 small ops per minibatch, a few
//! µs each, around ~35 ms of real arithmetic. Here a minibatch is 16 matrix products plus
//! loops over cache-resident buffers. It computes the same function as
//! [`crate::net::Ppoa2cNet::forward_packed`] and the loss of [`crate::ppo::Trainer::update`];
//! results differ from the autograd path by float reassociation only (tests hold gradients
//! and updated weights within 1e-5 of it).

// The only unsafe code of the learner: borrowing slices as libtorch tensors for its BLAS
// (`Mat::view`, `gemm`), each view dropped before the borrow ends.
#![allow(unsafe_code)]

use skysep_sim::model::FEATURES;
use skysep_sim::model::Param::{self, *};
use skysep_sim::model::{ACTIONS, NetSpec, dot};
use tch::{Device, Kind, Tensor};

/// Where each parameter lies in the flat vector ([`Param::ALL`] order), precomputed.
#[derive(Debug, Clone)]
pub struct FlatLayout {
    /// Embedding width.
    pub e: usize,
    /// Hidden width.
    pub h: usize,
    ranges: [std::ops::Range<usize>; Param::ALL.len()],
    len: usize,
}

impl FlatLayout {
    /// The layout of `spec`.
    pub fn new(spec: NetSpec) -> Self {
        Self {
            e: spec.embed,
            h: spec.hidden,
            ranges: Param::ALL.map(|p| spec.offset(p)),
            len: spec.numel(),
        }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the network has no parameters (never, for a valid spec).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn range(&self, p: Param) -> std::ops::Range<usize> {
        self.ranges[p as usize].clone()
    }
}

/// Row-major matrix operand: data, stored rows × cols, and whether to use its transpose.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    t: bool,
}

fn m(data: &[f32], rows: usize, cols: usize) -> Mat<'_> {
    Mat {
        data,
        rows,
        cols,
        t: false,
    }
}

fn mt(data: &[f32], rows: usize, cols: usize) -> Mat<'_> {
    Mat {
        data,
        rows,
        cols,
        t: true,
    }
}

impl Mat<'_> {
    fn shape(&self) -> (usize, usize) {
        if self.t {
            (self.cols, self.rows)
        } else {
            (self.rows, self.cols)
        }
    }

    /// A libtorch view of the borrowed data (no copy).
    ///
    /// # Safety
    /// The tensor must not outlive `self.data` and must not be written through.
    unsafe fn view(&self) -> Tensor {
        let (size, strides) = if self.t {
            ([self.cols as i64, self.rows as i64], [1, self.cols as i64])
        } else {
            ([self.rows as i64, self.cols as i64], [self.cols as i64, 1])
        };
        unsafe {
            Tensor::from_blob(
                self.data.as_ptr().cast(),
                &size,
                &strides,
                Kind::Float,
                Device::Cpu,
            )
        }
    }
}

/// `out[m×n] = op(a) · op(b)` through libtorch's CPU BLAS, writing into `out` in place.
fn gemm(out: &mut [f32], a: Mat<'_>, b: Mat<'_>) {
    let (rows, k) = a.shape();
    let (k2, cols) = b.shape();
    assert!(k == k2 && a.data.len() >= a.rows * a.cols && b.data.len() >= b.rows * b.cols);
    assert!(out.len() >= rows * cols);
    if rows == 0 || cols == 0 {
        return;
    }
    if k == 0 {
        out[..rows * cols].fill(0.0);
        return;
    }
    // SAFETY: the views borrow `a`, `b` and `out` only for this call and are dropped before
    // it returns; `out`'s view has exactly the product's shape, so libtorch writes into it
    // without resizing, and nothing else aliases `out` meanwhile.
    unsafe {
        let (va, vb) = (a.view(), b.view());
        let vo = Tensor::from_blob(
            out.as_mut_ptr().cast(),
            &[rows as i64, cols as i64],
            &[cols as i64, 1],
            Kind::Float,
            Device::Cpu,
        );
        let _ = va.mm_out(&vo, &vb);
    }
}

/// One minibatch: `b` samples with their real intruders packed by sample (`starts`, CSR).
#[derive(Debug, Default, Clone)]
pub struct Minibatch {
    /// Samples.
    pub b: usize,
    /// Ownship features `[b, 4]`.
    pub own: Vec<f32>,
    /// Intruder features `[rows, 4]`, grouped by sample.
    pub intr: Vec<f32>,
    /// Sample i's intruder rows are `starts[i]..starts[i + 1]` (`b + 1` entries).
    pub starts: Vec<usize>,
    /// Action taken.
    pub actions: Vec<u8>,
    /// Log-probability of it under the acting policy.
    pub old_logp: Vec<f32>,
    /// Advantages (normalised here if the config says so).
    pub adv: Vec<f32>,
    /// Returns.
    pub ret: Vec<f32>,
    /// Importance weight of each sample's (normalised) advantage: the truncated ratio of the
    /// proximal policy `old_logp` over the behaviour policy (docs/learning.md#learning-under-lag);
    /// empty means 1 everywhere.
    pub weight: Vec<f32>,
}

impl Minibatch {
    /// Empties it, keeping the allocations.
    pub fn clear(&mut self) {
        self.b = 0;
        self.own.clear();
        self.intr.clear();
        self.starts.clear();
        self.starts.push(0);
        self.actions.clear();
        self.old_logp.clear();
        self.adv.clear();
        self.ret.clear();
        self.weight.clear();
    }
}

/// The loss's settings (from [`crate::PpoConfig`]).
#[derive(Debug, Clone, Copy)]
pub struct LossConfig {
    /// PPO clip ε.
    pub clip: f32,
    /// Entropy bonus β.
    pub entropy: f32,
    /// Value-loss weight.
    pub value_coef: f32,
    /// Normalise advantages over the minibatch.
    pub normalize_advantages: bool,
}

/// Minibatch means: clipped surrogate loss, value loss, entropy, approximate KL, clip fraction.
pub type LossStats = [f64; 5];

/// Activation and gradient buffers, reused across minibatches.
#[derive(Debug, Default)]
pub struct Workspace {
    o: Vec<f32>,
    ix: Vec<f32>,
    q: Vec<f32>,
    w: Vec<f32>,
    x: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    wh: Vec<f32>,
    head: Vec<f32>,
    dhead: Vec<f32>,
    dwh: Vec<f32>,
    dh2: Vec<f32>,
    dh1: Vec<f32>,
    dx: Vec<f32>,
    do_: Vec<f32>,
    dq: Vec<f32>,
    dix: Vec<f32>,
    tmp: Vec<f32>,
}

fn sized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    v.resize(n, 0.0);
    &mut v[..n]
}

/// Adds `bias` to every row of `y` (`[rows, bias.len()]`) and applies ReLU.
fn bias_relu(y: &mut [f32], bias: &[f32]) {
    for row in y.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v = (*v + b).max(0.0);
        }
    }
}

/// Zeroes `dy` where the ReLU output `y` was not positive.
fn relu_back(dy: &mut [f32], y: &[f32]) {
    // A select with an unconditional store, so it vectorises (a conditional store doesn't).
    for (d, v) in dy.iter_mut().zip(y) {
        *d = if *v > 0.0 { *d } else { 0.0 };
    }
}

/// Column sums of `dy` (`[rows, out.len()]`) into `out`.
fn col_sums(out: &mut [f32], dy: &[f32]) {
    out.fill(0.0);
    for row in dy.chunks_exact(out.len()) {
        for (o, d) in out.iter_mut().zip(row) {
            *o += d;
        }
    }
}

/// The network's heads for `mb`'s observations (its other columns are not read): `[b, 4]`,
/// three logits then the value per sample, in `ws` (the activations the backward pass needs
/// stay there too).
pub fn forward<'w>(
    params: &[f32],
    lay: &FlatLayout,
    mb: &Minibatch,
    ws: &'w mut Workspace,
) -> &'w [f32] {
    let (e, h, b) = (lay.e, lay.h, mb.b);
    let rows = mb.starts[b];
    let p = |q: Param| &params[lay.range(q)];
    let nh = ACTIONS + 1;

    // Encoders, query.
    let o = sized(&mut ws.o, b * e);
    gemm(o, m(&mb.own, b, FEATURES), mt(p(OwnEncWeight), e, FEATURES));
    bias_relu(o, p(OwnEncBias));
    let ix = sized(&mut ws.ix, rows * e);
    gemm(
        ix,
        m(&mb.intr, rows, FEATURES),
        mt(p(IntrEncWeight), e, FEATURES),
    );
    bias_relu(ix, p(IntrEncBias));
    let q = sized(&mut ws.q, b * e);
    gemm(q, m(o, b, e), mt(p(Attention), e, e));
    // Attention: per-sample softmax over its intruder rows; the context goes beside the
    // ownship embedding in x = [o, ctx].
    let w = sized(&mut ws.w, rows);
    let x = sized(&mut ws.x, b * 2 * e);
    for i in 0..b {
        let (lo, hi) = (mb.starts[i], mb.starts[i + 1]);
        let xi = &mut x[i * 2 * e..(i + 1) * 2 * e];
        xi[..e].copy_from_slice(&o[i * e..(i + 1) * e]);
        let ctx = &mut xi[e..];
        ctx.fill(0.0);
        if lo == hi {
            continue;
        }
        let qi = &q[i * e..(i + 1) * e];
        let (wi, ixi) = (&mut w[lo..hi], &ix[lo * e..hi * e]);
        let mut max = f32::NEG_INFINITY;
        for (wr, ixr) in wi.iter_mut().zip(ixi.chunks_exact(e)) {
            *wr = dot(ixr, qi);
            max = max.max(*wr);
        }
        let mut sum = 0.0;
        for wr in wi.iter_mut() {
            *wr = (*wr - max).exp();
            sum += *wr;
        }
        for (wr, ixr) in wi.iter_mut().zip(ixi.chunks_exact(e)) {
            *wr /= sum;
            for (c, v) in ctx.iter_mut().zip(ixr) {
                *c += *wr * v;
            }
        }
    }
    let h1 = sized(&mut ws.h1, b * h);
    gemm(h1, m(x, b, 2 * e), mt(p(Fc1Weight), h, 2 * e));
    bias_relu(h1, p(Fc1Bias));
    let h2 = sized(&mut ws.h2, b * h);
    gemm(h2, m(h1, b, h), mt(p(Fc2Weight), h, h));
    bias_relu(h2, p(Fc2Bias));
    // Heads as one [4, h] matrix: three logits, then the value.
    let wh = sized(&mut ws.wh, nh * h);
    wh[..ACTIONS * h].copy_from_slice(p(ActorWeight));
    wh[ACTIONS * h..].copy_from_slice(p(CriticWeight));
    let bh: Vec<f32> = p(ActorBias).iter().chain(p(CriticBias)).copied().collect();
    let head = sized(&mut ws.head, b * nh);
    gemm(head, m(h2, b, h), mt(wh, nh, h));
    for row in head.chunks_exact_mut(nh) {
        for (v, bb) in row.iter_mut().zip(&bh) {
            *v += bb;
        }
    }
    &ws.head[..b * nh]
}

/// Loss of `mb` under `params` and its gradient into `grad` (overwritten), with the
/// minibatch's statistics.
pub fn loss_and_grad(
    params: &[f32],
    lay: &FlatLayout,
    mb: &Minibatch,
    cfg: &LossConfig,
    ws: &mut Workspace,
    grad: &mut [f32],
) -> LossStats {
    let (e, h, b) = (lay.e, lay.h, mb.b);
    let rows = mb.starts[b];
    let p = |q: Param| &params[lay.range(q)];
    let nh = ACTIONS + 1;
    debug_assert_eq!(grad.len(), lay.len);
    debug_assert!(mb.weight.is_empty() || mb.weight.len() == b);
    forward(params, lay, mb, ws);
    let Workspace {
        o,
        ix,
        q,
        w,
        x,
        h1,
        h2,
        wh,
        head,
        dhead,
        dwh,
        dh2,
        dh1,
        dx,
        do_,
        dq,
        dix,
        tmp,
    } = ws;
    let (o, ix, q, w, x) = (
        &o[..b * e],
        &ix[..rows * e],
        &q[..b * e],
        &w[..rows],
        &x[..b * 2 * e],
    );
    let (h1, h2, wh, head) = (&h1[..b * h], &h2[..b * h], &wh[..nh * h], &head[..b * nh]);

    // Loss and its gradient with respect to the heads.
    let (mean, std) = if cfg.normalize_advantages && b > 1 {
        let mean = mb.adv.iter().map(|&a| a as f64).sum::<f64>() / b as f64;
        let var = mb
            .adv
            .iter()
            .map(|&a| (a as f64 - mean).powi(2))
            .sum::<f64>()
            / (b - 1) as f64;
        (mean as f32, var.sqrt() as f32 + 1e-8)
    } else {
        (0.0, 1.0)
    };
    let inv_b = 1.0 / b as f32;
    let dhead = sized(dhead, b * nh);
    let mut st = [0.0f64; 5];
    for i in 0..b {
        let z = &head[i * nh..i * nh + ACTIONS];
        let value = head[i * nh + ACTIONS];
        let zmax = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let lse = zmax + z.iter().map(|v| (v - zmax).exp()).sum::<f32>().ln();
        let mut logp_all = [0.0f32; ACTIONS];
        let mut prob = [0.0f32; ACTIONS];
        let mut ent = 0.0f32;
        for ((l, pr), zj) in logp_all.iter_mut().zip(prob.iter_mut()).zip(z) {
            *l = zj - lse;
            *pr = l.exp();
            ent -= *pr * *l;
        }
        let act = mb.actions[i] as usize;
        let logp = logp_all[act];
        let a = (mb.adv[i] - mean) / std * mb.weight.get(i).copied().unwrap_or(1.0);
        let ratio = (logp - mb.old_logp[i]).exp();
        let clipped = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
        let (u, c) = (ratio * a, clipped * a);
        // min(u, c): the gradient flows through u when it is the smaller (on a tie inside
        // the clip range both terms carry it, and their halves add up to the same).
        let g = if u <= c { a } else { 0.0 };
        let dlogp = -g * ratio * inv_b;
        let dz = &mut dhead[i * nh..(i + 1) * nh];
        for (j, d) in dz[..ACTIONS].iter_mut().enumerate() {
            let onehot = if j == act { 1.0 } else { 0.0 };
            *d = dlogp * (onehot - prob[j]) + cfg.entropy * inv_b * prob[j] * (logp_all[j] + ent);
        }
        let dv = value - mb.ret[i];
        dz[ACTIONS] = cfg.value_coef * 2.0 * inv_b * dv;
        st[0] -= u.min(c) as f64;
        st[1] += (dv * dv) as f64;
        st[2] += ent as f64;
        st[3] += (mb.old_logp[i] - logp) as f64;
        st[4] += f64::from(u8::from((ratio - 1.0).abs() > cfg.clip));
    }
    for s in &mut st {
        *s /= b as f64;
    }

    // Backward. Heads.
    let dwh = sized(dwh, nh * h);
    gemm(dwh, mt(dhead, b, nh), m(h2, b, h));
    grad[lay.range(ActorWeight)].copy_from_slice(&dwh[..ACTIONS * h]);
    grad[lay.range(CriticWeight)].copy_from_slice(&dwh[ACTIONS * h..]);
    let mut dbh = [0.0f32; ACTIONS + 1];
    col_sums(&mut dbh, dhead);
    grad[lay.range(ActorBias)].copy_from_slice(&dbh[..ACTIONS]);
    grad[lay.range(CriticBias)].copy_from_slice(&dbh[ACTIONS..]);
    // fc2, fc1.
    let dh2 = sized(dh2, b * h);
    gemm(dh2, m(dhead, b, nh), m(wh, nh, h));
    relu_back(dh2, h2);
    gemm(&mut grad[lay.range(Fc2Weight)], mt(dh2, b, h), m(h1, b, h));
    col_sums(&mut grad[lay.range(Fc2Bias)], dh2);
    let dh1 = sized(dh1, b * h);
    gemm(dh1, m(dh2, b, h), m(p(Fc2Weight), h, h));
    relu_back(dh1, h1);
    gemm(
        &mut grad[lay.range(Fc1Weight)],
        mt(dh1, b, h),
        m(x, b, 2 * e),
    );
    col_sums(&mut grad[lay.range(Fc1Bias)], dh1);
    let dx = sized(dx, b * 2 * e);
    gemm(dx, m(dh1, b, h), m(p(Fc1Weight), h, 2 * e));
    // Attention: ctx = Σ w_r ix_r, w = softmax(s), s_r = ix_r · q.
    let do_ = sized(do_, b * e);
    let dq = sized(dq, b * e);
    let dix = sized(dix, rows * e);
    dq.fill(0.0);
    for i in 0..b {
        let dxi = &dx[i * 2 * e..(i + 1) * 2 * e];
        do_[i * e..(i + 1) * e].copy_from_slice(&dxi[..e]);
        let dctx = &dxi[e..];
        let (lo, hi) = (mb.starts[i], mb.starts[i + 1]);
        let (wi, ixi, dixi) = (&w[lo..hi], &ix[lo * e..hi * e], &mut dix[lo * e..hi * e]);
        let mut wdw = 0.0;
        for ((wr, ixr), dixr) in wi
            .iter()
            .zip(ixi.chunks_exact(e))
            .zip(dixi.chunks_exact_mut(e))
        {
            let dw = dot(dctx, ixr);
            // Keep dw in dix's first slot until the softmax sum is known.
            wdw += wr * dw;
            dixr[0] = dw;
        }
        let qi = &q[i * e..(i + 1) * e];
        let dqi = &mut dq[i * e..(i + 1) * e];
        for ((wr, ixr), dixr) in wi
            .iter()
            .zip(ixi.chunks_exact(e))
            .zip(dixi.chunks_exact_mut(e))
        {
            let ds = wr * (dixr[0] - wdw);
            let terms = dixr.iter_mut().zip(dctx).zip(qi);
            for (((d, dc), qk), (dqk, xk)) in terms.zip(dqi.iter_mut().zip(ixr)) {
                *d = wr * dc + ds * qk;
                *dqk += ds * xk;
            }
        }
    }
    gemm(&mut grad[lay.range(Attention)], mt(dq, b, e), m(o, b, e));
    let tmp = sized(tmp, b * e);
    gemm(tmp, m(dq, b, e), m(p(Attention), e, e));
    for (d, t) in do_.iter_mut().zip(tmp.iter()) {
        *d += t;
    }
    // Encoders.
    relu_back(do_, o);
    gemm(
        &mut grad[lay.range(OwnEncWeight)],
        mt(do_, b, e),
        m(&mb.own, b, FEATURES),
    );
    col_sums(&mut grad[lay.range(OwnEncBias)], do_);
    relu_back(dix, ix);
    gemm(
        &mut grad[lay.range(IntrEncWeight)],
        mt(dix, rows, e),
        m(&mb.intr, rows, FEATURES),
    );
    col_sums(&mut grad[lay.range(IntrEncBias)], dix);
    st
}

/// Scales `g` to global L2 norm at most `max_norm` (as `g · min(1, max / (‖g‖ + 1e-6))`).
pub fn clip_grad_norm(g: &mut [f32], max_norm: f64) {
    // Eight partial sums: one running f64 sum is a serial chain of ~40k dependent adds.
    let mut acc = [0.0f64; 8];
    let chunks = g.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|&v| (v as f64).powi(2)).sum();
    for c in chunks {
        for (s, &v) in acc.iter_mut().zip(c) {
            *s += (v as f64) * (v as f64);
        }
    }
    let norm = (acc.iter().sum::<f64>() + tail).sqrt();
    let f = (max_norm / (norm + 1e-6)).min(1.0) as f32;
    if f < 1.0 {
        for v in g {
            *v *= f;
        }
    }
}

/// Adam moments over plain buffers, stepped by the same rule as [`crate::adam::Adam::step`].
#[derive(Debug)]
pub struct AdamBuffers<'a> {
    /// First moments.
    pub m: &'a mut [f32],
    /// Second moments.
    pub v: &'a mut [f32],
}

impl AdamBuffers<'_> {
    /// One step with the hyperparameters and step count of `hp` (already incremented).
    pub fn step(&mut self, p: &mut [f32], g: &[f32], hp: &crate::adam::Adam) {
        let (b1, b2) = (hp.beta1, hp.beta2);
        let bc1 = 1.0 - b1.powi(hp.t as i32);
        let bc2 = 1.0 - b2.powi(hp.t as i32);
        let (b1f, b2f, c1, c2) = (b1 as f32, b2 as f32, (1.0 - b1) as f32, (1.0 - b2) as f32);
        let (inv_bc2, step, eps) = ((1.0 / bc2) as f32, (hp.lr / bc1) as f32, hp.eps as f32);
        let moments = self.m.iter_mut().zip(self.v.iter_mut());
        for ((p, &g), (m, v)) in p.iter_mut().zip(g).zip(moments) {
            *m = *m * b1f + g * c1;
            *v = *v * b2f + g * g * c2;
            *p -= *m / ((*v * inv_bc2).sqrt() + eps) * step;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn relu_back_keeps_gradient_only_where_the_output_was_positive() {
        let y = [1.0, 0.0, -2.0, 0.5, 0.0, 3.0, -0.1, 2.0, 1e-30];
        let mut dy = [9.0, 8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0];
        relu_back(&mut dy, &y);
        assert_eq!(dy, [9.0, 0.0, 0.0, 6.0, 0.0, 4.0, 0.0, 2.0, 1.0]);
    }

    #[test]
    fn clip_grad_norm_scales_to_the_bound_and_leaves_small_gradients() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let g0: Vec<f32> = random(&mut rng, 1001);
        let norm = |g: &[f32]| g.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        let n0 = norm(&g0);
        let mut g = g0.clone();
        clip_grad_norm(&mut g, n0 / 4.0);
        assert!((norm(&g) - n0 / 4.0).abs() < 1e-4 * n0);
        let mut g = g0.clone();
        clip_grad_norm(&mut g, n0 * 2.0);
        assert_eq!(g, g0);
    }
}
