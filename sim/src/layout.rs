//! Generated city layouts (docs/dense.md#generated-layouts): scenarios beyond the Frisco
//! variants, made from a few parameters, as the scenario text the rest of skysep reads.
//!
//! The grid layout: `rows` east–west and `cols` north–south one-way corridors, `spacing_m`
//! apart, crossing at every intersection (each one a bottleneck). Neighbouring corridors fly
//! opposite ways, as one-way streets do. Each corridor starts and ends one spacing outside
//! the grid, so launches are clear of the first crossing. Corridors go to the companies in
//! turn (R1, C1, R2, C2, ...: company k gets every M-th), so no two companies launch on one
//! corridor; companies alternate the X and Y configurations. Everything else (timing,
//! separation, speeds, reward) is the Frisco scenario's. No randomness: the same parameters
//! give the same file.

use crate::scenario::{FRISCO_TOML, Scenario, ScenarioError};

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
    /// Companies (fleets), named A, B, C, ...
    pub companies: u32,
    /// Aircraft each company launches per corridor and episode.
    pub aircraft_per_route: u32,
    /// Launch slots per corridor (at least `aircraft_per_route`), `interval_s` apart.
    pub slots: u32,
    /// Time between launch slots, seconds.
    pub interval_s: f64,
    /// `observation.max_intruders`, if any.
    pub max_intruders: Option<u32>,
}

/// Why a layout cannot be made; names the parameter.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    /// A parameter is out of range.
    #[error("{field}: {message}")]
    Invalid {
        /// The parameter, e.g. `companies`.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// The generated text did not validate (a bug here, reported rather than hidden).
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
}

fn bad(field: &'static str, message: String) -> LayoutError {
    LayoutError::Invalid { field, message }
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
        let m = self.companies as usize;
        let fleets: Vec<(String, Vec<String>, &str)> = (0..m)
            .map(|k| {
                let name = ((b'A' + k as u8) as char).to_string();
                let mine = routes
                    .iter()
                    .skip(k)
                    .step_by(m)
                    .map(|(n, _)| n.clone())
                    .collect();
                (name, mine, if k % 2 == 0 { "X" } else { "Y" })
            })
            .collect();

        // Frisco's timing, separation, configurations and reward; our geometry and fleets.
        let mut doc: toml::Table = toml::from_str(FRISCO_TOML).map_err(|e| {
            bad(
                "frisco",
                format!("the built-in scenario does not parse: {e}"),
            )
        })?;
        let str_ = |v: &str| toml::Value::String(v.to_string());
        doc.insert("name".into(), str_(&self.name));
        if let Some(toml::Value::Table(sp)) = doc.get_mut("spawn") {
            sp.insert("slots".into(), toml::Value::Integer(self.slots.into()));
            sp.insert("interval_s".into(), toml::Value::Float(self.interval_s));
        }
        let table = |pairs: Vec<(&str, toml::Value)>| {
            toml::Value::Table(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
        };
        let arr = |v: &[String]| toml::Value::Array(v.iter().map(|s| str_(s)).collect());
        doc.insert(
            "waypoints".into(),
            toml::Value::Array(
                waypoints
                    .iter()
                    .map(|(n, x, y)| {
                        table(vec![
                            ("name", str_(n)),
                            ("x", toml::Value::Float(*x)),
                            ("y", toml::Value::Float(*y)),
                        ])
                    })
                    .collect(),
            ),
        );
        doc.insert(
            "bottlenecks".into(),
            toml::Value::Array(
                bottlenecks
                    .iter()
                    .map(|(n, w)| table(vec![("name", str_(n)), ("waypoint", str_(w))]))
                    .collect(),
            ),
        );
        doc.insert(
            "routes".into(),
            toml::Value::Array(
                routes
                    .iter()
                    .map(|(n, p)| table(vec![("name", str_(n)), ("waypoints", arr(p))]))
                    .collect(),
            ),
        );
        doc.insert(
            "fleets".into(),
            toml::Value::Array(
                fleets
                    .iter()
                    .map(|(n, rs, cfg)| {
                        table(vec![
                            ("name", str_(n)),
                            ("routes", arr(rs)),
                            (
                                "aircraft_per_route",
                                toml::Value::Integer(self.aircraft_per_route.into()),
                            ),
                            ("config", str_(cfg)),
                        ])
                    })
                    .collect(),
            ),
        );
        if let Some(k) = self.max_intruders {
            let mut obs = toml::Table::new();
            obs.insert("max_intruders".into(), toml::Value::Integer(k.into()));
            doc.insert("observation".into(), toml::Value::Table(obs));
        }
        let text = format!(
            "# Generated by `skysep scenario generate --layout grid --rows {} --cols {} --spacing-m {} \
             --companies {} --aircraft-per-route {} --slots {} --interval-s {}{}` \
             (docs/dense.md#generated-layouts).\n{}",
            self.rows,
            self.cols,
            self.spacing_m,
            self.companies,
            self.aircraft_per_route,
            self.slots,
            self.interval_s,
            self.max_intruders
                .map_or(String::new(), |k| format!(" --max-intruders {k}")),
            toml::to_string(&doc).map_err(|e| bad("layout", e.to_string()))?
        );
        Scenario::from_toml_str(&text, &self.name)?;
        Ok(text)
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
        let corridors = self.rows + self.cols;
        if self.companies == 0 || self.companies > 26 || self.companies > corridors {
            return Err(bad(
                "companies",
                format!(
                    "must be 1 to 26 and at most the {corridors} corridors, got {}",
                    self.companies
                ),
            ));
        }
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
    use super::{GridLayout, LayoutError};
    use crate::Scenario;

    fn layout() -> GridLayout {
        GridLayout {
            name: "grid-test".into(),
            rows: 3,
            cols: 4,
            spacing_m: 2000.0,
            companies: 4,
            aircraft_per_route: 6,
            slots: 20,
            interval_s: 5.0,
            max_intruders: Some(8),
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
        let field = |l: GridLayout| match l.to_toml() {
            Err(LayoutError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid parameter, got {other:?}"),
        };
        assert_eq!(
            field(GridLayout {
                companies: 8,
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
            slots: 2,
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
