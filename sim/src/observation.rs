//! What an aircraft observes: the front-intruder rule and the normalised features.
//!
//! An intruder `j` is "in front" of ownship `o` (docs/study.md#4-observation-action-reward; details in docs/scenario.md#observation) when it
//! is within o's sensing range and
//! - **shared leg**: j flies a leg that o's route also flies, and is ahead of o along o's route
//!   (same current leg, or a leg o will fly later); or
//! - **next bottleneck**: j's route contains o's next bottleneck, j has not reached it yet and is
//!   closer to it than o is (it gets there first); or
//! - **clearing**: j's route contains o's next bottleneck, j passed it less than `clearance_m`
//!   ago (a crossing aircraft that has just cleared the intersection is still a threat).

use crate::scenario::{ObservationParams, Scenario};

/// Features per ownship and per intruder.
pub const FEATURES: usize = 4;

/// The part of an aircraft's state that the front-intruder rule needs.
#[derive(Debug, Clone, Copy)]
pub struct Kin {
    /// Aircraft index (breaks exact ties deterministically).
    pub id: usize,
    /// Route index.
    pub route: usize,
    /// Current leg index within its route.
    pub leg: usize,
    /// Along-route distance.
    pub s: f64,
}

/// How an intruder came to be in front.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrontKind {
    /// Ahead on a leg shared with the ownship's route.
    SharedLeg,
    /// Reaches the ownship's next bottleneck first.
    NextBottleneck,
    /// Just passed the ownship's next bottleneck.
    Clearing,
}

/// Why `j` is in front of `o`, with the along-path gap: how much farther o has to fly to the
/// conflict point than j (shared leg: the along-route gap; bottleneck: difference of
/// distances to it; clearing: o's distance to it plus j's distance past it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Front {
    /// Which rule selected it.
    pub kind: FrontKind,
    /// The gap, metres (≥ 0).
    pub gap: f64,
}

/// The next bottleneck of an aircraft and its along-route position, if any remain.
pub fn next_bottleneck(sc: &Scenario, k: &Kin) -> Option<(usize, f64)> {
    // The first strictly ahead; among bottlenecks at one distance, the lowest index.
    let along = &sc.routes[k.route].bottlenecks_along;
    let i = along.partition_point(|&(s, _)| s <= k.s);
    along.get(i).map(|&(s, b)| (b, s))
}

/// Whether `j` is in front of `o`, regardless of range (the caller checks sensing).
pub fn front_of(sc: &Scenario, o: &Kin, j: &Kin, clearance_m: f64) -> Option<Front> {
    front_given(sc, o, next_bottleneck(sc, o), j, clearance_m)
}

/// [`front_of`] with o's next bottleneck already found (`o_next`, as [`next_bottleneck`]
/// gives it): an observation asks it of every aircraft in range, so it finds it once.
pub fn front_given(
    sc: &Scenario,
    o: &Kin,
    o_next: Option<(usize, f64)>,
    j: &Kin,
    clearance_m: f64,
) -> Option<Front> {
    let ro = &sc.routes[o.route];
    let rj = &sc.routes[j.route];
    let ahead = |gap: f64| gap > 0.0 || (gap == 0.0 && j.id < o.id);
    // Shared leg: project j onto o's route.
    if let Some(start_on_o) = ro.leg_start(rj.geom.legs[j.leg]) {
        let sj_on_o = start_on_o + (j.s - rj.geom.cum[j.leg]);
        let gap = sj_on_o - o.s;
        if ahead(gap) {
            return Some(Front {
                kind: FrontKind::SharedLeg,
                gap,
            });
        }
    }
    let (b, sb_o) = o_next?;
    let sb_j = rj.bottleneck_at(b)?;
    let (d_o, d_j) = (sb_o - o.s, sb_j - j.s);
    if d_j > 0.0 {
        let gap = d_o - d_j;
        ahead(gap).then_some(Front {
            kind: FrontKind::NextBottleneck,
            gap,
        })
    } else if -d_j < clearance_m {
        Some(Front {
            kind: FrontKind::Clearing,
            gap: d_o - d_j,
        })
    } else {
        None
    }
}

/// Scales that map raw states to features of about [-1, 1].
#[derive(Debug, Clone, Copy)]
pub struct Normaliser {
    inv_wp: f64,
    inv_intr: f64,
    inv_v: f64,
    inv_a: f64,
    inv_hdg: f64,
}

impl Normaliser {
    /// From the scenario's observation settings.
    pub fn new(p: &ObservationParams) -> Self {
        Self {
            inv_wp: 1.0 / p.waypoint_distance_scale_m,
            inv_intr: 1.0 / p.intruder_distance_scale_m,
            inv_v: 1.0 / p.speed_scale_mps,
            inv_a: 1.0 / p.accel_scale_mps2,
            inv_hdg: 1.0 / p.heading_scale_deg,
        }
    }

    /// Ownship features `[d to next waypoint, v, heading, a]`.
    pub fn ownship(&self, d_wp: f64, v: f64, heading_deg: f64, a: f64) -> [f32; FEATURES] {
        [
            (d_wp * self.inv_wp) as f32,
            (v * self.inv_v) as f32,
            (heading_deg * self.inv_hdg) as f32,
            (a * self.inv_a) as f32,
        ]
    }

    /// Intruder features `[distance to ownship, v, heading, a]`.
    pub fn intruder(&self, dist: f64, v: f64, heading_deg: f64, a: f64) -> [f32; FEATURES] {
        [
            (dist * self.inv_intr) as f32,
            (v * self.inv_v) as f32,
            (heading_deg * self.inv_hdg) as f32,
            (a * self.inv_a) as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sc() -> Scenario {
        Scenario::frisco()
    }

    /// Aircraft `id` on route `route` at along-route distance `s`.
    fn kin(sc: &Scenario, id: usize, route: usize, s: f64) -> Kin {
        Kin {
            id,
            route,
            leg: sc.routes[route].geom.leg_at(s),
            s,
        }
    }

    const I: usize = 0;
    const II: usize = 1;
    const III: usize = 2;
    const M1_S: f64 = 3500.0; // WP1→WP3 is 3500.0 m long

    #[test]
    fn same_route_ahead_and_behind() {
        let sc = sc();
        let o = kin(&sc, 0, I, 1000.0);
        let ahead = kin(&sc, 1, I, 1300.0);
        let behind = kin(&sc, 2, I, 800.0);
        let f = front_of(&sc, &o, &ahead, 500.0).expect("ahead is in front");
        assert_eq!(f.kind, FrontKind::SharedLeg);
        assert!((f.gap - 300.0).abs() < 1e-9);
        assert_eq!(front_of(&sc, &o, &behind, 500.0), None);
        // And o is in front of the one behind: that is its follower relation.
        assert!(front_of(&sc, &behind, &o, 500.0).is_some());
    }

    #[test]
    fn merging_route_who_reaches_first() {
        let sc = sc();
        let o = kin(&sc, 0, I, M1_S - 400.0);
        let closer = kin(&sc, 1, II, M1_S - 300.0);
        let farther = kin(&sc, 2, II, M1_S - 600.0);
        let f = front_of(&sc, &o, &closer, 500.0).expect("closer to M1 is in front");
        assert_eq!(f.kind, FrontKind::NextBottleneck);
        assert!((f.gap - 100.0).abs() < 1e-6);
        assert_eq!(front_of(&sc, &o, &farther, 500.0), None);
        // Past the merge on the shared leg: in front by the shared-leg rule.
        let merged = kin(&sc, 3, II, M1_S + 200.0);
        assert_eq!(
            front_of(&sc, &o, &merged, 500.0).map(|f| f.kind),
            Some(FrontKind::SharedLeg)
        );
    }

    #[test]
    fn crossing_route_at_the_intersection() {
        let sc = sc();
        let in_s = 7000.0; // WP9 is 3500 m past WP3 on routes I and II, and on III.
        let o = kin(&sc, 0, I, in_s - 300.0);
        let first = kin(&sc, 1, III, in_s - 200.0);
        let later = kin(&sc, 2, III, in_s - 400.0);
        assert_eq!(
            front_of(&sc, &o, &first, 500.0).map(|f| f.kind),
            Some(FrontKind::NextBottleneck)
        );
        assert_eq!(front_of(&sc, &o, &later, 500.0), None);
        // Just past WP9 on the crossing route: clearing, until the clearance distance.
        let past = kin(&sc, 3, III, in_s + 150.0);
        assert_eq!(
            front_of(&sc, &o, &past, 500.0).map(|f| f.kind),
            Some(FrontKind::Clearing)
        );
        assert_eq!(front_of(&sc, &o, &past, 0.0), None);
        let gone = kin(&sc, 4, III, in_s + 600.0);
        assert_eq!(front_of(&sc, &o, &gone, 500.0), None);
        // A route that never meets o's next bottleneck: routes I and III before M1/M2.
        let o_early = kin(&sc, 0, I, 1000.0);
        let other = kin(&sc, 1, III, 3000.0);
        assert_eq!(front_of(&sc, &o_early, &other, 500.0), None);
    }

    #[test]
    fn ties_break_by_id_one_way_only() {
        let sc = sc();
        let a = kin(&sc, 0, I, M1_S - 300.0);
        let b = kin(&sc, 1, II, M1_S - 300.0);
        assert!(front_of(&sc, &b, &a, 500.0).is_some());
        assert!(front_of(&sc, &a, &b, 500.0).is_none());
    }

    #[test]
    fn frisco_features_stay_near_unit_range() {
        let sc = sc();
        let n = Normaliser::new(&sc.observation);
        let own = n.ownship(3500.0, 44.88, 180.0, -1.71);
        assert!(own.iter().all(|x| x.abs() <= 1.0 + 1e-6), "{own:?}");
        let intr = n.intruder(1000.0, 30.12, -90.0, 1.02);
        assert!(intr.iter().all(|x| x.abs() <= 1.0 + 1e-6), "{intr:?}");
    }

    #[test]
    fn next_bottleneck_sequence() {
        let sc = sc();
        assert_eq!(
            next_bottleneck(&sc, &kin(&sc, 0, I, 0.0)).map(|x| x.0),
            Some(0)
        );
        assert_eq!(
            next_bottleneck(&sc, &kin(&sc, 0, I, 3600.0)).map(|x| x.0),
            Some(2)
        );
        assert_eq!(next_bottleneck(&sc, &kin(&sc, 0, I, 7100.0)), None);
        assert_eq!(
            next_bottleneck(&sc, &kin(&sc, 0, III, 0.0)).map(|x| x.0),
            Some(1)
        );
    }
}
