//! PPOA2C inference in pure Rust: the learner's attention actor–critic network, evaluated
//! from safetensors weights with no libtorch.
//!
//! Network (SPEC §5; tensor names and shapes in docs/learning.md): ownship encoder
//! `own_enc` (4→E, ReLU), intruder encoder `intr_enc` (4→E, ReLU), multiplicative attention
//! `attention` (E×E, no bias) with the ownship embedding as query over the real intruders
//! only (softmax over them; a zero context with none), concat (2E) → `fc1` (H, ReLU) →
//! `fc2` (H, ReLU) → `actor` (3 logits) and `critic` (1). Weights use PyTorch's
//! `nn.Linear` layout `[out, in]`; E = 64 and H = 128 by default, and other sizes load too.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::{Dtype, SafeTensors};

use crate::policy::Policy;
use crate::sim::observation::FEATURES;
use crate::sim::{Action, Env};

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
    /// `(name, [out, in] or [out])` of every tensor, in file order.
    pub fn tensor_shapes(&self) -> Vec<(&'static str, Vec<usize>)> {
        let (e, h) = (self.embed, self.hidden);
        vec![
            ("own_enc.weight", vec![e, FEATURES]),
            ("own_enc.bias", vec![e]),
            ("intr_enc.weight", vec![e, FEATURES]),
            ("intr_enc.bias", vec![e]),
            ("attention.weight", vec![e, e]),
            ("fc1.weight", vec![h, 2 * e]),
            ("fc1.bias", vec![h]),
            ("fc2.weight", vec![h, h]),
            ("fc2.bias", vec![h]),
            ("actor.weight", vec![ACTIONS, h]),
            ("actor.bias", vec![ACTIONS]),
            ("critic.weight", vec![1, h]),
            ("critic.bias", vec![1]),
        ]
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

/// `c[m, n] += a[m, k] (row stride lda) · b[k, n]`, with the widest SIMD the CPU has.
fn gemm(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[allow(unsafe_code)]
            // SAFETY: the CPU supports AVX-512F (checked just above), which is all
            // `gemm_avx512` is compiled for; the kernel itself is safe, bounds-checked code.
            unsafe {
                gemm_avx512(m, k, n, a, lda, b, c)
            };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            #[allow(unsafe_code)]
            // SAFETY: as above, for AVX2 and FMA.
            unsafe {
                gemm_avx2(m, k, n, a, lda, b, c)
            };
            return;
        }
    }
    gemm_kernel::<false>(m, k, n, a, lda, b, c);
}

/// Dot product of equal-length slices with 16 independent partial sums, so it vectorises
/// (one running `f32` sum is a serial chain the compiler may not reorder). The learner's
/// fused update uses it too.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for q in 0..16 {
            acc[q] += x[q] * y[q];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Checks the slice lengths every SIMD kernel relies on (so their unchecked loads stay in
/// bounds); false for shapes they must not touch.
fn gemm_shapes_ok(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &[f32],
) -> bool {
    m == 0
        || k == 0
        || (lda >= k && a.len() >= (m - 1) * lda + k && b.len() >= k * n && c.len() >= m * n)
}

/// The AVX-512 kernel: a 4 × 64 tile of `c` in sixteen zmm accumulators across the `k`
/// loop (four loads of `b` and four broadcasts feed sixteen FMAs), then 4 × 32 and
/// scalar remainders.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(unsafe_code)]
fn gemm_avx512(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
    use std::arch::x86_64::*;
    if !gemm_shapes_ok(m, k, n, a, lda, b, c) {
        return gemm_kernel::<false>(m, k, n, a, lda, b, c);
    }
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let mut i = 0;
    while i + 4 <= m {
        let mut j = 0;
        while j + 64 <= n {
            let mut acc = [_mm512_setzero_ps(); 16];
            for p in 0..k {
                // SAFETY: p < k and j + 64 <= n, so p*n + j + 64 <= k*n <= b.len(); rows
                // i..i+4 < m and p < k <= lda keep a's index below (m-1)*lda + k <= a.len().
                unsafe {
                    let bv = [
                        _mm512_loadu_ps(bp.add(p * n + j)),
                        _mm512_loadu_ps(bp.add(p * n + j + 16)),
                        _mm512_loadu_ps(bp.add(p * n + j + 32)),
                        _mm512_loadu_ps(bp.add(p * n + j + 48)),
                    ];
                    for r in 0..4 {
                        let x = _mm512_set1_ps(*ap.add((i + r) * lda + p));
                        for q in 0..4 {
                            acc[4 * r + q] = _mm512_fmadd_ps(x, bv[q], acc[4 * r + q]);
                        }
                    }
                }
            }
            for r in 0..4 {
                for q in 0..4 {
                    // SAFETY: (i+r)*n + j + 64 <= m*n <= c.len().
                    unsafe {
                        let o = cp.add((i + r) * n + j + 16 * q);
                        _mm512_storeu_ps(o, _mm512_add_ps(_mm512_loadu_ps(o), acc[4 * r + q]));
                    }
                }
            }
            j += 64;
        }
        if j < n {
            columns::<true>(i, 4, j, k, n, a, lda, b, c);
        }
        i += 4;
    }
    for r in i..m {
        columns::<true>(r, 1, 0, k, n, a, lda, b, c);
    }
}

/// The AVX2 kernel: a 4 × 16 tile of `c` in eight ymm accumulators across the `k` loop.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn gemm_avx2(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
    use std::arch::x86_64::*;
    if !gemm_shapes_ok(m, k, n, a, lda, b, c) {
        return gemm_kernel::<false>(m, k, n, a, lda, b, c);
    }
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let mut i = 0;
    while i + 4 <= m {
        let mut j = 0;
        while j + 16 <= n {
            let mut acc = [_mm256_setzero_ps(); 8];
            for p in 0..k {
                // SAFETY: as in gemm_avx512, with a 16-wide tile.
                unsafe {
                    let b0 = _mm256_loadu_ps(bp.add(p * n + j));
                    let b1 = _mm256_loadu_ps(bp.add(p * n + j + 8));
                    for r in 0..4 {
                        let x = _mm256_set1_ps(*ap.add((i + r) * lda + p));
                        acc[2 * r] = _mm256_fmadd_ps(x, b0, acc[2 * r]);
                        acc[2 * r + 1] = _mm256_fmadd_ps(x, b1, acc[2 * r + 1]);
                    }
                }
            }
            for r in 0..4 {
                // SAFETY: (i+r)*n + j + 16 <= m*n <= c.len().
                unsafe {
                    let o = cp.add((i + r) * n + j);
                    _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[2 * r]));
                    _mm256_storeu_ps(
                        o.add(8),
                        _mm256_add_ps(_mm256_loadu_ps(o.add(8)), acc[2 * r + 1]),
                    );
                }
            }
            j += 16;
        }
        if j < n {
            columns::<true>(i, 4, j, k, n, a, lda, b, c);
        }
        i += 4;
    }
    for r in i..m {
        columns::<true>(r, 1, 0, k, n, a, lda, b, c);
    }
}

/// Rows `i..i + rows`, columns `j0..n` of `c`, one output row at a time.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn columns<const FMA: bool>(
    i: usize,
    rows: usize,
    j0: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
) {
    for r in i..i + rows {
        let crow = &mut c[r * n + j0..(r + 1) * n];
        for p in 0..k {
            let ar = a[r * lda + p];
            for (cq, bq) in crow.iter_mut().zip(&b[p * n + j0..(p + 1) * n]) {
                *cq = madd::<FMA>(*cq, ar, *bq);
            }
        }
    }
}

/// Register-blocked kernel: an `MR` × 32 tile of `c` stays in registers over the whole `k`
/// loop (8 zmm or 16 ymm accumulators for MR = 4), so each loaded row of `b` feeds 4 rows
/// of `a`. Inlined into the feature-specific wrappers above, which is what lets LLVM
/// vectorise it for them.
#[inline(always)]
fn gemm_kernel<const FMA: bool>(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
) {
    let mut i = 0;
    while i + 4 <= m {
        tile::<FMA, 4>(i, k, n, a, lda, b, c);
        i += 4;
    }
    while i < m {
        tile::<FMA, 1>(i, k, n, a, lda, b, c);
        i += 1;
    }
}

#[inline(always)]
fn madd<const FMA: bool>(acc: f32, x: f32, y: f32) -> f32 {
    if FMA { x.mul_add(y, acc) } else { acc + x * y }
}

/// Rows `i..i + MR` of `c`; MR is a constant so the accumulators can live in registers.
#[inline(always)]
fn tile<const FMA: bool, const MR: usize>(
    i: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
) {
    const NR: usize = 32;
    let mut j = 0;
    while j + NR <= n {
        let mut acc = [[0f32; NR]; MR];
        for p in 0..k {
            let Some(brow) = b.get(p * n + j..p * n + j + NR) else {
                return;
            };
            let brow: &[f32; NR] = brow.try_into().unwrap_or(&[0.0; NR]);
            for r in 0..MR {
                let ar = a[(i + r) * lda + p];
                for q in 0..NR {
                    acc[r][q] = madd::<FMA>(acc[r][q], ar, brow[q]);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (cq, v) in c[(i + r) * n + j..(i + r) * n + j + NR].iter_mut().zip(row) {
                *cq += v;
            }
        }
        j += NR;
    }
    // Narrow outputs (the heads) and column remainders.
    if j < n {
        for r in 0..MR {
            for p in 0..k {
                let ar = a[(i + r) * lda + p];
                for q in j..n {
                    c[(i + r) * n + q] = madd::<FMA>(c[(i + r) * n + q], ar, b[p * n + q]);
                }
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
        let shape_of = |name: &str| {
            st.tensor(name)
                .map(|t| t.shape().to_vec())
                .map_err(|_| WeightsError::Missing(name.into()))
        };
        let own_shape = shape_of("own_enc.weight")?;
        let fc1_shape = shape_of("fc1.weight")?;
        let spec = NetSpec {
            embed: own_shape.first().copied().unwrap_or(0),
            hidden: fc1_shape.first().copied().unwrap_or(0),
        };
        let mut t: HashMap<&'static str, Vec<f32>> = HashMap::new();
        let shapes = spec.tensor_shapes();
        for (name, want) in &shapes {
            let view = st
                .tensor(name)
                .map_err(|_| WeightsError::Missing((*name).into()))?;
            if view.dtype() != Dtype::F32 {
                return Err(WeightsError::Dtype {
                    name: (*name).into(),
                    dtype: format!("{:?}", view.dtype()),
                });
            }
            if view.shape() != want.as_slice() {
                return Err(WeightsError::Shape {
                    name: (*name).into(),
                    got: view.shape().to_vec(),
                    want: want.clone(),
                });
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if data.iter().any(|x| !x.is_finite()) {
                return Err(WeightsError::NonFinite((*name).into()));
            }
            t.insert(name, data);
        }
        for name in st.names() {
            // A learner checkpoint also carries its optimizer state; that is not weights.
            if !shapes.iter().any(|(n, _)| *n == name) && !name.starts_with("adam.") {
                return Err(WeightsError::Unexpected(name.to_string()));
            }
        }
        let (e, h) = (spec.embed, spec.hidden);
        let g = |n: &str| t.get(n).map(Vec::as_slice).unwrap_or(&[]);
        Ok(Self {
            spec,
            version,
            own: Dense::from(g("own_enc.weight"), Some(g("own_enc.bias")), e, FEATURES),
            intr: Dense::from(g("intr_enc.weight"), Some(g("intr_enc.bias")), e, FEATURES),
            att: Dense::from(g("attention.weight"), None, e, e),
            fc1: Dense::from(g("fc1.weight"), Some(g("fc1.bias")), h, 2 * e),
            fc2: Dense::from(g("fc2.weight"), Some(g("fc2.bias")), h, h),
            actor: Dense::from(g("actor.weight"), Some(g("actor.bias")), ACTIONS, h),
            critic: Dense::from(g("critic.weight"), Some(g("critic.bias")), 1, h),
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
        let intr: Vec<&[[f32; FEATURES]]> = ids
            .iter()
            .map(|&i| &env.intruder_features(i)[..env.intruder_count(i)])
            .collect();
        self.weights.forward(
            &self.own,
            &intr,
            &mut self.ws,
            &mut self.logits,
            &mut self.values,
        );
        self.logp.clear();
        for (k, o) in out.iter_mut().enumerate().take(ids.len()) {
            let l = &self.logits[k * ACTIONS..(k + 1) * ACTIONS];
            let max = l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let z: f32 = l.iter().map(|x| (x - max).exp()).sum();
            let a = match self.mode {
                ActionMode::Greedy => {
                    (0..ACTIONS).fold(0, |best, j| if l[j] > l[best] { j } else { best })
                }
                ActionMode::Sample => {
                    let u: f32 = self.rng.random::<f32>() * z;
                    let mut acc = 0.0;
                    let mut pick = ACTIONS - 1;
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
            self.logp.push(l[a] - max - z.ln());
            *o = Action::ALL[a];
        }
    }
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

    fn weights(seed: u64) -> Ppoa2cWeights {
        let bytes = to_safetensors(&random_weights(NetSpec::default(), seed), 7).unwrap();
        Ppoa2cWeights::from_safetensors(&bytes).unwrap()
    }

    #[test]
    fn dot_matches_a_plain_sum_at_every_length() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Lengths below, at and between the 16-lane chunks, so the tail is exercised.
        for n in 0..70 {
            let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| (x * y) as f64).sum();
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "n={n}: {got} vs {want}"
            );
        }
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
