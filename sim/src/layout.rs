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
//!
//! The radial layout: `hubs` distribution centres on a square grid `hub_spacing_m` apart,
//! each with `spokes` outbound one-way routes (deliveries) leaving from an exit ring around
//! it, `spoke_length_m` long. Spokes of one hub never cross; spokes of neighbouring hubs
//! cross where they are long enough to reach each other, and every such crossing becomes a
//! waypoint of both routes and a bottleneck. Alternate hubs turn their spokes by half a
//! spoke's angle, so row and column neighbours never point spokes along one line (where
//! farther hubs would, the layout is refused). A hub's spokes go to the companies in turn,
//! so every company flies from every hub.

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
    /// Who flies it and how much.
    pub traffic: Traffic,
}

/// The traffic of a generated layout, whatever its geometry: the companies its routes are
/// dealt to, the launches per route, their slots, the observation cap.
#[derive(Debug, Clone, PartialEq)]
pub struct Traffic {
    /// Companies (fleets), named A, B, C, ...
    pub companies: u32,
    /// Aircraft each company launches per route and episode.
    pub aircraft_per_route: u32,
    /// Launch slots per route (at least `aircraft_per_route`), `interval_s` apart.
    pub slots: u32,
    /// Time between launch slots, seconds.
    pub interval_s: f64,
    /// `observation.max_intruders`, if any.
    pub max_intruders: Option<u32>,
}

impl Traffic {
    /// The flags that make this traffic, as `skysep scenario generate` takes them.
    fn flags(&self) -> String {
        format!(
            "--companies {} --aircraft-per-route {} --slots {} --interval-s {}",
            self.companies, self.aircraft_per_route, self.slots, self.interval_s
        )
    }

    /// Refuses a company count out of 1 to 26 or above the layout's `routes` (named `what`).
    fn check_companies(&self, routes: u32, what: &str) -> Result<(), LayoutError> {
        let m = self.companies;
        if m == 0 || m > 26 || m > routes {
            return Err(bad(
                "companies",
                format!("must be 1 to 26 and at most the {routes} {what}, got {m}"),
            ));
        }
        Ok(())
    }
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

/// A company's name, its routes and its configuration.
type FleetPlan = (String, Vec<String>, &'static str);

/// The routes dealt to `companies` companies in turn (company k gets every M-th), named A,
/// B, C, ..., alternating the X and Y configurations.
fn deal(routes: &[String], companies: u32) -> Vec<FleetPlan> {
    let m = companies as usize;
    (0..m)
        .map(|k| {
            let name = ((b'A' + k as u8) as char).to_string();
            let mine = routes.iter().skip(k).step_by(m).cloned().collect();
            (name, mine, if k % 2 == 0 { "X" } else { "Y" })
        })
        .collect()
}

/// The scenario text of a layout, validated by parsing it back: Frisco's timing,
/// separation, configurations and reward with this geometry and this traffic, the routes
/// dealt to the companies ([`deal`]); the command that makes it (`geometry`'s flags, then
/// the traffic's) on its first line.
fn scenario_text(
    name: &str,
    geometry: &str,
    traffic: &Traffic,
    waypoints: &[(String, f64, f64)],
    bottlenecks: &[(String, String)],
    routes: &[(String, Vec<String>)],
) -> Result<String, LayoutError> {
    let names: Vec<String> = routes.iter().map(|r| r.0.clone()).collect();
    let fleets = deal(&names, traffic.companies);
    let mut doc: toml::Table = toml::from_str(FRISCO_TOML).map_err(|e| {
        bad(
            "frisco",
            format!("the built-in scenario does not parse: {e}"),
        )
    })?;
    let str_ = |v: &str| toml::Value::String(v.to_string());
    doc.insert("name".into(), str_(name));
    if let Some(toml::Value::Table(sp)) = doc.get_mut("spawn") {
        sp.insert("slots".into(), toml::Value::Integer(traffic.slots.into()));
        sp.insert("interval_s".into(), toml::Value::Float(traffic.interval_s));
    }
    let table = |pairs: Vec<(&str, toml::Value)>| {
        toml::Value::Table(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
    };
    let arr = |v: &[String]| toml::Value::Array(v.iter().map(|s| str_(s)).collect());
    let mut put = |key: &str, rows: Vec<toml::Value>| {
        doc.insert(key.into(), toml::Value::Array(rows));
    };
    put(
        "waypoints",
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
    );
    put(
        "bottlenecks",
        bottlenecks
            .iter()
            .map(|(n, w)| table(vec![("name", str_(n)), ("waypoint", str_(w))]))
            .collect(),
    );
    put(
        "routes",
        routes
            .iter()
            .map(|(n, p)| table(vec![("name", str_(n)), ("waypoints", arr(p))]))
            .collect(),
    );
    let per_route = toml::Value::Integer(traffic.aircraft_per_route.into());
    put(
        "fleets",
        fleets
            .iter()
            .map(|(n, rs, cfg)| {
                table(vec![
                    ("name", str_(n)),
                    ("routes", arr(rs)),
                    ("aircraft_per_route", per_route.clone()),
                    ("config", str_(cfg)),
                ])
            })
            .collect(),
    );
    if let Some(k) = traffic.max_intruders {
        let mut obs = toml::Table::new();
        obs.insert("max_intruders".into(), toml::Value::Integer(k.into()));
        doc.insert("observation".into(), toml::Value::Table(obs));
    }
    let text = format!(
        "# Generated by `skysep scenario generate {geometry} {}{}` (docs/dense.md#generated-layouts).\n{}",
        traffic.flags(),
        traffic
            .max_intruders
            .map_or(String::new(), |k| format!(" --max-intruders {k}")),
        toml::to_string(&doc).map_err(|e| bad("layout", e.to_string()))?
    );
    Scenario::from_toml_str(&text, name)?;
    Ok(text)
}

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

/// Distance between neighbouring spokes' launch points on a hub's exit ring, metres: three
/// NMAC distances of Frisco's separation, so simultaneous launches are clear of each other.
const EXIT_GAP_M: f64 = 300.0;

/// Sine of the smallest angle two crossing spokes may meet at: flatter than this, two
/// routes run along each other (a merge, not a crossing) and the layout is refused.
const MIN_CROSSING_SIN: f64 = 0.05;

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

/// Where segments a0→a1 and b0→b1 cross strictly inside both: (t along a, u along b, x, y);
/// `Ok(None)` if they do not, `Err(())` if they are (nearly) parallel and overlap.
#[allow(clippy::type_complexity)]
fn crossing(
    a0: (f64, f64),
    a1: (f64, f64),
    b0: (f64, f64),
    b1: (f64, f64),
) -> Result<Option<(f64, f64, f64, f64)>, ()> {
    let (rx, ry) = (a1.0 - a0.0, a1.1 - a0.1);
    let (sx, sy) = (b1.0 - b0.0, b1.1 - b0.1);
    let den = rx * sy - ry * sx;
    let (qx, qy) = (b0.0 - a0.0, b0.1 - a0.1);
    let (lr, ls) = ((rx * rx + ry * ry).sqrt(), (sx * sx + sy * sy).sqrt());
    if den.abs() < MIN_CROSSING_SIN * lr * ls {
        // Nearly parallel: a problem only if they come within reach of each other.
        let off = (qx * ry - qy * rx).abs() / lr;
        let t0 = (qx * rx + qy * ry) / (lr * lr);
        let t1 = ((b1.0 - a0.0) * rx + (b1.1 - a0.1) * ry) / (lr * lr);
        let overlap = t0.max(t1) > 0.0 && t0.min(t1) < 1.0;
        return if off < EXIT_GAP_M && overlap {
            Err(())
        } else {
            Ok(None)
        };
    }
    let t = (qx * sy - qy * sx) / den;
    let u = (qx * ry - qy * rx) / den;
    // A crossing at a spoke's very end would be a waypoint on top of another.
    let inside = |v: f64| v > 1e-6 && v < 1.0 - 1e-6;
    Ok((inside(t) && inside(u)).then_some((t, u, a0.0 + t * rx, a0.1 + t * ry)))
}

#[cfg(test)]
mod tests {
    use super::{GridLayout, LayoutError, RadialLayout, Traffic};
    use crate::Scenario;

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
        let field = |l: GridLayout| match l.to_toml() {
            Err(LayoutError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid parameter, got {other:?}"),
        };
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
        let field = |l: RadialLayout| match l.to_toml() {
            Err(LayoutError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid parameter, got {other:?}"),
        };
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
