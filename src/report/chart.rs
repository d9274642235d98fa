//! A stage's [`Chart`] as SVG, drawn with plotters.

use plotters::prelude::*;
use volgrasp_api::report::{Chart, ChartStyle, Series};

const WIDTH: u32 = 900;
/// The legend's column, right of the plot, so that it never hides data.
const LEGEND: u32 = 200;
const HEIGHT: u32 = 420;

/// A colour per series, the same in every chart for the same series position.
fn colour(i: usize) -> RGBColor {
    // Okabe and Ito's palette: told apart by people with any colour vision.
    const COLOURS: [(u8, u8, u8); 8] = [
        (0, 114, 178),
        (230, 159, 0),
        (0, 158, 115),
        (204, 121, 167),
        (86, 180, 233),
        (213, 94, 0),
        (240, 228, 66),
        (0, 0, 0),
    ];
    let (r, g, b) = COLOURS[i % COLOURS.len()];
    RGBColor(r, g, b)
}

/// The chart as a standalone SVG document.
pub fn svg(chart: &Chart) -> Result<String, String> {
    let mut out = String::new();
    draw(chart, &mut out).map_err(|e| format!("drawing chart `{}`: {e}", chart.title))?;
    Ok(out)
}

fn y_range(chart: &Chart) -> (f64, f64) {
    if let Some(range) = chart.y_range {
        return range;
    }
    let values = chart.series.iter().flat_map(|s| {
        s.points.iter().flat_map(|p| {
            let (low, high) = p.interval.unwrap_or((p.y, p.y));
            [p.y, low, high]
        })
    });
    let (low, high) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !low.is_finite() {
        return (0.0, 1.0);
    }
    let low = if chart.style == ChartStyle::Bars {
        low.min(0.0)
    } else {
        low
    };
    let pad = ((high - low) * 0.08).max(1e-6);
    (low - pad, high + pad)
}

fn draw(chart: &Chart, out: &mut String) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::with_string(out, (WIDTH, HEIGHT)).into_drawing_area();
    root.fill(&WHITE)?;
    let (plot, legend) = root.split_horizontally(WIDTH - LEGEND);
    let (y0, y1) = y_range(chart);
    let categories = categories(&chart.series);
    let (x0, x1) = match chart.style {
        ChartStyle::Bars => (0.0, categories.len().max(1) as f64),
        ChartStyle::Lines => {
            let xs = chart
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.x));
            let (a, b) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                (a.min(x), b.max(x))
            });
            if !a.is_finite() {
                (0.0, 1.0)
            } else if a == b {
                (a - 0.5, b + 0.5)
            } else {
                let pad = (b - a) * 0.03;
                (a - pad, b + pad)
            }
        }
    };
    let mut ctx = ChartBuilder::on(&plot)
        .caption(&chart.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(if chart.style == ChartStyle::Bars {
            56
        } else {
            40
        })
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    let bars = chart.style == ChartStyle::Bars;
    // Views, epochs and updates are counts: no tick at 1.5 of them.
    let whole = chart
        .series
        .iter()
        .flat_map(|s| &s.points)
        .all(|p| p.x.fract() == 0.0);
    let x_tick = |x: &f64| {
        if whole && x.fract() != 0.0 {
            String::new()
        } else {
            format!("{x}")
        }
    };
    ctx.configure_mesh()
        .x_desc(&chart.x_label)
        .y_desc(&chart.y_label)
        .disable_x_mesh()
        .x_labels(if bars { 0 } else { 10 })
        .x_label_formatter(&x_tick)
        .draw()?;

    let measured: Vec<(usize, &Series)> = chart
        .series
        .iter()
        .filter(|s| !s.reference)
        .enumerate()
        .collect();
    let references = chart.series.iter().filter(|s| s.reference);
    match chart.style {
        ChartStyle::Lines => {
            for &(i, s) in &measured {
                let c = colour(i);
                let points: Vec<(f64, f64)> = finite(s).map(|p| (p.x, p.y)).collect();
                ctx.draw_series(LineSeries::new(points.clone(), c.stroke_width(2)))?;
                ctx.draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
                for p in finite(s) {
                    if let Some((low, high)) = p.interval {
                        ctx.draw_series(error_bar(p.x, low, high, (x1 - x0) * 0.008, c))?;
                    }
                }
            }
            for s in references {
                let points: Vec<(f64, f64)> = finite(s).map(|p| (p.x, p.y)).collect();
                ctx.draw_series(DashedLineSeries::new(points, 6, 4, BLACK.stroke_width(1)))?;
            }
        }
        ChartStyle::Bars => {
            let group = 0.8 / measured.len().max(1) as f64;
            for &(i, s) in &measured {
                let c = colour(i);
                let at = |p: &volgrasp_api::report::Point| {
                    let k = categories
                        .iter()
                        .position(|c| *c == p.category)
                        .unwrap_or(0);
                    k as f64 + 0.1 + group * i as f64
                };
                let base = y0.max(0.0).min(y1);
                ctx.draw_series(finite(s).map(|p| {
                    let left = at(p);
                    Rectangle::new([(left, base), (left + group * 0.9, p.y)], c.filled())
                }))?;
                for p in finite(s) {
                    if let Some((low, high)) = p.interval {
                        let middle = at(p) + group * 0.45;
                        ctx.draw_series(error_bar(middle, low, high, group * 0.2, BLACK))?;
                    }
                }
            }
            for s in references {
                // A published value: a dashed line across its whole group.
                for p in finite(s) {
                    let k = categories
                        .iter()
                        .position(|c| *c == p.category)
                        .unwrap_or(0) as f64;
                    ctx.draw_series(DashedLineSeries::new(
                        [(k + 0.05, p.y), (k + 0.95, p.y)],
                        5,
                        3,
                        BLACK.stroke_width(2),
                    ))?;
                }
            }
            // Category names under their groups, in the label area below the plot.
            for (k, name) in categories.iter().enumerate() {
                let (px, py) = ctx.backend_coord(&(k as f64 + 0.5, y0));
                root.draw(&Text::new(
                    name.clone(),
                    (px - (name.len() as i32 * 7) / 2, py + 8),
                    ("sans-serif", 13),
                ))?;
            }
        }
    }
    // The legend: a swatch and a name per series, measured ones first.
    let mut row = 0;
    for (i, s) in &measured {
        let y = 48 + 20 * row;
        legend.draw(&Rectangle::new(
            [(8, y - 5), (22, y + 5)],
            colour(*i).filled(),
        ))?;
        legend.draw(&Text::new(s.name.clone(), (30, y - 7), ("sans-serif", 13)))?;
        row += 1;
    }
    for s in chart.series.iter().filter(|s| s.reference) {
        let y = 48 + 20 * row;
        legend.draw(&PathElement::new(
            vec![(6, y), (24, y)],
            BLACK.stroke_width(2),
        ))?;
        legend.draw(&Text::new(s.name.clone(), (30, y - 7), ("sans-serif", 13)))?;
        row += 1;
    }
    root.present()?;
    Ok(())
}

fn finite(s: &Series) -> impl Iterator<Item = &volgrasp_api::report::Point> {
    s.points.iter().filter(|p| p.y.is_finite())
}

/// The bar groups, in the order the series first name them.
fn categories(series: &[Series]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for p in series.iter().flat_map(|s| &s.points) {
        if !out.contains(&p.category) {
            out.push(p.category.clone());
        }
    }
    out
}

fn error_bar(x: f64, low: f64, high: f64, cap: f64, c: RGBColor) -> Vec<PathElement<(f64, f64)>> {
    let style = c.stroke_width(1);
    vec![
        PathElement::new(vec![(x, low), (x, high)], style),
        PathElement::new(vec![(x - cap, low), (x + cap, low)], style),
        PathElement::new(vec![(x - cap, high), (x + cap, high)], style),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use volgrasp_api::report::Point;

    #[test]
    fn every_series_is_drawn_and_named() {
        let chart = Chart {
            title: "IoU by views".into(),
            x_label: "views".into(),
            y_label: "IoU %".into(),
            style: ChartStyle::Lines,
            series: vec![
                Series::new(
                    "rgan",
                    vec![
                        Point::at(1.0, 40.0).within(35.0, 45.0),
                        Point::at(5.0, 60.0),
                    ],
                ),
                Series::reference("paper", vec![Point::at(1.0, 50.0), Point::at(5.0, 79.0)]),
            ],
            y_range: None,
        };
        let svg = svg(&chart).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..40]);
        for text in ["IoU by views", "rgan", "paper", "views"] {
            assert!(svg.contains(text), "{text}");
        }
        assert!(svg.matches("<circle").count() >= 2);
    }

    #[test]
    fn bars_name_their_groups() {
        let chart = Chart {
            title: "success".into(),
            x_label: "task".into(),
            y_label: "%".into(),
            style: ChartStyle::Bars,
            series: vec![Series::new(
                "truth",
                vec![
                    Point::bar("lift", 50.0).within(40.0, 60.0),
                    Point::bar("press", 0.0),
                ],
            )],
            y_range: Some((0.0, 100.0)),
        };
        let svg = svg(&chart).unwrap();
        assert!(svg.contains("lift") && svg.contains("press"));
        assert!(svg.matches("<rect").count() >= 3, "background, bars");
    }
}
