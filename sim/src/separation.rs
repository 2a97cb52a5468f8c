//! Continuous separation checking: the true closest approach of two aircraft within a step.
//!
//! Both motions are piecewise quadratic in time (see [`crate::dynamics`]), so on each
//! common piece the squared distance is a quartic. Its critical points are the roots of a
//! cubic, found by splitting the piece at the roots of the cubic's derivative (a quadratic)
//! and bisecting each monotone part; the minimum over those points and the piece's ends is
//! exact to floating-point precision. No sampling, so a crossing between two 3 s samples
//! is never missed.

use crate::dynamics::Segment;
use crate::geometry::Vec2;

/// Floating-point slack on "strictly below": positions are differences of ~10 km
/// coordinates, so two aircraft spawned exactly d_NMAC apart may compute as 1e-12 m closer.
pub const NMAC_TOLERANCE_M: f64 = 1e-6;

/// A pair's breach of a distance threshold within a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Breach {
    /// Step-relative time the distance first falls below the threshold.
    pub t_entry: f64,
    /// Step-relative time of the closest approach.
    pub t_min: f64,
    /// The closest approach distance.
    pub d_min: f64,
    /// Midpoint of the pair at the closest approach.
    pub midpoint: Vec2,
}

/// Relative motion of two segments on their common interval.
#[derive(Clone, Copy)]
struct Rel {
    r0: Vec2,
    r1: Vec2,
    r2: Vec2,
}

impl Rel {
    fn r(&self, t: f64) -> Vec2 {
        self.r0 + self.r1 * t + self.r2 * (t * t)
    }
    fn dr(&self, t: f64) -> Vec2 {
        self.r1 + self.r2 * (2.0 * t)
    }
    /// Squared distance.
    fn f(&self, t: f64) -> f64 {
        self.r(t).norm2()
    }
    /// Half the derivative of the squared distance: r·r' (a cubic in t).
    fn g(&self, t: f64) -> f64 {
        self.r(t).dot(self.dr(t))
    }
}

const BISECT_ITERS: usize = 60;

/// Root of a function known to change sign on `[lo, hi]`.
fn bisect(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    let f_lo = f(lo);
    for _ in 0..BISECT_ITERS {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if (f(mid) > 0.0) == (f_lo > 0.0) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Candidate times on `[lo, hi]` between which the squared distance is monotone, in order.
fn monotone_breaks(rel: &Rel, lo: f64, hi: f64, out: &mut [f64; 8]) -> usize {
    // g'(t) = r'·r' + r·r'' = 3k3 t² + 2k2 t + k1 (up to expansion); find its roots.
    // With r = r0 + r1 t + r2 t²: g(t) = (r2·r2)2t³ + 3(r1·r2)t² + (r1·r1 + 2 r0·r2)t + r0·r1.
    let a = 6.0 * rel.r2.norm2();
    let b = 6.0 * rel.r1.dot(rel.r2);
    let c = rel.r1.norm2() + 2.0 * rel.r0.dot(rel.r2);
    // g'(t) = a t² + b t + c
    let mut pts = [lo, hi, hi, hi];
    let mut n = 1;
    let scale = a.abs().max(b.abs()).max(c.abs());
    if a.abs() > 1e-14 * scale.max(1e-300) {
        let disc = b * b - 4.0 * a * c;
        if disc > 0.0 {
            let sq = disc.sqrt();
            let q = -0.5 * (b + b.signum() * sq);
            let mut roots = [q / a, if q != 0.0 { c / q } else { -b / a }];
            if roots[0] > roots[1] {
                roots.swap(0, 1);
            }
            for r in roots {
                if r > lo && r < hi {
                    pts[n] = r;
                    n += 1;
                }
            }
        }
    } else if b.abs() > 0.0 {
        let r = -c / b;
        if r > lo && r < hi {
            pts[n] = r;
            n += 1;
        }
    }
    pts[n] = hi;
    n += 1;
    // Between consecutive pts, g is monotone: each sign change holds one critical point.
    let mut m = 0;
    out[m] = lo;
    m += 1;
    for w in pts[..n].windows(2) {
        let (x0, x1) = (w[0], w[1]);
        let (g0, g1) = (rel.g(x0), rel.g(x1));
        if (g0 < 0.0 && g1 > 0.0) || (g0 > 0.0 && g1 < 0.0) {
            out[m] = bisect(x0, x1, |t| rel.g(t));
            m += 1;
        }
    }
    out[m] = hi;
    m + 1
}

/// First time the pair comes strictly closer than `threshold`, and its closest approach,
/// over their common presence in the step; `None` if it never does.
pub fn first_breach(a: &[Segment], b: &[Segment], threshold: f64) -> Option<Breach> {
    let thr2 = (threshold - NMAC_TOLERANCE_M).powi(2);
    let mut entry: Option<f64> = None;
    let mut best = (f64::INFINITY, 0.0, Vec2::default());
    for sa in a {
        for sb in b {
            let lo = sa.t0.max(sb.t0);
            let hi = sa.t1.min(sb.t1);
            if hi < lo {
                continue;
            }
            let rel = Rel {
                r0: sa.c0 - sb.c0,
                r1: sa.c1 - sb.c1,
                r2: sa.c2 - sb.c2,
            };
            let mut pts = [0.0; 8];
            let n = monotone_breaks(&rel, lo, hi, &mut pts);
            for k in 0..n {
                let t = pts[k];
                let f = rel.f(t);
                if f < best.0 {
                    best = (f, t, (sa.at(t) + sb.at(t)) * 0.5);
                }
                if entry.is_none() && f < thr2 {
                    // f is monotone on [pts[k-1], pts[k]]: the crossing is in there.
                    let t_in = if k == 0 || rel.f(pts[k - 1]) < thr2 {
                        t
                    } else {
                        bisect(pts[k - 1], t, |x| rel.f(x) - thr2)
                    };
                    entry = Some(t_in);
                }
            }
        }
    }
    entry.map(|t_entry| Breach {
        t_entry,
        t_min: best.1,
        d_min: best.0.sqrt(),
        midpoint: best.2,
    })
}

/// The sampled counterpart of [`first_breach`]: the pair is checked only at the given
/// step-relative `times` (a simulator that tests sampled positions); the first sample closer
/// than `threshold` is the breach, its distance the closest approach. Between samples nothing
/// is seen.
pub fn sampled_breach(
    a: &[Segment],
    b: &[Segment],
    threshold: f64,
    times: &[f64],
) -> Option<Breach> {
    let covering = |segs: &[Segment], t: f64| {
        segs.iter()
            .find(|s| s.t0 - 1e-9 <= t && t <= s.t1 + 1e-9)
            .map(|s| s.at(t))
    };
    let thr2 = (threshold - NMAC_TOLERANCE_M).powi(2);
    times.iter().find_map(|&t| {
        let (pa, pb) = (covering(a, t)?, covering(b, t)?);
        let d2 = (pa - pb).norm2();
        (d2 < thr2).then(|| Breach {
            t_entry: t,
            t_min: t,
            d_min: d2.sqrt(),
            midpoint: (pa + pb) * 0.5,
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Constant-velocity segment over [0, 3] through `p` at t = 0.
    fn line(p: Vec2, v: Vec2) -> Segment {
        Segment {
            t0: 0.0,
            t1: 3.0,
            c0: p,
            c1: v,
            c2: Vec2::default(),
        }
    }

    #[test]
    fn crossing_missed_by_samples_is_caught() {
        // A flies east through the origin at t = 1, B north through it at t = 2, 44.88 m/s.
        let v = 44.88;
        let a = line(Vec2::new(-v, 0.0), Vec2::new(v, 0.0));
        let b = line(Vec2::new(0.0, -2.0 * v), Vec2::new(0.0, v));
        for t in [0.0, 3.0] {
            assert!((a.at(t) - b.at(t)).norm() > 100.0);
        }
        let br = first_breach(&[a], &[b], 100.0).expect("breach");
        assert!((br.t_min - 1.5).abs() < 1e-9);
        assert!((br.d_min - v * 0.5f64.sqrt()).abs() < 1e-9);
        assert!(br.t_entry < br.t_min && br.t_entry > 0.0);
        let d_in = (a.at(br.t_entry) - b.at(br.t_entry)).norm();
        assert!((d_in - 100.0).abs() < 1e-6);
    }

    #[test]
    fn sampled_detection_misses_the_crossing_between_samples_and_sees_one_at_a_sample() {
        let v = 44.88;
        let a = line(Vec2::new(-v, 0.0), Vec2::new(v, 0.0));
        let b = line(Vec2::new(0.0, -2.0 * v), Vec2::new(0.0, v));
        assert_eq!(sampled_breach(&[a], &[b], 100.0, &[0.0, 3.0]), None);
        // Half a second in they are 71 m apart: a 0.5 s sampler sees it there.
        let times: Vec<f64> = (1..=6).map(|k| k as f64 * 0.5).collect();
        let br = sampled_breach(&[a], &[b], 100.0, &times).expect("seen at a sample");
        assert_eq!(br.t_entry, 0.5);
        assert!((br.d_min - (a.at(0.5) - b.at(0.5)).norm()).abs() < 1e-12);
    }

    #[test]
    fn strictly_below_threshold() {
        // Parallel, 100 m apart: not an NMAC; 99.99 m: NMAC from t = 0.
        let a = line(Vec2::new(0.0, 0.0), Vec2::new(20.0, 0.0));
        let b = line(Vec2::new(100.0, 0.0), Vec2::new(20.0, 0.0));
        assert_eq!(first_breach(&[a], &[b], 100.0), None);
        let c = line(Vec2::new(99.99, 0.0), Vec2::new(20.0, 0.0));
        let br = first_breach(&[a], &[c], 100.0).expect("breach");
        assert_eq!(br.t_entry, 0.0);
    }

    #[test]
    fn accelerating_overtake_minimum_is_exact() {
        // Follower at 0 m, 30 m/s, braking at −2 m/s² behind a leader at 150 m doing 10 m/s.
        // Gap(t) = 150 + 10t − 30t + t² = t² − 20t + 150, minimum at t = 10 (outside [0,3]):
        // on [0,3] the gap shrinks monotonically to 150 − 60 + 9 = 99.
        let a = Segment {
            t0: 0.0,
            t1: 3.0,
            c0: Vec2::default(),
            c1: Vec2::new(30.0, 0.0),
            c2: Vec2::new(-1.0, 0.0),
        };
        let b = line(Vec2::new(150.0, 0.0), Vec2::new(10.0, 0.0));
        let br = first_breach(&[a], &[b], 100.0).expect("breach");
        assert!((br.d_min - 99.0).abs() < 1e-9 && (br.t_min - 3.0).abs() < 1e-12);
        // Gap = 100 at t² − 20t + 50 = 0 → t = 10 − √50.
        assert!((br.t_entry - (10.0 - 50f64.sqrt())).abs() < 1e-6);
    }

    #[test]
    fn disjoint_presence_never_meets() {
        let mut a = line(Vec2::default(), Vec2::default());
        a.t1 = 1.0;
        let mut b = a;
        b.t0 = 2.0;
        b.t1 = 3.0;
        assert_eq!(first_breach(&[a], &[b], 100.0), None);
    }
}
