//! PNG figures (plotters; the font ships in the binary, so no system fonts are needed).

use std::path::Path;
use std::sync::Once;

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use skysep_sim::Scenario;
use skysep_sim::metrics::EpisodeRecord;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
/// The figures' series colours (matplotlib's first eight), in fleet or policy order.
pub const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Registers the bundled font as plotters' sans-serif (once per process).
pub fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// The plain 2-D chart every figure draws on.
pub type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A series `ys` over its index as a solid line with a legend entry.
pub fn labelled_line<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    ys: &[f64],
    color: RGBColor,
    label: String,
) -> anyhow::Result<()> {
    chart
        .draw_series(LineSeries::new(
            ys.iter().enumerate().map(|(i, &y)| (i as f64, y)),
            color.stroke_width(3),
        ))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    Ok(())
}

/// The legend box at `pos`.
pub fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    pos: SeriesLabelPosition,
    font: u32,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(pos)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", font))
        .draw()?;
    Ok(())
}

/// The y range of a panel whose legend (`entries` lines, top corner) sits above the data:
/// `lo..hi` with headroom for it, so that no legend covers a curve.
pub fn with_legend_room(lo: f64, hi: f64, entries: usize) -> (f64, f64) {
    let span = (hi - lo).max(1e-3);
    (lo, hi + span * (0.06 + 0.075 * entries as f64))
}

/// Tick labels of a count (arrivals, NMACs, episodes): whole numbers.
pub fn whole(v: &f64) -> String {
    format!("{v:.0}")
}

/// Tick labels of a continuous value: as few decimals as its span needs.
pub fn decimals(span: f64) -> impl Fn(&f64) -> String {
    let d = if span >= 20.0 {
        0
    } else if span >= 2.0 {
        1
    } else {
        2
    };
    move |v: &f64| format!("{v:.d$}")
}

/// Trailing mean over `w` points.
pub fn moving_average(xs: &[f64], w: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(xs.len());
    let mut acc = 0.0;
    for (i, x) in xs.iter().enumerate() {
        acc += x;
        if i >= w {
            acc -= xs[i - w];
        }
        out.push(acc / (i + 1).min(w) as f64);
    }
    out
}

/// Three panels: per-fleet return per aircraft, successes, and NMAC losses per episode
/// (faint: raw; solid: 50-episode moving average), with the validation checks (greedy, on
/// validation episodes) as dots on the last two and the selected one ringed.
pub fn learning_curve(
    sc: &Scenario,
    records: &[EpisodeRecord],
    validation: &[crate::validation::Point],
    path: &Path,
) -> anyhow::Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1500, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 3));
    let n = records.len() as f64;
    type Getter = fn(&skysep_sim::metrics::FleetEpisode) -> f64;
    let series: [(&str, Getter); 3] = [
        ("return per aircraft", |f| {
            f.reward_sum / f.aircraft.max(1) as f64
        }),
        ("successes per fleet", |f| f.successes as f64),
        ("aircraft lost to NMACs", |f| f.nmac_losses as f64),
    ];
    for (k, (panel, (title, get))) in panels.iter().zip(series).enumerate() {
        let per_fleet: Vec<Vec<f64>> = (0..sc.fleets.len())
            .map(|f| records.iter().map(|r| get(&r.fleets[f])).collect())
            .collect();
        let lo = per_fleet
            .iter()
            .flatten()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .min(0.0);
        let hi = per_fleet
            .iter()
            .flatten()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .max(lo + 1e-3);
        let entries = sc.fleets.len() + usize::from(k > 0 && !validation.is_empty());
        let (lo, hi) = with_legend_room(lo, hi, entries);
        let mut chart = ChartBuilder::on(panel)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..n.max(1.0), lo..hi)?;
        let counts = k > 0;
        let y_fmt = decimals(hi - lo);
        chart
            .configure_mesh()
            .max_light_lines(1)
            .x_desc("training episode")
            .x_label_formatter(&whole)
            .y_label_formatter(&|v| if counts { whole(v) } else { y_fmt(v) })
            .label_style(("sans-serif", 14))
            .draw()?;
        for (f, ys) in per_fleet.iter().enumerate() {
            let c = COLORS[f % COLORS.len()];
            chart.draw_series(LineSeries::new(
                ys.iter().enumerate().map(|(i, &y)| (i as f64, y)),
                c.mix(0.12),
            ))?;
            let name = format!(
                "{} (50-episode mean; faint: each episode)",
                sc.fleets[f].name
            );
            labelled_line(&mut chart, &moving_average(ys, 50), c, name)?;
        }
        if k > 0 && !validation.is_empty() {
            let selected = validation.iter().rposition(|p| p.best);
            for f in 0..sc.fleets.len() {
                let c = COLORS[f % COLORS.len()];
                let dots: Vec<(f64, f64)> = validation
                    .iter()
                    .filter_map(|p| {
                        let v = if k == 1 {
                            p.fleet_successes.get(f)
                        } else {
                            p.fleet_nmac_losses.get(f)
                        };
                        v.map(|&v| (p.episode as f64, v))
                    })
                    .collect();
                let s = chart.draw_series(
                    dots.iter()
                        .map(|&p| Circle::new(p, 5, c.filled().stroke_width(1))),
                )?;
                if f == 0 {
                    s.label("validation check (greedy); ringed: selected")
                        .legend(|(x, y)| Circle::new((x + 9, y), 5, BLACK.filled()));
                }
                if let Some(i) = selected
                    && let Some(&p) = dots.get(i)
                {
                    chart.draw_series(std::iter::once(Circle::new(
                        p,
                        10,
                        BLACK.stroke_width(2),
                    )))?;
                }
            }
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight, 14)?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_is_trailing() {
        assert_eq!(
            moving_average(&[1.0, 3.0, 5.0, 7.0], 2),
            vec![1.0, 2.0, 4.0, 6.0]
        );
    }
}
