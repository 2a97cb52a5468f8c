//! Exact along-route kinematics over one decision step.
//!
//! Within a step the commanded acceleration is held; speed is linear in time until it saturates
//! at the configuration's bound, then constant. Position along the route is therefore piecewise
//! quadratic in time, and the motion of one aircraft over a step is a short list of
//! [`Segment`]s, each with constant acceleration on one straight leg, so that separation can be
//! checked exactly between any two aircraft.

use crate::geometry::{RouteGeom, Vec2};

/// Most segments one step can have: saturation splits it once, and each waypoint passed once
/// more; 8 covers legs far shorter than a step's travel.
pub const MAX_SEGMENTS: usize = 8;

/// A piece of motion with constant acceleration on one leg, over step-relative times `[t0, t1]`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Segment {
    /// Start time within the step, seconds.
    pub t0: f64,
    /// End time within the step, seconds.
    pub t1: f64,
    /// Position as a polynomial in step-relative time: `c0 + c1 t + c2 t²`.
    pub c0: Vec2,
    /// Linear coefficient.
    pub c1: Vec2,
    /// Quadratic coefficient.
    pub c2: Vec2,
}

impl Segment {
    /// Position at step-relative time `t`.
    pub fn at(&self, t: f64) -> Vec2 {
        self.c0 + self.c1 * t + self.c2 * (t * t)
    }
}

/// The motion of one aircraft over one step.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepMotion {
    /// Pieces of motion in time order, covering `[segments[0].t0, t_off]`.
    pub segments: [Segment; MAX_SEGMENTS],
    /// How many of `segments` are used.
    pub len: usize,
    /// Along-route distance at the end of the motion.
    pub s_end: f64,
    /// Speed at the end of the motion.
    pub v_end: f64,
    /// Time the motion ends (the step's end, or the arrival moment).
    pub t_off: f64,
    /// Whether the aircraft reached its arrival distance during the step.
    pub arrived: bool,
}

impl StepMotion {
    /// The used segments.
    pub fn segments(&self) -> &[Segment] {
        &self.segments[..self.len]
    }

    /// Path length flown during the step: bounds how far the aircraft can have moved.
    pub fn travel(&self, s_start: f64) -> f64 {
        self.s_end - s_start
    }
}

/// Earliest τ ≥ 0 with `v τ + a τ²/2 = ds` (ds ≥ 0), if the motion gets there.
pub fn time_to_cover(v: f64, a: f64, ds: f64) -> Option<f64> {
    if ds <= 0.0 {
        return Some(0.0);
    }
    let disc = v * v + 2.0 * a * ds;
    if disc < 0.0 {
        return None;
    }
    // 2ds / (v + √disc) is the stable form of (−v + √disc)/a, valid for a of either sign.
    let den = v + disc.sqrt();
    if den <= 0.0 {
        None
    } else {
        Some(2.0 * ds / den)
    }
}

/// Speed after holding acceleration `a` for `tau` from `v`, clipped to `[vmin, vmax]`.
pub fn speed_after(v: f64, a: f64, tau: f64, vmin: f64, vmax: f64) -> f64 {
    (v + a * tau).clamp(vmin, vmax)
}

/// Inputs of one aircraft's step.
#[derive(Debug, Clone, Copy)]
pub struct MotionInput {
    /// Along-route distance at `t_on`.
    pub s: f64,
    /// Speed at `t_on`.
    pub v: f64,
    /// Commanded acceleration, m/s².
    pub a: f64,
    /// Speed bounds.
    pub vmin: f64,
    /// Speed bounds.
    pub vmax: f64,
    /// Step-relative time the aircraft is present from (0, or its spawn moment).
    pub t_on: f64,
    /// Step length.
    pub dt: f64,
    /// Along-route distance at which it has arrived (route length − η_m).
    pub s_arrive: f64,
}

/// Integrates one aircraft over one step exactly.
pub fn integrate(route: &RouteGeom, m: MotionInput) -> StepMotion {
    let mut out = StepMotion::default();
    let v0 = m.v.clamp(m.vmin, m.vmax);
    // Phase 1 runs at the commanded acceleration until the speed saturates; phase 2 at zero.
    let (a1, t_sat) = if m.a > 0.0 && v0 < m.vmax {
        (m.a, m.t_on + (m.vmax - v0) / m.a)
    } else if m.a < 0.0 && v0 > m.vmin {
        (m.a, m.t_on + (v0 - m.vmin) / -m.a)
    } else {
        (0.0, m.dt)
    };
    let phases = [(m.t_on, t_sat.min(m.dt), a1), (t_sat.min(m.dt), m.dt, 0.0)];

    let mut s = m.s;
    let mut v = v0;
    let mut leg = route.leg_at(s);
    let last_leg = route.dir.len() - 1;
    if s >= m.s_arrive {
        // Already there (cannot normally happen: arrival removes the aircraft).
        out.s_end = s;
        out.v_end = v;
        out.t_off = m.t_on;
        out.arrived = true;
        return out;
    }
    for (p0, p1, a) in phases {
        let mut t = p0;
        while t < p1 && out.len < MAX_SEGMENTS {
            // Next event: end of phase, end of leg, or arrival.
            let leg_end = if leg < last_leg {
                route.cum[leg + 1]
            } else {
                f64::INFINITY
            };
            let target = leg_end.min(m.s_arrive);
            let reach = time_to_cover(v, a, target - s).map(|tau| t + tau);
            let (t_end, event) = match reach {
                Some(te) if te < p1 => (te, true),
                _ => (p1, false),
            };
            let tau = t_end - t;
            // s(t') = s + v (t'−t) + a/2 (t'−t)², expanded in absolute step time t'.
            let k0 = s - v * t + 0.5 * a * t * t;
            let k1 = v - a * t;
            let k2 = 0.5 * a;
            let (p, d) = (route.points[leg], route.dir[leg]);
            out.segments[out.len] = Segment {
                t0: t,
                t1: t_end,
                c0: p + d * (k0 - route.cum[leg]),
                c1: d * k1,
                c2: d * k2,
            };
            out.len += 1;
            s = if event {
                target
            } else {
                s + v * tau + 0.5 * a * tau * tau
            };
            v = speed_after(v, a, tau, m.vmin, m.vmax);
            t = t_end;
            if event {
                if target >= m.s_arrive {
                    out.s_end = m.s_arrive;
                    out.v_end = v;
                    out.t_off = t;
                    out.arrived = true;
                    return out;
                }
                leg += 1;
            }
        }
    }
    out.s_end = s;
    out.v_end = v;
    out.t_off = m.dt;
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(len: f64) -> RouteGeom {
        RouteGeom::new(
            vec![0, 1],
            vec![Vec2::new(0.0, 0.0), Vec2::new(len, 0.0)],
            vec![0],
        )
    }

    fn input(s: f64, v: f64, a: f64) -> MotionInput {
        MotionInput {
            s,
            v,
            a,
            vmin: 0.0,
            vmax: 30.0,
            t_on: 0.0,
            dt: 3.0,
            s_arrive: 1e6,
        }
    }

    #[test]
    fn constant_acceleration_is_exact() {
        let r = straight(1e7);
        let m = integrate(&r, input(100.0, 10.0, 1.0));
        assert!((m.s_end - (100.0 + 30.0 + 4.5)).abs() < 1e-9);
        assert!((m.v_end - 13.0).abs() < 1e-12);
        assert_eq!(m.len, 1);
        assert!((m.segments[0].at(3.0).x - m.s_end).abs() < 1e-9);
    }

    #[test]
    fn saturation_splits_the_step() {
        let r = straight(1e7);
        // 29 → 30 m/s after 1 s, then constant.
        let m = integrate(&r, input(0.0, 29.0, 1.0));
        assert_eq!(m.len, 2);
        assert!((m.v_end - 30.0).abs() < 1e-12);
        assert!((m.s_end - (29.0 + 0.5 + 60.0)).abs() < 1e-9);
        // Braking to a stop: 1 m/s at −1 m/s² stops after 1 s, 0.5 m.
        let m = integrate(&r, input(0.0, 1.0, -1.0));
        assert!((m.s_end - 0.5).abs() < 1e-12 && m.v_end == 0.0);
    }

    #[test]
    fn arrival_ends_motion_at_the_threshold() {
        let r = straight(1000.0);
        let mut i = input(900.0, 30.0, 0.0);
        i.s_arrive = 950.0;
        let m = integrate(&r, i);
        assert!(m.arrived);
        assert_eq!(m.s_end, 950.0);
        assert!((m.t_off - 50.0 / 30.0).abs() < 1e-12);
    }

    #[test]
    fn leg_change_keeps_position_continuous() {
        let r = RouteGeom::new(
            vec![0, 1, 2],
            vec![
                Vec2::new(0.0, 0.0),
                Vec2::new(50.0, 0.0),
                Vec2::new(50.0, 500.0),
            ],
            vec![0, 1],
        );
        let m = integrate(&r, input(20.0, 20.0, 1.0));
        assert_eq!(m.len, 2);
        let (a, b) = (m.segments[0], m.segments[1]);
        assert!((a.at(a.t1) - b.at(b.t0)).norm() < 1e-9);
        assert!((a.at(a.t1) - Vec2::new(50.0, 0.0)).norm() < 1e-9);
        assert!((b.at(3.0) - r.pos(m.s_end)).norm() < 1e-9);
    }

    #[test]
    fn time_to_cover_cases() {
        assert_eq!(time_to_cover(10.0, 0.0, 30.0), Some(3.0));
        assert_eq!(time_to_cover(0.0, 2.0, 1.0), Some(1.0));
        assert_eq!(time_to_cover(1.0, -1.0, 1.0), None);
        assert_eq!(time_to_cover(0.0, 0.0, 1.0), None);
    }
}
