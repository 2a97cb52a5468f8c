//! What every generated layout shares: its traffic (companies, launches, observation cap),
//! the routes dealt to the companies, and the scenario text made of a geometry.

use crate::scenario::{FRISCO_TOML, Scenario, ScenarioError};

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
    pub(super) fn flags(&self) -> String {
        format!(
            "--companies {} --aircraft-per-route {} --slots {} --interval-s {}",
            self.companies, self.aircraft_per_route, self.slots, self.interval_s
        )
    }

    /// Refuses a company count out of 1 to 26 or above the layout's `routes` (named `what`).
    pub(super) fn check_companies(&self, routes: u32, what: &str) -> Result<(), LayoutError> {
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

pub(super) fn bad(field: &'static str, message: String) -> LayoutError {
    LayoutError::Invalid { field, message }
}

/// A company's name, its routes and its configuration.
type FleetPlan = (String, Vec<String>, &'static str);

/// The routes dealt to `companies` companies in turn (company k gets every M-th), named A,
/// B, C, ..., alternating the X and Y configurations.
pub(super) fn deal(routes: &[String], companies: u32) -> Vec<FleetPlan> {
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
pub(super) fn scenario_text(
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

/// The parameter a layout's refusal names (tests).
#[cfg(test)]
pub(super) fn refused_field(made: Result<String, LayoutError>) -> &'static str {
    match made {
        Err(LayoutError::Invalid { field, .. }) => field,
        other => panic!("expected an invalid parameter, got {other:?}"),
    }
}
