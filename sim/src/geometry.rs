//! Planar geometry of routes: points, legs, and along-route ↔ position mapping.

use std::ops::{Add, Mul, Sub};

/// A point or vector in the local flat frame (metres; x east, y north).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Vec2 {
    /// East component.
    pub x: f64,
    /// North component.
    pub y: f64,
}

impl Vec2 {
    /// A vector from its components.
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
    /// Dot product.
    pub fn dot(self, o: Vec2) -> f64 {
        self.x * o.x + self.y * o.y
    }
    /// Squared length.
    pub fn norm2(self) -> f64 {
        self.dot(self)
    }
    /// Length.
    pub fn norm(self) -> f64 {
        self.norm2().sqrt()
    }
}

impl Add for Vec2 {
    type Output = Vec2;
    fn add(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x + o.x, self.y + o.y)
    }
}
impl Sub for Vec2 {
    type Output = Vec2;
    fn sub(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x - o.x, self.y - o.y)
    }
}
impl Mul<f64> for Vec2 {
    type Output = Vec2;
    fn mul(self, k: f64) -> Vec2 {
        Vec2::new(self.x * k, self.y * k)
    }
}

/// Compass heading in degrees (0 = north, 90 = east), in (-180, 180], of a direction.
pub fn heading_deg(d: Vec2) -> f64 {
    d.x.atan2(d.y).to_degrees()
}

/// A route compiled for fast along-route lookups.
#[derive(Debug, Clone)]
pub struct RouteGeom {
    /// Waypoint indices (into the scenario's waypoint list) in flying order.
    pub waypoints: Vec<usize>,
    /// Waypoint positions in flying order.
    pub points: Vec<Vec2>,
    /// Along-route distance of each waypoint from the route origin.
    pub cum: Vec<f64>,
    /// Unit direction of each leg.
    pub dir: Vec<Vec2>,
    /// Compass heading of each leg, degrees.
    pub heading: Vec<f64>,
    /// Global (scenario-wide) directed leg id of each leg.
    pub legs: Vec<usize>,
    /// Total length in metres.
    pub length: f64,
}

impl RouteGeom {
    /// Compiles a route from its waypoint indices, positions and global leg ids.
    pub fn new(waypoints: Vec<usize>, points: Vec<Vec2>, legs: Vec<usize>) -> Self {
        let mut cum = vec![0.0];
        let mut dir = Vec::new();
        let mut heading = Vec::new();
        for w in points.windows(2) {
            let d = w[1] - w[0];
            let len = d.norm();
            cum.push(cum.last().copied().unwrap_or(0.0) + len);
            let u = d * (1.0 / len);
            dir.push(u);
            heading.push(heading_deg(u));
        }
        let length = cum.last().copied().unwrap_or(0.0);
        Self {
            waypoints,
            points,
            cum,
            dir,
            heading,
            legs,
            length,
        }
    }

    /// Index of the leg that contains along-route distance `s` (the last leg at or past the end).
    pub fn leg_at(&self, s: f64) -> usize {
        let n = self.dir.len();
        // Routes have a handful of legs: a linear scan beats a binary search here.
        let mut k = 0;
        while k + 1 < n && s >= self.cum[k + 1] {
            k += 1;
        }
        k
    }

    /// Position at along-route distance `s` on leg `leg`.
    pub fn pos_on_leg(&self, leg: usize, s: f64) -> Vec2 {
        self.points[leg] + self.dir[leg] * (s - self.cum[leg])
    }

    /// Position at along-route distance `s`.
    pub fn pos(&self, s: f64) -> Vec2 {
        self.pos_on_leg(self.leg_at(s), s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn l_route() -> RouteGeom {
        RouteGeom::new(
            vec![0, 1, 2],
            vec![
                Vec2::new(0.0, 0.0),
                Vec2::new(100.0, 0.0),
                Vec2::new(100.0, 50.0),
            ],
            vec![0, 1],
        )
    }

    #[test]
    fn along_route_mapping() {
        let r = l_route();
        assert_eq!(r.length, 150.0);
        assert_eq!(r.leg_at(0.0), 0);
        assert_eq!(r.leg_at(99.9), 0);
        assert_eq!(r.leg_at(100.0), 1);
        assert_eq!(r.leg_at(1e9), 1);
        assert_eq!(r.pos(120.0), Vec2::new(100.0, 20.0));
        assert_eq!(r.heading, vec![90.0, 0.0]);
    }

    #[test]
    fn compass_headings() {
        assert_eq!(heading_deg(Vec2::new(0.0, 1.0)), 0.0);
        assert_eq!(heading_deg(Vec2::new(1.0, 0.0)), 90.0);
        assert_eq!(heading_deg(Vec2::new(-1.0, 0.0)), -90.0);
        assert_eq!(heading_deg(Vec2::new(0.0, -1.0)), 180.0);
    }
}
