//! The experiment's figures (PNG, plotters): the scenario map (the paper's Fig. 1), training
//! reward per combination with a band over seeds (Fig. 2), per-fleet curves of one
//! combination (Fig. 3), and mission-time distributions per fleet (fairness at a glance).

use std::path::Path;

use plotters::prelude::*;
use skysep_sim::Scenario;

use crate::plot::{
    COLORS, decimals, labelled_line, legend, moving_average, register_font, whole, with_legend_room,
};

/// A smoothed curve over seeds: mean with a min–max band.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    /// Legend name.
    pub name: String,
    /// Mean over seeds.
    pub mean: Vec<f64>,
    /// Lowest seed.
    pub lo: Vec<f64>,
    /// Highest seed.
    pub hi: Vec<f64>,
}

impl Band {
    /// Each seed's series smoothed by a `w`-episode trailing mean, then mean / min / max per
    /// episode (over the episodes every seed has).
    pub fn of(name: &str, per_seed: &[Vec<f64>], w: usize) -> Self {
        let smooth: Vec<Vec<f64>> = per_seed.iter().map(|s| moving_average(s, w)).collect();
        let n = smooth.iter().map(Vec::len).min().unwrap_or(0);
        let at = |i: usize| smooth.iter().map(move |s| s[i]);
        Self {
            name: name.to_string(),
            mean: (0..n)
                .map(|i| at(i).sum::<f64>() / smooth.len() as f64)
                .collect(),
            lo: (0..n)
                .map(|i| at(i).fold(f64::INFINITY, f64::min))
                .collect(),
            hi: (0..n)
                .map(|i| at(i).fold(f64::NEG_INFINITY, f64::max))
                .collect(),
        }
    }
}

/// One panel of bands.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Title.
    pub title: String,
    /// Curves.
    pub bands: Vec<Band>,
}

/// Panels side by side; x is the training episode.
pub fn bands(path: &Path, panels: &[Panel], width_per_panel: u32) -> anyhow::Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (width_per_panel * panels.len().max(1) as u32, 520))
        .into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (area, panel) in areas.iter().zip(panels) {
        let n = panel
            .bands
            .iter()
            .map(|b| b.mean.len())
            .max()
            .unwrap_or(1)
            .max(1) as f64;
        let all = || {
            panel
                .bands
                .iter()
                .flat_map(|b| b.lo.iter().chain(&b.hi))
                .copied()
        };
        let lo = all().fold(f64::INFINITY, f64::min);
        let hi = all().fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if lo.is_finite() && hi.is_finite() {
            let pad = ((hi - lo) * 0.05).max(1e-3);
            with_legend_room(lo - pad, hi, panel.bands.len())
        } else {
            (0.0, 1.0)
        };
        let y_fmt = decimals(hi - lo);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..n, lo..hi)?;
        chart
            .configure_mesh()
            .max_light_lines(1)
            .x_desc("training episode")
            .x_label_formatter(&whole)
            .y_label_formatter(&y_fmt)
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, b) in panel.bands.iter().enumerate() {
            let c = COLORS[k % COLORS.len()];
            let poly: Vec<(f64, f64)> =
                b.hi.iter()
                    .enumerate()
                    .map(|(i, &y)| (i as f64, y))
                    .chain(b.lo.iter().enumerate().rev().map(|(i, &y)| (i as f64, y)))
                    .collect();
            chart.draw_series(std::iter::once(Polygon::new(poly, c.mix(0.18).filled())))?;
            labelled_line(&mut chart, &b.mean, c, b.name.clone())?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight, 14)?;
    }
    root.present()?;
    Ok(())
}

/// The scenario map: routes coloured by fleet, waypoints, bottlenecks (ringed), and optional
/// overlays of points (e.g. where NMACs happened) per label.
pub fn map(
    sc: &Scenario,
    overlays: &[(String, Vec<(f64, f64)>)],
    path: &Path,
) -> anyhow::Result<()> {
    register_font();
    let pts = || sc.waypoints.iter().map(|w| (w.pos.x, w.pos.y));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in pts() {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if !(x0.is_finite() && y0.is_finite()) {
        anyhow::bail!("scenario has no waypoints");
    }
    // One scale on both axes, with a margin.
    let span = (x1 - x0).max(y1 - y0) * 1.12 + 1.0;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let root = BitMapBackend::new(path, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: routes, waypoints and bottlenecks (origin at {:.4}, {:.4})",
                sc.name, sc.geo.lat, sc.geo.lon
            ),
            ("sans-serif", 22),
        )
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(
            cx - span / 2.0..cx + span / 2.0,
            cy - span / 2.0..cy + span / 2.0,
        )?;
    chart
        .configure_mesh()
        .max_light_lines(1)
        .x_desc("east (m)")
        .y_desc("north (m)")
        .x_label_formatter(&whole)
        .y_label_formatter(&whole)
        .label_style(("sans-serif", 14))
        .draw()?;
    let nf = sc.fleets.len() as u32;
    for (f, fleet) in sc.fleets.iter().enumerate() {
        let c = COLORS[f % COLORS.len()];
        // Earlier fleets wider, so that legs several fleets share show every colour.
        let width = 3 + 4 * (nf - 1 - f as u32);
        for (k, &r) in fleet.routes.iter().enumerate() {
            let route = &sc.routes[r];
            let s = chart.draw_series(LineSeries::new(
                route.geom.points.iter().map(|p| (p.x, p.y)),
                c.stroke_width(width),
            ))?;
            if k == 0 {
                s.label(format!("company {} routes ({})", fleet.name, fleet.config))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(4))
                    });
            }
            if let Some(p) = route.geom.points.first() {
                chart.draw_series(std::iter::once(Text::new(
                    format!("route {}", route.name),
                    (p.x, p.y - span * 0.025),
                    ("sans-serif", 15).into_font().color(&c),
                )))?;
            }
        }
    }
    for b in &sc.bottlenecks {
        let w = &sc.waypoints[b.waypoint];
        chart.draw_series(std::iter::once(Circle::new(
            (w.pos.x, w.pos.y),
            22,
            RED.stroke_width(3),
        )))?;
        chart.draw_series(std::iter::once(Text::new(
            b.name.clone(),
            (w.pos.x + span * 0.02, w.pos.y - span * 0.035),
            ("sans-serif", 20).into_font().color(&RED),
        )))?;
    }
    for w in &sc.waypoints {
        chart.draw_series(std::iter::once(Circle::new(
            (w.pos.x, w.pos.y),
            5,
            BLACK.filled(),
        )))?;
        chart.draw_series(std::iter::once(Text::new(
            w.name.clone(),
            (w.pos.x + span * 0.01, w.pos.y + span * 0.02),
            ("sans-serif", 15),
        )))?;
    }
    let marks = [
        RGBColor(148, 103, 189),
        RGBColor(23, 190, 207),
        RGBColor(140, 86, 75),
    ];
    for (k, (label, points)) in overlays.iter().enumerate() {
        let c = marks[k % marks.len()];
        chart
            .draw_series(
                points
                    .iter()
                    .map(|&(x, y)| Cross::new((x, y), 3, c.stroke_width(1))),
            )?
            .label(format!("{label} ({} points)", points.len()))
            .legend(move |(x, y)| Cross::new((x + 9, y), 4, c.stroke_width(2)));
    }
    legend(&mut chart, SeriesLabelPosition::LowerLeft, 15)?;
    root.present()?;
    Ok(())
}

/// Quartiles (linear interpolation) of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] + (sorted[j] - sorted[i]) * frac
}

/// Named value series: one box each.
pub type Series = (String, Vec<f64>);

/// Box plots: per group (combination) one box per fleet of `values` (whiskers 5–95 %).
pub fn boxes(
    path: &Path,
    title: &str,
    y_desc: &str,
    groups: &[(String, Vec<Series>)],
) -> anyhow::Result<()> {
    register_font();
    let root =
        BitMapBackend::new(path, (260 * groups.len().max(1) as u32 + 120, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let all = || {
        groups
            .iter()
            .flat_map(|(_, f)| f.iter().flat_map(|(_, v)| v.iter()))
            .copied()
    };
    let lo = all().fold(f64::INFINITY, f64::min);
    let hi = all().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo * 0.95, hi * 1.05 + 1e-6)
    } else {
        (0.0, 1.0)
    };
    let n = groups.len().max(1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(60)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..n, lo..hi)?;
    let names: Vec<String> = groups.iter().map(|(g, _)| g.clone()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .max_light_lines(1)
        .x_labels(groups.len().max(1) * 2 + 1)
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            if (x.fract() - 0.5).abs() < 0.01 && i < names.len() {
                names[i].clone()
            } else {
                String::new()
            }
        })
        .y_desc(y_desc)
        .label_style(("sans-serif", 13))
        .draw()?;
    let mut legend_done = Vec::new();
    for (g, (_, fleets)) in groups.iter().enumerate() {
        let k = fleets.len().max(1) as f64;
        for (f, (fleet, values)) in fleets.iter().enumerate() {
            let mut v = values.clone();
            v.retain(|x| x.is_finite());
            if v.is_empty() {
                continue;
            }
            v.sort_by(f64::total_cmp);
            let c = COLORS[f % COLORS.len()];
            let w = 0.7 / k;
            let x0 = g as f64 + 0.15 + w * f as f64;
            let (x1, xm) = (x0 + w * 0.85, x0 + w * 0.425);
            let [p5, q1, med, q3, p95] = [0.05, 0.25, 0.5, 0.75, 0.95].map(|q| quantile(&v, q));
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x0, q1), (x1, q3)],
                c.mix(0.35).filled(),
            )))?;
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x0, q1), (x1, q3)],
                c.stroke_width(2),
            )))?;
            chart.draw_series([
                PathElement::new(vec![(x0, med), (x1, med)], BLACK.stroke_width(2)),
                PathElement::new(vec![(xm, q3), (xm, p95)], c.stroke_width(2)),
                PathElement::new(vec![(xm, q1), (xm, p5)], c.stroke_width(2)),
            ])?;
            if !legend_done.contains(fleet) {
                legend_done.push(fleet.clone());
                chart
                    .draw_series(std::iter::once(Rectangle::new([(x0, med), (x0, med)], c)))?
                    .label(format!("company {fleet}"))
                    .legend(move |(x, y)| {
                        Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.mix(0.5).filled())
                    });
            }
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft, 14)?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_is_mean_and_range_of_smoothed_seeds() {
        let b = Band::of("x", &[vec![0.0, 2.0, 4.0], vec![2.0, 4.0]], 1);
        assert_eq!(b.mean, vec![1.0, 3.0]);
        assert_eq!(b.lo, vec![0.0, 2.0]);
        assert_eq!(b.hi, vec![2.0, 4.0]);
    }

    #[test]
    fn quartiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert_eq!(quantile(&v, 0.25), 2.0);
        assert_eq!(quantile(&[1.0, 2.0], 0.5), 1.5);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn figures_are_written() {
        let dir = std::env::temp_dir().join(format!("skysep-fig-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sc = Scenario::frisco();
        map(
            &sc,
            &[("NMACs".into(), vec![(0.0, 0.0), (-3500.0, 0.0)])],
            &dir.join("map.png"),
        )
        .unwrap();
        let b = Band::of("a", &[vec![1.0; 10], vec![2.0; 10]], 3);
        bands(
            &dir.join("b.png"),
            &[Panel {
                title: "t".into(),
                bands: vec![b],
            }],
            500,
        )
        .unwrap();
        boxes(
            &dir.join("box.png"),
            "t",
            "min",
            &[(
                "g".into(),
                vec![("A".into(), vec![5.0, 6.0, 7.0]), ("B".into(), vec![])],
            )],
        )
        .unwrap();
        for f in ["map.png", "b.png", "box.png"] {
            let bytes = std::fs::read(dir.join(f)).unwrap();
            assert_eq!(&bytes[1..4], b"PNG", "{f}");
            assert!(bytes.len() > 5_000, "{f} is suspiciously small");
        }
        let _ = std::fs::remove_dir_all(dir);
    }
}
