//! The random-routes layout: merge points scattered over a square city, and routes that each
//! fly through a few of them in one general direction, launching outside them.
//!
//! Where two routes share a merge point they merge (or cross) there, and where two routes'
//! legs cross between merge points the crossing becomes a waypoint of both and a bottleneck,
//! as the radial layout's do; merge points flown by two routes or more are bottlenecks too.
//! Each route picks one of four headings (east, north, west, south) and steps from its first
//! merge point to a random one ahead of it within reach, so no route doubles back. What the
//! speed-only policies could never resolve is refused while routes are drawn (the route is
//! drawn again): a leg flown one way by one route and the other way by another, two legs
//! running along each other within 300 m, and launch points closer than
//! [`LAUNCH_GAP_M`] to a merge point or to another route's legs. Seeded: the same parameters give the
//! same file.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::layout::crossing::crossing;
use crate::layout::text::{LayoutError, Traffic, bad, scenario_text};

/// Parameters of a random-routes layout.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomLayout {
    /// The scenario's name.
    pub name: String,
    /// The generator's seed.
    pub seed: u64,
    /// Shared merge points scattered over the square.
    pub points: u32,
    /// Routes.
    pub routes: u32,
    /// Merge points each route flies through (fewer where none is left ahead of it).
    pub hops: u32,
    /// Side of the square the merge points lie in, metres.
    pub area_m: f64,
    /// Who flies it and how much.
    pub traffic: Traffic,
}

/// Least distance between two merge points, metres.
const POINT_GAP_M: f64 = 1000.0;

/// Farthest a route goes from one merge point to the next, metres.
const MAX_HOP_M: f64 = 3.5 * POINT_GAP_M;

/// Least distance of a launch point from another route's and from any merge point, metres.
pub const LAUNCH_GAP_M: f64 = 500.0;

/// Attempts at drawing one route before the layout is refused.
const ROUTE_TRIES: u32 = 200;

/// The four headings a route may take.
const HEADINGS: [(f64, f64); 4] = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)];

/// A route drawn: its points in flying order (launch, merge points by index, destination).
struct Drawn {
    launch: (f64, f64),
    merges: Vec<usize>,
    end: (f64, f64),
}

/// One straight leg of a route: its ends, and the merge points at them (none at a launch or a
/// destination).
#[derive(Clone, Copy)]
struct Leg {
    a: (f64, f64),
    b: (f64, f64),
    from: Option<usize>,
    to: Option<usize>,
}

impl Leg {
    /// Whether `o` is this very leg between two merge points: flown the same way
    /// (`Some(true)`), the other way (`Some(false)`), or another leg (`None`).
    fn shared_with(&self, o: &Leg) -> Option<bool> {
        let between = self.from.is_some() && self.to.is_some();
        if between && (self.from, self.to) == (o.from, o.to) {
            Some(true)
        } else if between && (self.from, self.to) == (o.to, o.from) {
            Some(false)
        } else {
            None
        }
    }
}

impl Drawn {
    /// Its legs in flying order.
    fn legs(&self, pts: &[(f64, f64)]) -> Vec<Leg> {
        let mut at: Vec<((f64, f64), Option<usize>)> = vec![(self.launch, None)];
        at.extend(self.merges.iter().map(|&m| (pts[m], Some(m))));
        at.push((self.end, None));
        at.windows(2)
            .map(|w| Leg {
                a: w[0].0,
                b: w[1].0,
                from: w[0].1,
                to: w[1].1,
            })
            .collect()
    }
}

/// Where legs of two routes or more cross between merge points: one waypoint on each, at
/// its place `t` (0 to 1) along that route's leg.
struct Crossing {
    x: f64,
    y: f64,
    on: Vec<(usize, usize, f64)>,
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

/// Distance from `p` to the segment a→b.
fn to_segment(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist(p, (a.0 + t * dx, a.1 + t * dy))
}

impl RandomLayout {
    /// The scenario file's text for this layout, validated by parsing it back.
    pub fn to_toml(&self) -> Result<String, LayoutError> {
        self.check()?;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let pts = self.merge_points(&mut rng)?;
        let mut drawn: Vec<Drawn> = Vec::new();
        // Every leg so far: (route, its index along the route, the leg).
        let mut legs: Vec<(usize, usize, Leg)> = Vec::new();
        let mut crossings: Vec<Crossing> = Vec::new();
        for r in 0..self.routes as usize {
            let mut placed = false;
            for _ in 0..ROUTE_TRIES {
                let d = self.draw(&mut rng, &pts);
                let mine = d.legs(&pts);
                // A launch onto or beside another route's leg would put an aircraft into
                // that route's traffic as it appears.
                if pts.iter().any(|&p| dist(p, d.launch) < LAUNCH_GAP_M)
                    || legs
                        .iter()
                        .any(|(_, _, l)| to_segment(d.launch, l.a, l.b) < LAUNCH_GAP_M)
                    || drawn.iter().any(|o| {
                        mine.iter()
                            .any(|l| to_segment(o.launch, l.a, l.b) < LAUNCH_GAP_M)
                    })
                {
                    continue;
                }
                let mut found: Vec<Crossing> = Vec::new();
                // Crossings already made that this route's legs pass through too (where it
                // crosses a leg another route shares): (crossing, this route's leg, t).
                let mut joins: Vec<(usize, (usize, usize, f64))> = Vec::new();
                let clash = mine.iter().enumerate().any(|(li, l)| {
                    legs.iter().any(|&(q, lj, o)| {
                        match l.shared_with(&o) {
                            Some(true) => return false, // one leg flown one way: a merge
                            Some(false) => return true, // one leg flown both ways
                            None => {}
                        }
                        match crossing(l.a, l.b, o.a, o.b) {
                            Err(()) => true,
                            Ok(None) => false,
                            Ok(Some((t, u, x, y))) => {
                                let at = |c: &Crossing| dist((c.x, c.y), (x, y)) < 1e-3;
                                if let Some(k) = crossings.iter().position(|c| {
                                    at(c) && c.on.iter().any(|o| (o.0, o.1) == (q, lj))
                                }) {
                                    if !joins.iter().any(|j| j.0 == k && j.1.1 == li) {
                                        joins.push((k, (r, li, t)));
                                    }
                                } else if let Some(c) = found
                                    .iter_mut()
                                    .find(|c| at(c) && c.on.iter().any(|o| (o.0, o.1) == (r, li)))
                                {
                                    c.on.push((q, lj, u));
                                } else {
                                    found.push(Crossing {
                                        x,
                                        y,
                                        on: vec![(r, li, t), (q, lj, u)],
                                    });
                                }
                                false
                            }
                        }
                    })
                });
                if clash {
                    continue;
                }
                legs.extend(mine.iter().enumerate().map(|(li, &l)| (r, li, l)));
                for (k, on) in joins {
                    crossings[k].on.push(on);
                }
                crossings.extend(found);
                drawn.push(d);
                placed = true;
                break;
            }
            if !placed {
                return Err(bad(
                    "routes",
                    format!(
                        "route {} of {} could not be drawn clear of the others in {ROUTE_TRIES} tries; \
                         ask fewer routes or a larger --area-m",
                        r + 1,
                        self.routes
                    ),
                ));
            }
        }
        // Waypoints: merge points flown, then crossings, then launches and destinations.
        let mut flown = vec![0u32; pts.len()];
        for d in &drawn {
            for &m in &d.merges {
                flown[m] += 1;
            }
        }
        let mut waypoints = Vec::new();
        let mut bottlenecks = Vec::new();
        for (m, &p) in pts.iter().enumerate() {
            if flown[m] > 0 {
                waypoints.push((format!("M{}", m + 1), p.0, p.1));
            }
            if flown[m] > 1 {
                bottlenecks.push((format!("X{}", bottlenecks.len() + 1), format!("M{}", m + 1)));
            }
        }
        // Each leg's crossings, by route and leg, with their place along the leg.
        let mut on_leg: Vec<Vec<Vec<(f64, String)>>> = drawn
            .iter()
            .map(|d| vec![Vec::new(); d.merges.len() + 1])
            .collect();
        for (k, c) in crossings.iter().enumerate() {
            let name = format!("K{}", k + 1);
            waypoints.push((name.clone(), c.x, c.y));
            bottlenecks.push((format!("X{}", bottlenecks.len() + 1), name.clone()));
            for &(p, lp, t) in &c.on {
                on_leg[p][lp].push((t, name.clone()));
            }
        }
        let mut routes = Vec::new();
        for (r, d) in drawn.iter().enumerate() {
            let (a, b) = (format!("Q{}a", r + 1), format!("Q{}b", r + 1));
            waypoints.push((a.clone(), d.launch.0, d.launch.1));
            waypoints.push((b.clone(), d.end.0, d.end.1));
            let mut path = vec![a];
            for (li, leg) in on_leg[r].iter_mut().enumerate() {
                leg.sort_by(|x, y| x.0.total_cmp(&y.0));
                path.extend(leg.drain(..).map(|c| c.1));
                match d.merges.get(li) {
                    Some(&m) => path.push(format!("M{}", m + 1)),
                    None => path.push(b.clone()),
                }
            }
            routes.push((format!("Q{}", r + 1), path));
        }
        let geometry = format!(
            "--layout random --seed {} --points {} --routes {} --hops {} --area-m {}",
            self.seed, self.points, self.routes, self.hops, self.area_m
        );
        scenario_text(
            &self.name,
            &geometry,
            &self.traffic,
            &waypoints,
            &bottlenecks,
            &routes,
        )
    }

    /// The merge points, uniformly over the square and at least [`POINT_GAP_M`] apart.
    fn merge_points(&self, rng: &mut ChaCha8Rng) -> Result<Vec<(f64, f64)>, LayoutError> {
        let half = self.area_m / 2.0;
        let mut pts: Vec<(f64, f64)> = Vec::with_capacity(self.points as usize);
        let mut tries = 0u64;
        while pts.len() < self.points as usize {
            tries += 1;
            if tries > 1000 * u64::from(self.points) {
                return Err(bad(
                    "points",
                    format!(
                        "{} merge points {POINT_GAP_M} m apart do not fit in a {} m square \
                         (placed {}); ask fewer or a larger --area-m",
                        self.points,
                        self.area_m,
                        pts.len()
                    ),
                ));
            }
            let p = (rng.random_range(-half..half), rng.random_range(-half..half));
            if pts.iter().all(|&q| dist(p, q) >= POINT_GAP_M) {
                pts.push(p);
            }
        }
        Ok(pts)
    }

    /// One route: a heading, a first merge point, then up to `hops - 1` more, each ahead of
    /// the last (at least a fifth of a gap further along the heading) and within
    /// [`MAX_HOP_M`]; it launches one to two and a half gaps behind its first and ends as far
    /// beyond its last, each with a sideways offset of up to one gap.
    fn draw(&self, rng: &mut ChaCha8Rng, pts: &[(f64, f64)]) -> Drawn {
        let (hx, hy) = HEADINGS[rng.random_range(0..HEADINGS.len())];
        let along = |p: (f64, f64)| p.0 * hx + p.1 * hy;
        let mut merges = vec![rng.random_range(0..pts.len())];
        while merges.len() < self.hops as usize {
            let cur = pts[merges[merges.len() - 1]];
            let ahead: Vec<usize> = (0..pts.len())
                .filter(|&m| {
                    along(pts[m]) > along(cur) + 0.2 * POINT_GAP_M && dist(pts[m], cur) <= MAX_HOP_M
                })
                .collect();
            if ahead.is_empty() {
                break;
            }
            merges.push(ahead[rng.random_range(0..ahead.len())]);
        }
        let mut off = |p: (f64, f64), sign: f64| {
            let back = rng.random_range(1.0..2.5) * POINT_GAP_M * sign;
            let side = rng.random_range(-1.0..1.0) * POINT_GAP_M;
            (p.0 + back * hx - side * hy, p.1 + back * hy + side * hx)
        };
        let launch = off(pts[merges[0]], -1.0);
        let end = off(pts[merges[merges.len() - 1]], 1.0);
        Drawn {
            launch,
            merges,
            end,
        }
    }

    fn check(&self) -> Result<(), LayoutError> {
        if !(2..=2000).contains(&self.points) {
            return Err(bad(
                "points",
                format!("must be 2 to 2,000, got {}", self.points),
            ));
        }
        if !(1..=4000).contains(&self.routes) {
            return Err(bad(
                "routes",
                format!("must be 1 to 4,000, got {}", self.routes),
            ));
        }
        if !(1..=16).contains(&self.hops) {
            return Err(bad("hops", format!("must be 1 to 16, got {}", self.hops)));
        }
        if !(self.area_m.is_finite() && (2000.0..=200_000.0).contains(&self.area_m)) {
            return Err(bad(
                "area_m",
                format!("must be 2,000 to 200,000 m, got {}", self.area_m),
            ));
        }
        self.traffic.check_companies(self.routes, "routes")
    }
}

#[cfg(test)]
mod tests {
    use super::RandomLayout;
    use crate::Scenario;
    use crate::layout::text::{Traffic, refused_field};

    fn random() -> RandomLayout {
        RandomLayout {
            name: "random-test".into(),
            seed: 7,
            points: 30,
            routes: 40,
            hops: 3,
            area_m: 12_000.0,
            traffic: Traffic {
                companies: 4,
                aircraft_per_route: 3,
                slots: 6,
                interval_s: 10.0,
                max_intruders: Some(8),
            },
        }
    }

    #[test]
    fn a_random_layout_is_seeded_and_every_meeting_of_two_routes_is_a_bottleneck() {
        let l = random();
        let text = l.to_toml().unwrap();
        assert_eq!(text, l.to_toml().unwrap(), "the same seed, the same file");
        let other = RandomLayout {
            seed: 8,
            ..random()
        }
        .to_toml()
        .unwrap();
        assert_ne!(text, other, "another seed, another layout");
        let sc = Scenario::from_toml_str(&text, "t").unwrap();
        assert_eq!(sc.routes.len(), 40);
        assert_eq!(sc.fleets.len(), 4);
        assert_eq!(sc.aircraft_count(), 120);
        let nr = sc.routes.len();
        let mut shared = 0;
        for p in 0..nr {
            for q in p + 1..nr {
                let (a, b) = (&sc.routes[p].geom.waypoints, &sc.routes[q].geom.waypoints);
                let common: Vec<_> = a.iter().filter(|w| b.contains(w)).collect();
                // Every waypoint two routes share is one of the scenario's bottlenecks.
                for w in &common {
                    assert!(
                        sc.bottlenecks.iter().any(|x| x.waypoint == **w),
                        "routes {p} and {q} meet at a waypoint that is no bottleneck"
                    );
                }
                if !common.is_empty() {
                    shared += 1;
                    assert!(sc.route_bottleneck[p * nr + q].is_some());
                }
            }
        }
        assert!(shared > 0, "some routes meet");
        // Launch points are clear of each other.
        for p in 0..nr {
            for q in p + 1..nr {
                let d = (sc.routes[p].geom.points[0] - sc.routes[q].geom.points[0]).norm();
                assert!(d >= super::LAUNCH_GAP_M, "launches {p} and {q} {d} m apart");
            }
        }
    }

    #[test]
    fn every_seed_gives_a_scenario_that_validates_denser_layouts_too() {
        for seed in 0..40 {
            for (points, routes, area_m) in [(30, 30, 16_000.0), (100, 100, 24_000.0)] {
                let l = RandomLayout {
                    seed,
                    points,
                    routes,
                    area_m,
                    ..random()
                };
                let sc = Scenario::from_toml_str(&l.to_toml().unwrap(), "t").unwrap();
                assert_eq!(sc.routes.len(), routes as usize, "seed {seed}");
            }
        }
    }

    #[test]
    fn a_random_layout_that_cannot_be_drawn_names_the_parameter() {
        let field = |l: RandomLayout| refused_field(l.to_toml());
        // 100 points 1 km apart do not fit in a 4 km square.
        assert_eq!(
            field(RandomLayout {
                points: 100,
                area_m: 4000.0,
                ..random()
            }),
            "points"
        );
        // 400 launch points 500 m apart do not fit around a 3 km square's few points.
        assert_eq!(
            field(RandomLayout {
                points: 4,
                routes: 400,
                area_m: 3000.0,
                ..random()
            }),
            "routes"
        );
        assert_eq!(
            field(RandomLayout {
                hops: 0,
                ..random()
            }),
            "hops"
        );
        assert_eq!(
            field(RandomLayout {
                area_m: f64::NAN,
                ..random()
            }),
            "area_m"
        );
        assert_eq!(
            field(RandomLayout {
                routes: 3,
                ..random()
            }),
            "companies"
        );
    }
}
