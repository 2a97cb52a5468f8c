//! The radial layout: distribution centres with outbound spokes, crossings of
//! neighbouring hubs' spokes made waypoints and bottlenecks.

use crate::layout::crossing::{EXIT_GAP_M, crossing};
use crate::layout::text::{LayoutError, Traffic, bad, scenario_text};

/// Parameters of a radial (hub-and-spoke) layout.
#[derive(Debug, Clone, PartialEq)]
pub struct RadialLayout {
    /// The scenario's name.
    pub name: String,
    /// Distribution centres, on a square grid (row by row).
    pub hubs: u32,
    /// Distance between neighbouring hubs, metres.
    pub hub_spacing_m: f64,
    /// Outbound routes per hub.
    pub spokes: u32,
    /// Length of each spoke from the hub's exit ring, metres.
    pub spoke_length_m: f64,
    /// Who flies it and how much.
    pub traffic: Traffic,
}

impl RadialLayout {
    /// The radius of each hub's exit ring: neighbouring spokes start [`EXIT_GAP_M`] apart.
    pub fn exit_radius_m(&self) -> f64 {
        EXIT_GAP_M / 2.0 / (std::f64::consts::PI / f64::from(self.spokes)).sin()
    }

    /// The scenario file's text for this layout, validated by parsing it back.
    pub fn to_toml(&self) -> Result<String, LayoutError> {
        self.check()?;
        let cols = (f64::from(self.hubs).sqrt().ceil() as u32).max(1);
        let rows = self.hubs.div_ceil(cols);
        let (d, r0) = (self.hub_spacing_m, self.exit_radius_m());
        let step = 2.0 * std::f64::consts::PI / f64::from(self.spokes);
        // Each spoke: (hub, index, start, end).
        let mut spokes = Vec::new();
        for h in 0..self.hubs {
            let (row, col) = (h / cols, h % cols);
            let cx = (f64::from(col) - f64::from(cols - 1) / 2.0) * d;
            let cy = (f64::from(row) - f64::from(rows - 1) / 2.0) * d;
            let turn = if (row + col) % 2 == 1 {
                step / 2.0
            } else {
                0.0
            };
            for k in 0..self.spokes {
                let a = step * f64::from(k) + turn;
                let (c, s) = (a.cos(), a.sin());
                let p0 = (cx + r0 * c, cy + r0 * s);
                let p1 = (
                    cx + (r0 + self.spoke_length_m) * c,
                    cy + (r0 + self.spoke_length_m) * s,
                );
                spokes.push((h, k, p0, p1));
            }
        }
        // Crossings of spokes of different hubs: a shared waypoint on both, a bottleneck.
        let mut on_spoke: Vec<Vec<(f64, String)>> = vec![Vec::new(); spokes.len()];
        let mut waypoints = Vec::new();
        let mut bottlenecks = Vec::new();
        for p in 0..spokes.len() {
            for q in p + 1..spokes.len() {
                let (hp, kp, a0, a1) = spokes[p];
                let (hq, kq, b0, b1) = spokes[q];
                if hp == hq {
                    continue;
                }
                let Some((t, u, x, y)) = crossing(a0, a1, b0, b1).map_err(|_| {
                    bad(
                        "spoke_length_m",
                        format!(
                            "spoke {} of hub {} and spoke {} of hub {} run along each other; \
                             shorten the spokes or space the hubs further",
                            kp + 1,
                            hp + 1,
                            kq + 1,
                            hq + 1
                        ),
                    )
                })?
                else {
                    continue;
                };
                let name = format!("K{}", bottlenecks.len() + 1);
                waypoints.push((name.clone(), x, y));
                bottlenecks.push((format!("X{}", bottlenecks.len() + 1), name.clone()));
                on_spoke[p].push((t, name.clone()));
                on_spoke[q].push((u, name));
            }
        }
        let mut routes = Vec::new();
        for (i, &(h, k, p0, p1)) in spokes.iter().enumerate() {
            let (a, b) = (
                format!("H{}S{}a", h + 1, k + 1),
                format!("H{}S{}b", h + 1, k + 1),
            );
            waypoints.push((a.clone(), p0.0, p0.1));
            waypoints.push((b.clone(), p1.0, p1.1));
            let mut mid = std::mem::take(&mut on_spoke[i]);
            mid.sort_by(|x, y| x.0.total_cmp(&y.0));
            let path = std::iter::once(a)
                .chain(mid.into_iter().map(|m| m.1))
                .chain(std::iter::once(b))
                .collect();
            routes.push((format!("H{}S{}", h + 1, k + 1), path));
        }
        let geometry = format!(
            "--layout radial --hubs {} --hub-spacing-m {} --spokes {} --spoke-length-m {}",
            self.hubs, self.hub_spacing_m, self.spokes, self.spoke_length_m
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

    fn check(&self) -> Result<(), LayoutError> {
        if !(1..=64).contains(&self.hubs) {
            return Err(bad("hubs", format!("must be 1 to 64, got {}", self.hubs)));
        }
        if !(2..=64).contains(&self.spokes) {
            return Err(bad(
                "spokes",
                format!("must be 2 to 64, got {}", self.spokes),
            ));
        }
        self.traffic
            .check_companies(self.hubs * self.spokes, "spokes")?;
        for (field, v) in [
            ("hub_spacing_m", self.hub_spacing_m),
            ("spoke_length_m", self.spoke_length_m),
        ] {
            if !(v.is_finite() && (200.0..=50_000.0).contains(&v)) {
                return Err(bad(field, format!("must be 200 to 50,000 m, got {v}")));
            }
        }
        if self.hubs > 1 && self.hub_spacing_m < 2.0 * self.exit_radius_m() {
            return Err(bad(
                "hub_spacing_m",
                format!(
                    "hubs' exit rings ({:.0} m across for {} spokes) would overlap at {} m",
                    2.0 * self.exit_radius_m(),
                    self.spokes,
                    self.hub_spacing_m
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::RadialLayout;
    use crate::Scenario;
    use crate::layout::text::{Traffic, refused_field};

    fn radial() -> RadialLayout {
        RadialLayout {
            name: "radial-test".into(),
            hubs: 4,
            hub_spacing_m: 6000.0,
            spokes: 6,
            spoke_length_m: 5000.0,
            traffic: Traffic {
                companies: 4,
                aircraft_per_route: 3,
                slots: 10,
                interval_s: 10.0,
                max_intruders: Some(8),
            },
        }
    }

    #[test]
    fn a_radial_layout_crosses_only_spokes_of_different_hubs_and_shares_every_hub_among_the_companies()
     {
        let l = radial();
        let text = l.to_toml().unwrap();
        assert_eq!(text, l.to_toml().unwrap(), "deterministic");
        let sc = Scenario::from_toml_str(&text, "t").unwrap();
        assert_eq!(sc.routes.len(), 24);
        assert_eq!(sc.aircraft_count(), 72);
        assert!(
            !sc.bottlenecks.is_empty(),
            "5 km spokes 6 km apart reach each other"
        );
        let hub = |r: usize| sc.routes[r].name.split('S').next().unwrap().to_string();
        let nr = sc.routes.len();
        for p in 0..nr {
            // A spoke is as long as asked, crossings and all (they lie on its line).
            assert!((sc.routes[p].geom.length - 5000.0).abs() < 1e-6);
            for q in 0..nr {
                if p != q && hub(p) == hub(q) {
                    assert!(
                        sc.route_bottleneck[p * nr + q].is_none(),
                        "spokes of one hub never cross"
                    );
                }
            }
        }
        // Every bottleneck is a crossing of two spokes of different hubs.
        let crossings = (0..nr)
            .flat_map(|p| (p + 1..nr).map(move |q| (p, q)))
            .filter(|&(p, q)| sc.route_bottleneck[p * nr + q].is_some())
            .inspect(|&(p, q)| assert_ne!(hub(p), hub(q)))
            .count();
        assert_eq!(crossings, sc.bottlenecks.len());
        // Each company flies from every hub.
        for f in &sc.fleets {
            let mut hubs: Vec<String> = f.routes.iter().map(|&r| hub(r)).collect();
            hubs.dedup();
            hubs.sort();
            hubs.dedup();
            assert_eq!(hubs.len(), 4, "fleet {} flies from every hub", f.name);
        }
        // Neighbouring launch points on an exit ring are 300 m apart.
        let start = |r: usize| sc.routes[r].geom.points[0];
        assert!(((start(0) - start(1)).norm() - 300.0).abs() < 1e-6);
    }

    #[test]
    fn a_radial_layout_whose_spokes_would_run_along_each_other_is_refused_by_name() {
        let field = |l: RadialLayout| refused_field(l.to_toml());
        // 3 x 3 hubs with 4 spokes: hubs 1 and 3 of the first row point spokes at each
        // other along the row; 12 km reaches.
        let long = RadialLayout {
            hubs: 9,
            spokes: 4,
            hub_spacing_m: 5000.0,
            spoke_length_m: 12_000.0,
            ..radial()
        };
        assert_eq!(field(long), "spoke_length_m");
        assert_eq!(
            field(RadialLayout {
                hubs: 0,
                ..radial()
            }),
            "hubs"
        );
        assert_eq!(
            field(RadialLayout {
                spokes: 1,
                ..radial()
            }),
            "spokes"
        );
        assert_eq!(
            field(RadialLayout {
                hub_spacing_m: 500.0,
                ..radial()
            }),
            "hub_spacing_m"
        );
    }
}
