//! Exact confidence intervals for the counts a safety campaign reports
//! (docs/safety.md#how-to-read-the-numbers).
//!
//! - **Poisson counts** (NMAC events over an exposure: flight-hours or episodes): Garwood's
//!   exact interval. For `k` events the two-sided `1 − α` interval of the mean count is
//!   `[G⁻¹(α/2; k), G⁻¹(1 − α/2; k + 1)]`, where `G⁻¹(p; a)` is the `p` quantile of the
//!   Gamma(a, 1) distribution (equivalently `χ²(2k)/2` and `χ²(2k + 2)/2`), and the lower
//!   end is 0 for `k = 0`. Divided by the exposure it bounds the rate.
//! - **Binomial proportions** (episodes with at least one NMAC among `n`): Clopper–Pearson,
//!   `[B⁻¹(α/2; x, n − x + 1), B⁻¹(1 − α/2; x + 1, n − x)]`, with the ends 0 and 1 at
//!   `x = 0` and `x = n`. Episodes are independent draws, so this one does not assume that
//!   the NMACs within an episode are.
//!
//! Both are "exact" in the sense that they never cover less than their level. The special
//! functions (regularised incomplete gamma and beta) come from `statrs`; the quantiles are
//! found by bisection on them, which is monotone and converges to the last bits.

use statrs::function::beta::beta_reg;
use statrs::function::gamma::gamma_lr;

/// A two-sided interval `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Interval {
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Interval {
    /// Both ends divided by `exposure` (a count's interval as a rate's).
    pub fn per(self, exposure: f64) -> Self {
        Self {
            lo: self.lo / exposure,
            hi: self.hi / exposure,
        }
    }
}

/// Why an interval cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntervalError {
    /// The confidence level is not strictly between 0 and 1.
    #[error("confidence: must be strictly between 0 and 1, got {0}")]
    Confidence(f64),
    /// More successes than trials.
    #[error("{x} events in {n} trials")]
    Proportion {
        /// Events.
        x: u64,
        /// Trials.
        n: u64,
    },
}

fn alpha(confidence: f64) -> Result<f64, IntervalError> {
    if confidence.is_finite() && confidence > 0.0 && confidence < 1.0 {
        Ok(1.0 - confidence)
    } else {
        Err(IntervalError::Confidence(confidence))
    }
}

/// Garwood's exact interval of the mean of a Poisson count observed as `k`.
pub fn poisson(k: u64, confidence: f64) -> Result<Interval, IntervalError> {
    let a = alpha(confidence)?;
    let lo = if k == 0 {
        0.0
    } else {
        gamma_quantile(k as f64, a / 2.0)
    };
    Ok(Interval {
        lo,
        hi: gamma_quantile(k as f64 + 1.0, 1.0 - a / 2.0),
    })
}

/// The Clopper–Pearson interval of a proportion observed as `x` of `n`.
pub fn clopper_pearson(x: u64, n: u64, confidence: f64) -> Result<Interval, IntervalError> {
    let a = alpha(confidence)?;
    if x > n || n == 0 {
        return Err(IntervalError::Proportion { x, n });
    }
    let (xf, nf) = (x as f64, n as f64);
    let lo = if x == 0 {
        0.0
    } else {
        beta_quantile(xf, nf - xf + 1.0, a / 2.0)
    };
    let hi = if x == n {
        1.0
    } else {
        beta_quantile(xf + 1.0, nf - xf, 1.0 - a / 2.0)
    };
    Ok(Interval { lo, hi })
}

/// A rate or probability in three significant digits, `0` for none: `2.57e-2`.
pub fn sci(x: f64) -> String {
    if x == 0.0 {
        "0".into()
    } else {
        format!("{x:.2e}")
    }
}

/// An interval as the tables print it: `[lo, hi]`.
pub fn interval_cell(i: &Interval) -> String {
    format!("[{}, {}]", sci(i.lo), sci(i.hi))
}

/// The `p` quantile of Gamma(shape, 1): the `x` with `P(shape, x) = p`.
fn gamma_quantile(shape: f64, p: f64) -> f64 {
    // An upper bracket: the mean plus many standard deviations, doubled until it holds.
    let mut hi = shape + 10.0 * shape.sqrt() + 10.0;
    while gamma_lr(shape, hi) < p {
        hi *= 2.0;
    }
    bisect(0.0, hi, |x| gamma_lr(shape, x) < p)
}

/// The `p` quantile of Beta(a, b).
fn beta_quantile(a: f64, b: f64, p: f64) -> f64 {
    bisect(0.0, 1.0, |x| beta_reg(a, b, x) < p)
}

/// The boundary in `[lo, hi]` where `below` turns from true to false, to the last bits.
fn bisect(mut lo: f64, mut hi: f64, below: impl Fn(f64) -> bool) -> f64 {
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if below(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(got: f64, want: f64) -> bool {
        (got - want).abs() <= 1e-9 * want.abs().max(1e-300)
    }

    #[test]
    fn zero_events_bound_the_mean_below_minus_log_of_half_alpha() {
        // P(0 events | μ) = e^(−μ) = α/2 at the upper end: the "rule of three" at 95 %
        // for the one-sided form is −ln(0.05) ≈ 3.0; the two-sided end is −ln(0.025).
        let i = poisson(0, 0.95).unwrap();
        assert_eq!(i.lo, 0.0);
        assert!(close(i.hi, -(0.025f64).ln()), "{i:?}");
    }

    #[test]
    fn one_event_ends_solve_the_poisson_tails_exactly() {
        // k = 1: the lower end μ has P(X ≥ 1) = 1 − e^(−μ) = α/2; the upper end has
        // P(X ≤ 1) = e^(−μ)(1 + μ) = α/2.
        let i = poisson(1, 0.95).unwrap();
        assert!(close(1.0 - (-i.lo).exp(), 0.025), "{i:?}");
        assert!(close((-i.hi).exp() * (1.0 + i.hi), 0.025), "{i:?}");
    }

    #[test]
    fn intervals_cover_the_count_and_narrow_relative_to_it_as_it_grows() {
        let mut last = f64::INFINITY;
        for k in [1u64, 10, 100, 1000, 100_000] {
            let i = poisson(k, 0.95).unwrap();
            assert!(i.lo < k as f64 && (k as f64) < i.hi, "{k}: {i:?}");
            let rel = (i.hi - i.lo) / k as f64;
            assert!(rel < last, "{k}: {rel}");
            last = rel;
        }
        // Large k: close to the normal approximation k ± 1.96 √k.
        let i = poisson(100_000, 0.95).unwrap();
        assert!((i.lo - (100_000.0 - 1.96 * 316.23)).abs() < 2.0, "{i:?}");
    }

    #[test]
    fn clopper_pearson_has_closed_forms_at_the_edges() {
        // x = 0: hi = 1 − (α/2)^(1/n); x = n: lo = (α/2)^(1/n).
        let n = 300;
        let i = clopper_pearson(0, n, 0.95).unwrap();
        assert_eq!(i.lo, 0.0);
        assert!(close(i.hi, 1.0 - 0.025f64.powf(1.0 / n as f64)), "{i:?}");
        let i = clopper_pearson(n, n, 0.95).unwrap();
        assert_eq!(i.hi, 1.0);
        assert!(close(i.lo, 0.025f64.powf(1.0 / n as f64)), "{i:?}");
    }

    #[test]
    fn bad_levels_and_proportions_are_refused() {
        assert_eq!(poisson(3, 1.0), Err(IntervalError::Confidence(1.0)));
        assert!(poisson(3, f64::NAN).is_err());
        assert_eq!(
            clopper_pearson(4, 3, 0.95),
            Err(IntervalError::Proportion { x: 4, n: 3 })
        );
        assert!(clopper_pearson(0, 0, 0.95).is_err());
    }
}
