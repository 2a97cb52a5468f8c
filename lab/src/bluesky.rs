//! `skysep export bluesky`: an episode as a BlueSky scenario (`.scn`) file, so that a case
//! can be opened in the field's open simulator (docs/observability.md#bluesky-export).
//!
//! The local frame (metres, x east, y north) is placed on the WGS-84 ellipsoid at the
//! scenario's `[geo]` origin with the ellipsoid's meridional and prime-vertical radii there
//! (a local tangent-plane approximation: under 1 m of error across Frisco's 13 km).
//! Every scenario waypoint becomes a `DEFWPT`; every aircraft a `CRE` at its spawn time at its
//! route's first waypoint, heading for the second, with `ADDWPT` for the rest of its route,
//! `LNAV`/`VNAV` on, and, optionally, a `SPD` wherever its speed changed between two
//! decision steps (the speed it reached at the end of that step).

use std::fmt::Write;

use skysep_sim::Scenario;
use skysep_sim::geometry::{Vec2, heading_deg};
use skysep_sim::track::Track;

/// WGS-84 semi-major axis, metres.
const WGS84_A: f64 = 6_378_137.0;
/// WGS-84 first eccentricity squared.
const WGS84_E2: f64 = 6.694_379_990_14e-3;
/// Knots per metre per second.
pub const KTS_PER_MPS: f64 = 3600.0 / 1852.0;

/// What the export writes.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// BlueSky aircraft type of every aircraft.
    pub aircraft_type: String,
    /// Flight altitude, feet (the simulator is two-dimensional).
    pub altitude_ft: f64,
    /// Also write the speed the policies chose (SPD commands); otherwise aircraft fly their
    /// spawn speed and BlueSky's own logic decides.
    pub speeds: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            aircraft_type: "M600".into(),
            altitude_ft: 200.0,
            speeds: true,
        }
    }
}

/// Latitude and longitude, degrees, of local point `p` in scenario `sc`'s frame.
pub fn to_lat_lon(sc: &Scenario, p: Vec2) -> (f64, f64) {
    let phi = sc.geo.lat.to_radians();
    let w = (1.0 - WGS84_E2 * phi.sin().powi(2)).sqrt();
    let meridional = WGS84_A * (1.0 - WGS84_E2) / w.powi(3);
    let prime_vertical = WGS84_A / w;
    (
        sc.geo.lat + (p.y / meridional).to_degrees(),
        sc.geo.lon + (p.x / (prime_vertical * phi.cos())).to_degrees(),
    )
}

/// `HH:MM:SS.hh`, BlueSky's scenario time stamp.
pub fn timestamp(t_s: f64) -> String {
    let cs = (t_s.max(0.0) * 100.0).round() as u64;
    format!(
        "{:02}:{:02}:{:02}.{:02}",
        cs / 360_000,
        cs / 6_000 % 60,
        cs / 100 % 60,
        cs % 100
    )
}

/// The callsign of aircraft `id` of fleet `fleet`: fleet name and id, e.g. `A7`, `B23`.
pub fn callsign(fleet: &str, id: usize) -> String {
    format!("{fleet}{id}")
}

/// The `.scn` text of episode `track` flown in scenario `sc`.
pub fn scenario_file(sc: &Scenario, track: &Track, opts: &ExportOptions) -> String {
    let mut cmds: Vec<(f64, usize, String)> = Vec::new();
    let mut push = |t: f64, cmd: String| {
        let order = cmds.len();
        cmds.push((t, order, cmd));
    };
    let (lat0, lon0) = (sc.geo.lat, sc.geo.lon);
    push(0.0, format!("PAN {lat0:.6} {lon0:.6}"));
    push(0.0, "ZOOM 8".into());
    for w in &sc.waypoints {
        let (lat, lon) = to_lat_lon(sc, w.pos);
        push(0.0, format!("DEFWPT {},{lat:.7},{lon:.7},FIX", w.name));
    }
    let spd0 = sc.spawn.initial_speed_mps * KTS_PER_MPS;
    let alt = opts.altitude_ft;
    for (id, a) in track.aircraft.iter().enumerate() {
        let route = &sc.routes[a.route];
        let acid = callsign(&track.fleets[a.fleet], id);
        let pts = &route.geom.points;
        let (Some(&p0), Some(&p1)) = (pts.first(), pts.get(1)) else {
            continue; // a validated route has at least two waypoints
        };
        let (lat, lon) = to_lat_lon(sc, p0);
        let hdg = heading_deg(p1 - p0).rem_euclid(360.0);
        push(
            a.spawn_s,
            format!(
                "CRE {acid},{},{lat:.7},{lon:.7},{hdg:.2},{alt:.0},{spd0:.2}",
                opts.aircraft_type
            ),
        );
        for &w in &route.geom.waypoints[1..] {
            push(
                a.spawn_s,
                format!("ADDWPT {acid} {},{alt:.0},{spd0:.2}", sc.waypoints[w].name),
            );
        }
        push(a.spawn_s, format!("LNAV {acid} ON"));
        push(a.spawn_s, format!("VNAV {acid} ON"));
        if let Some(end) = a.end_s {
            push(end, format!("DEL {acid}"));
        }
    }
    if opts.speeds {
        for pair in track.frames.windows(2) {
            for p in &pair[0].aircraft {
                let Some(next) = pair[1].aircraft.iter().find(|q| q.id == p.id) else {
                    continue;
                };
                if (next.v - p.v).abs() > 1e-6 {
                    let acid = callsign(&track.fleets[track.aircraft[p.id].fleet], p.id);
                    push(
                        pair[0].t_s,
                        format!("SPD {acid} {:.2}", next.v * KTS_PER_MPS),
                    );
                }
            }
        }
    }
    // Stable by time, then by the order written (CRE before its ADDWPTs).
    cmds.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# skysep episode exported for BlueSky: scenario {}, {} aircraft, {} NMACs",
        track.scenario,
        track.aircraft.len(),
        track.nmacs.len()
    );
    let _ = writeln!(
        out,
        "# local frame origin {lat0}, {lon0}; altitude {alt} ft; type {}; speeds in knots",
        opts.aircraft_type
    );
    for n in &track.nmacs {
        let (lat, lon) = to_lat_lon(sc, n.midpoint);
        let _ = writeln!(
            out,
            "# NMAC at {}: {} and {}, closest {:.1} m, near {lat:.6} {lon:.6}",
            timestamp(n.t_s),
            callsign(&track.fleets[n.fleets.0], n.aircraft.0),
            callsign(&track.fleets[n.fleets.1], n.aircraft.1),
            n.d_min_m
        );
    }
    for (t, _, cmd) in cmds {
        let _ = writeln!(out, "{}>{cmd}", timestamp(t));
    }
    out
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;
    use std::sync::Arc;

    use skysep_sim::Scenario;
    use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};
    use skysep_sim::rollout::Runner;
    use skysep_sim::setup::EpisodeSetup;

    use super::*;

    fn episode(seed: u64) -> (Arc<Scenario>, Track) {
        let sc = Arc::new(Scenario::frisco());
        let mut setup = EpisodeSetup::new(Arc::clone(&sc), RuleParams::default());
        for s in ["random:X", "rule-based:Y"] {
            setup = setup.slot(
                s.parse::<PolicySpec>().expect("spec"),
                None,
                ActionMode::Greedy,
            );
        }
        let (mut env, mut policies) = setup.build().expect("builds");
        let (_, track) = Runner::default().run_tracked(&mut env, &mut policies, 0, seed);
        (sc, track)
    }

    /// Seconds from a `HH:MM:SS.hh` stamp.
    fn seconds(stamp: &str) -> f64 {
        let parts: Vec<f64> = stamp
            .split(':')
            .map(|p| p.parse().expect("number"))
            .collect();
        parts[0] * 3600.0 + parts[1] * 60.0 + parts[2]
    }

    #[test]
    fn timestamps_are_hours_minutes_seconds_and_hundredths() {
        assert_eq!(timestamp(0.0), "00:00:00.00");
        assert_eq!(timestamp(35.0), "00:00:35.00");
        assert_eq!(timestamp(3723.456), "01:02:03.46");
    }

    #[test]
    fn the_origin_maps_to_the_geo_reference_and_a_kilometre_north_is_about_0_009_degrees() {
        let sc = Scenario::frisco();
        let (lat, lon) = to_lat_lon(&sc, Vec2::new(0.0, 0.0));
        assert_eq!((lat, lon), (sc.geo.lat, sc.geo.lon));
        let (lat, _) = to_lat_lon(&sc, Vec2::new(0.0, 1000.0));
        // 1 km of meridian at 33° N is 1/110.9 km per degree.
        assert!(((lat - sc.geo.lat) * 110_900.0 - 1000.0).abs() < 5.0);
    }

    #[test]
    fn the_file_creates_every_aircraft_at_its_spawn_time_with_every_waypoint_of_its_route() {
        let (sc, track) = episode(4);
        let text = scenario_file(&sc, &track, &ExportOptions::default());
        let mut created: HashMap<String, (f64, Vec<String>)> = HashMap::new();
        let mut defined = Vec::new();
        let mut last_t = 0.0;
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let (stamp, cmd) = line
                .split_once('>')
                .expect("every command has a time stamp");
            let t = seconds(stamp);
            assert!(t >= last_t, "commands out of time order at {line}");
            last_t = t;
            let mut words = cmd.split([' ', ',']);
            match words.next() {
                Some("DEFWPT") => defined.push(words.next().expect("name").to_string()),
                Some("CRE") => {
                    let acid = words.next().expect("acid").to_string();
                    assert_eq!(words.next(), Some("M600"));
                    created.insert(acid, (t, Vec::new()));
                }
                Some("ADDWPT") => {
                    let acid = words.next().expect("acid");
                    let wp = words.next().expect("waypoint").to_string();
                    let entry = created.get_mut(acid).expect("ADDWPT after its CRE");
                    assert_eq!(entry.0, t, "{acid}'s route is given when it is created");
                    entry.1.push(wp);
                }
                _ => {}
            }
        }
        let names: Vec<String> = sc.waypoints.iter().map(|w| w.name.clone()).collect();
        assert_eq!(defined, names);
        assert_eq!(created.len(), track.aircraft.len());
        for (id, a) in track.aircraft.iter().enumerate() {
            let acid = callsign(&track.fleets[a.fleet], id);
            let (t, wps) = &created[&acid];
            assert!(
                (t - a.spawn_s).abs() <= 0.005,
                "{acid} created at {t}, spawns at {}",
                a.spawn_s
            );
            let route: Vec<String> = sc.routes[a.route].geom.waypoints[1..]
                .iter()
                .map(|&w| sc.waypoints[w].name.clone())
                .collect();
            assert_eq!(wps, &route, "{acid}'s waypoints");
        }
    }

    #[test]
    fn speed_commands_follow_the_speeds_the_aircraft_flew() {
        let (sc, track) = episode(2);
        let text = scenario_file(&sc, &track, &ExportOptions::default());
        let spd: Vec<&str> = text.lines().filter(|l| l.contains(">SPD ")).collect();
        let changes: usize = track
            .frames
            .windows(2)
            .map(|w| {
                w[0].aircraft
                    .iter()
                    .filter(|p| {
                        w[1].aircraft
                            .iter()
                            .any(|q| q.id == p.id && (q.v - p.v).abs() > 1e-6)
                    })
                    .count()
            })
            .sum();
        assert!(changes > 0, "a random fleet changes speed");
        assert_eq!(spd.len(), changes);
        let quiet = scenario_file(
            &sc,
            &track,
            &ExportOptions {
                speeds: false,
                ..Default::default()
            },
        );
        assert!(!quiet.contains(">SPD "));
    }
}
