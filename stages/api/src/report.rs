//! What a stage shows in `volgrasp report`: charts and pictures as plain data, drawn by the
//! engine. A stage knows what its tables mean; the engine knows how to draw and where to
//! write.

use arrow_array::{Array, Float64Array, RecordBatch, StringArray, UInt32Array};

use crate::{Inputs, StageError, column};

/// A cached stage's results as its report reads them: each table is read only when asked
/// for, since some (depth scans, input grids) are large.
pub struct Results<'a> {
    pub output: &'a dyn Fn(&str) -> Result<RecordBatch, StageError>,
    pub inputs: &'a dyn Fn() -> Result<Inputs, StageError>,
}

impl Results<'_> {
    /// The stage's output `name`.
    pub fn output(&self, name: &str) -> Result<RecordBatch, StageError> {
        (self.output)(name)
    }

    /// Every input table of the stage, as its `run` was given them.
    pub fn inputs(&self) -> Result<Inputs, StageError> {
        (self.inputs)()
    }
}

/// A chart of one or more series over a shared x axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub style: ChartStyle,
    pub series: Vec<Series>,
    /// The y range to draw; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChartStyle {
    /// Points joined by lines, over a numeric x (`Point::x`).
    Lines,
    /// Grouped bars over named x categories (`Point::category`), one bar per series.
    Bars,
}

/// One named series: a line, or one bar of each group.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<Point>,
    /// Drawn thin and dashed: a published result to compare against, not a measurement.
    pub reference: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub x: f64,
    /// The group of a bar chart (empty for lines).
    pub category: String,
    pub y: f64,
    /// An interval drawn as an error bar (low, high).
    pub interval: Option<(f64, f64)>,
}

impl Point {
    pub fn at(x: f64, y: f64) -> Self {
        Point {
            x,
            category: String::new(),
            y,
            interval: None,
        }
    }

    pub fn bar(category: &str, y: f64) -> Self {
        Point {
            x: 0.0,
            category: category.to_string(),
            y,
            interval: None,
        }
    }

    pub fn within(mut self, low: f64, high: f64) -> Self {
        self.interval = Some((low, high));
        self
    }
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<Point>) -> Self {
        Series {
            name: name.into(),
            points,
            reference: false,
        }
    }

    pub fn reference(name: impl Into<String>, points: Vec<Point>) -> Self {
        Series {
            reference: true,
            ..Series::new(name, points)
        }
    }
}

/// A rendered image (RGB, 8 bits per channel, row-major from the top left) with a caption.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    pub caption: String,
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// Pictures shown side by side under a title, e.g. one object's truth and its
/// reconstructions.
#[derive(Debug, Clone, PartialEq)]
pub struct PictureRow {
    pub title: String,
    pub pictures: Vec<Picture>,
}

/// Everything one stage contributes to the report.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Exhibits {
    pub charts: Vec<Chart>,
    pub pictures: Vec<PictureRow>,
}

impl Exhibits {
    pub fn is_empty(&self) -> bool {
        self.charts.is_empty() && self.pictures.is_empty()
    }
}

/// The mean of `values` with its 95 % interval (normal approximation, 1.96 standard
/// errors); NaN values are left out. `None` when no value is left.
pub fn mean_interval(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64, f64)> {
    let values: Vec<f64> = values.into_iter().filter(|v| !v.is_nan()).collect();
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() == 1 {
        return Some((mean, mean, mean));
    }
    let variance = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let half = 1.96 * (variance / n).sqrt();
    Some((mean, mean - half, mean + half))
}

/// The numeric column `name` (unsigned integers or floats) as `f64`.
pub fn numbers(table: &RecordBatch, name: &str) -> Result<Vec<f64>, StageError> {
    let any = table
        .column_by_name(name)
        .ok_or_else(|| StageError::msg(format!("table has no column `{name}`")))?
        .as_any();
    if let Some(a) = any.downcast_ref::<UInt32Array>() {
        return Ok(a.values().iter().map(|&v| v as f64).collect());
    }
    Ok(column::<Float64Array>(table, name)?.values().to_vec())
}

/// One line per `(column, series name)`: that column, times `scale`, against `x`.
pub fn columns_against(
    table: &RecordBatch,
    x: &str,
    ys: &[(&str, &str)],
    scale: f64,
) -> Result<Vec<Series>, StageError> {
    let xs = numbers(table, x)?;
    ys.iter()
        .map(|(y, name)| {
            let values = numbers(table, y)?;
            let points = xs
                .iter()
                .zip(values)
                .map(|(&x, y)| Point::at(x, scale * y))
                .collect();
            Ok(Series::new(*name, points))
        })
        .collect()
}

/// One line per value of the text column `by`: `y`, times `scale`, against `x`.
pub fn lines_by(
    table: &RecordBatch,
    x: &str,
    y: &str,
    by: &str,
    scale: f64,
) -> Result<Vec<Series>, StageError> {
    let (xs, ys) = (numbers(table, x)?, numbers(table, y)?);
    let names = column::<StringArray>(table, by)?;
    let mut out: Vec<Series> = Vec::new();
    for r in 0..table.num_rows() {
        let point = Point::at(xs[r], scale * ys[r]);
        match out.iter_mut().find(|s| s.name == names.value(r)) {
            Some(s) => s.points.push(point),
            None => out.push(Series::new(names.value(r), vec![point])),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_grouped_by_their_name_column() {
        let table = crate::TableBuilder::new()
            .column("update", UInt32Array::from(vec![1, 2, 1]))
            .column("success", Float64Array::from(vec![0.5, 0.75, 0.25]))
            .column("task", StringArray::from(vec!["lift", "lift", "press"]))
            .build()
            .unwrap();
        let lines = lines_by(&table, "update", "success", "task", 100.0).unwrap();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0].name, "lift");
        assert_eq!(lines[0].points[1], Point::at(2.0, 75.0));
        assert_eq!(lines[1].points, vec![Point::at(1.0, 25.0)]);
        let columns = columns_against(&table, "update", &[("success", "s")], 1.0).unwrap();
        assert_eq!(columns[0].points.len(), 3);
        assert!(numbers(&table, "task").is_err());
    }

    #[test]
    fn the_interval_leaves_out_nan_and_widens_with_spread() {
        assert_eq!(mean_interval([f64::NAN]), None);
        assert_eq!(mean_interval([0.5, f64::NAN]), Some((0.5, 0.5, 0.5)));
        let (mean, low, high) = mean_interval([0.0, 1.0, 0.0, 1.0]).unwrap();
        assert_eq!(mean, 0.5);
        assert!((high - mean - 1.96 * (1.0f64 / 3.0 / 4.0).sqrt()).abs() < 1e-12);
        assert!((mean - low - (high - mean)).abs() < 1e-12);
    }
}
