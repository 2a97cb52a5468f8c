//! The grid layout: one-way corridors crossing at every intersection.

use crate::layout::text::{LayoutError, Traffic, bad, scenario_text};

/// Parameters of a grid layout.
#[derive(Debug, Clone, PartialEq)]
pub struct GridLayout {
    /// The scenario's name.
    pub name: String,
    /// East–west corridors.
    pub rows: u32,
    /// North–south corridors.
    pub cols: u32,
    /// Distance between neighbouring corridors, metres.
    pub spacing_m: f64,
    /// Who flies it and how much.
    pub traffic: Traffic,
}

impl GridLayout {
    /// The scenario file's text for this layout, validated by parsing it back.
    pub fn to_toml(&self) -> Result<String, LayoutError> {
        self.check()?;
        let (rows, cols, s) = (self.rows as i64, self.cols as i64, self.spacing_m);
        // Centred on the origin: intersection (i, j) at column j, row i.
        let x = |j: i64| (j as f64 - (cols - 1) as f64 / 2.0) * s;
        let y = |i: i64| (i as f64 - (rows - 1) as f64 / 2.0) * s;
        let mut waypoints = Vec::new();
        let mut bottlenecks = Vec::new();
        for i in 0..rows {
            for j in 0..cols {
                waypoints.push((format!("N{}_{}", i + 1, j + 1), x(j), y(i)));
                bottlenecks.push((
                    format!("X{}_{}", i + 1, j + 1),
                    format!("N{}_{}", i + 1, j + 1),
                ));
            }
        }
        // Corridors: (name, waypoint names in flying order).
        let mut rows_r = Vec::new();
        for i in 0..rows {
            let (w, e) = (format!("W{}", i + 1), format!("E{}", i + 1));
            waypoints.push((w.clone(), x(-1), y(i)));
            waypoints.push((e.clone(), x(cols), y(i)));
            let mut path: Vec<String> = std::iter::once(w)
                .chain((0..cols).map(|j| format!("N{}_{}", i + 1, j + 1)))
                .chain(std::iter::once(e))
                .collect();
            if i % 2 == 1 {
                path.reverse();
            }
            rows_r.push((format!("R{}", i + 1), path));
        }
        let mut cols_r = Vec::new();
        for j in 0..cols {
            let (so, no) = (format!("S{}", j + 1), format!("T{}", j + 1));
            waypoints.push((so.clone(), x(j), y(-1)));
            waypoints.push((no.clone(), x(j), y(rows)));
            let mut path: Vec<String> = std::iter::once(so)
                .chain((0..rows).map(|i| format!("N{}_{}", i + 1, j + 1)))
                .chain(std::iter::once(no))
                .collect();
            if j % 2 == 1 {
                path.reverse();
            }
            cols_r.push((format!("C{}", j + 1), path));
        }
        let mut routes = Vec::new();
        let (mut r, mut c) = (rows_r.into_iter(), cols_r.into_iter());
        loop {
            match (r.next(), c.next()) {
                (None, None) => break,
                (a, b) => routes.extend(a.into_iter().chain(b)),
            }
        }
        let geometry = format!(
            "--layout grid --rows {} --cols {} --spacing-m {}",
            self.rows, self.cols, self.spacing_m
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
        if self.rows == 0 || self.cols == 0 {
            return Err(bad(
                "rows, cols",
                "a grid needs at least one of each".into(),
            ));
        }
        if self.rows > 100 || self.cols > 100 {
            return Err(bad("rows, cols", "at most 100 corridors each way".into()));
        }
        self.traffic
            .check_companies(self.rows + self.cols, "corridors")?;
        if !(self.spacing_m.is_finite() && (200.0..=50_000.0).contains(&self.spacing_m)) {
            return Err(bad(
                "spacing_m",
                format!("must be 200 to 50,000 m, got {}", self.spacing_m),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::GridLayout;
    use crate::Scenario;
    use crate::layout::text::{LayoutError, Traffic, refused_field};

    fn layout() -> GridLayout {
        GridLayout {
            name: "grid-test".into(),
            rows: 3,
            cols: 4,
            spacing_m: 2000.0,
            traffic: Traffic {
                companies: 4,
                aircraft_per_route: 6,
                slots: 20,
                interval_s: 5.0,
                max_intruders: Some(8),
            },
        }
    }

    #[test]
    fn a_grid_layout_gives_every_company_its_corridors_and_every_crossing_a_bottleneck() {
        let text = layout().to_toml().unwrap();
        assert_eq!(text, layout().to_toml().unwrap(), "deterministic");
        let sc = Scenario::from_toml_str(&text, "t").unwrap();
        assert_eq!(sc.routes.len(), 7);
        assert_eq!(sc.bottlenecks.len(), 12);
        assert_eq!(sc.fleets.len(), 4);
        let mut flown: Vec<usize> = sc.fleets.iter().flat_map(|f| f.routes.clone()).collect();
        flown.sort_unstable();
        assert_eq!(
            flown,
            (0..7).collect::<Vec<_>>(),
            "each corridor flown by one company"
        );
        assert_eq!(sc.aircraft_count(), 42);
        assert_eq!(sc.max_intruders(), 8);
        // A row and a column corridor cross at their shared intersection.
        let r1 = sc.routes.iter().position(|r| r.name == "R1").unwrap();
        let c1 = sc.routes.iter().position(|r| r.name == "C1").unwrap();
        let nr = sc.routes.len();
        assert!(sc.route_bottleneck[r1 * nr + c1].is_some());
        // 2 km spacing, 4 columns: a row corridor is 5 spacings long.
        assert!((sc.routes[r1].geom.length - 10_000.0).abs() < 1e-6);
    }

    #[test]
    fn a_layout_out_of_range_names_the_parameter() {
        let field = |l: GridLayout| refused_field(l.to_toml());
        assert_eq!(
            field(GridLayout {
                traffic: Traffic {
                    companies: 8,
                    ..layout().traffic
                },
                ..layout()
            }),
            "companies"
        );
        assert_eq!(
            field(GridLayout {
                rows: 0,
                ..layout()
            }),
            "rows, cols"
        );
        assert_eq!(
            field(GridLayout {
                spacing_m: 50.0,
                ..layout()
            }),
            "spacing_m"
        );
        // What the scenario itself refuses comes back as its error, with its dotted path.
        match (GridLayout {
            traffic: Traffic {
                slots: 2,
                ..layout().traffic
            },
            ..layout()
        })
        .to_toml()
        {
            Err(LayoutError::Scenario(e)) => {
                assert!(e.to_string().contains("aircraft_per_route"), "{e}")
            }
            other => panic!("expected the scenario's error, got {other:?}"),
        }
    }
}
