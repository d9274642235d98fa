//! The stage graph as SVG: stages in columns by depth (inputs to the left), each box
//! coloured by whether its results are fresh.

use plotters::prelude::*;

use crate::pipeline::Plan;
use crate::run::Report;

const BOX_W: i32 = 168;
const BOX_H: i32 = 38;
const COLUMN: i32 = 212;
const ROW: i32 = 50;
const MARGIN: i32 = 16;

/// Each stage's column (its longest path from a source) and row within the column, the
/// rows ordered by the mean row of the stage's inputs so that edges cross less.
fn layout(plan: &Plan) -> Vec<(i32, i32)> {
    let mut column = vec![0i32; plan.stages.len()];
    // Stages come in dependency order, so inputs are placed first.
    for (i, s) in plan.stages.iter().enumerate() {
        column[i] = s
            .inputs
            .iter()
            .map(|(_, from, _)| column[*from] + 1)
            .max()
            .unwrap_or(0);
    }
    let mut row = vec![0i32; plan.stages.len()];
    let columns = column.iter().copied().max().map_or(0, |c| c + 1);
    for c in 0..columns {
        let mut members: Vec<(f64, usize)> = (0..plan.stages.len())
            .filter(|&i| column[i] == c)
            .map(|i| {
                let parents: Vec<f64> = plan.stages[i]
                    .inputs
                    .iter()
                    .map(|(_, from, _)| row[*from] as f64)
                    .collect();
                let at = if parents.is_empty() {
                    i as f64
                } else {
                    parents.iter().sum::<f64>() / parents.len() as f64
                };
                (at, i)
            })
            .collect();
        members.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (r, (_, i)) in members.into_iter().enumerate() {
            row[i] = r as i32;
        }
    }
    column.into_iter().zip(row).collect()
}

pub fn svg(plan: &Plan, status: &Report) -> String {
    let places = layout(plan);
    let columns = places.iter().map(|p| p.0).max().map_or(1, |c| c + 1);
    let rows = places.iter().map(|p| p.1).max().map_or(1, |r| r + 1);
    let width = (2 * MARGIN + (columns - 1) * COLUMN + BOX_W) as u32;
    let height = (2 * MARGIN + (rows - 1) * ROW + BOX_H) as u32;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (width, height)).into_drawing_area();
        let corner = |i: usize| {
            let (c, r) = places[i];
            (MARGIN + c * COLUMN, MARGIN + r * ROW)
        };
        // Drawing into a String cannot fail; the results are ignored for that reason.
        let _ = root.fill(&WHITE);
        for (i, s) in plan.stages.iter().enumerate() {
            let (x, y) = corner(i);
            for (_, from, _) in &s.inputs {
                let (fx, fy) = corner(*from);
                let _ = root.draw(&PathElement::new(
                    vec![(fx + BOX_W, fy + BOX_H / 2), (x, y + BOX_H / 2)],
                    RGBColor(120, 120, 120).stroke_width(1),
                ));
            }
        }
        for (i, s) in plan.stages.iter().enumerate() {
            let (x, y) = corner(i);
            let fresh = status.stages.get(i).is_some_and(|l| l.state.has_results());
            let fill = if fresh {
                RGBColor(214, 238, 222)
            } else {
                RGBColor(238, 238, 238)
            };
            let _ = root.draw(&Rectangle::new(
                [(x, y), (x + BOX_W, y + BOX_H)],
                fill.filled(),
            ));
            let _ = root.draw(&Rectangle::new(
                [(x, y), (x + BOX_W, y + BOX_H)],
                RGBColor(90, 90, 90).stroke_width(1),
            ));
            let _ = root.draw(&Text::new(
                clip(&s.name, 24),
                (x + 6, y + 4),
                ("sans-serif", 13).into_font().color(&BLACK),
            ));
            let _ = root.draw(&Text::new(
                clip(&s.kind, 26),
                (x + 6, y + 21),
                ("sans-serif", 11).into_font().color(&RGBColor(80, 80, 80)),
            ));
        }
        let _ = root.present();
    }
    out
}

fn clip(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}
