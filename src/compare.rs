//! `volgrasp compare` and `volgrasp diff`: variants side by side, the params that differ
//! and each stage's headline numbers (what its kind declares in `Stage::HEADLINES`), read
//! from the cache without running anything.

use std::collections::BTreeMap;

use arrow_array::{Array, Float64Array, RecordBatch};
use arrow_cast::display::ArrayFormatter;

use crate::cache::{Cache, Manifest};
use crate::pipeline::{Plan, shown};
use crate::run;

/// What a row of the comparison is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RowKind {
    Param,
    Metric,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub kind: RowKind,
    /// `stage.param`, or `stage: key values… column` for a metric.
    pub name: String,
    /// One cell per variant; `None` where the variant has no such param or no result yet.
    pub values: Vec<Option<String>>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Comparison {
    pub variants: Vec<String>,
    pub rows: Vec<Row>,
}

/// One column of a comparison: per stage, its params and its result if any.
pub struct Column {
    pub label: String,
    stages: Vec<ColumnStage>,
}

struct ColumnStage {
    name: String,
    params: serde_json::Value,
    headlines: &'static [volgrasp_api::Headline],
    result: Option<Manifest>,
}

impl Column {
    /// A variant as the file says now, with the results the cache holds for it.
    pub fn current(plan: &Plan, cache: &Cache) -> Column {
        let (_, manifests) = run::inspect(plan, cache);
        Column {
            label: plan.display_name(),
            stages: (plan.stages.iter().zip(manifests))
                .map(|(s, result)| ColumnStage {
                    name: s.name.clone(),
                    params: s.params.clone(),
                    headlines: s.stage.headlines(),
                    result,
                })
                .collect(),
        }
    }

    /// A variant as it last ran: the params and results its run record names, whatever
    /// the file says since. `None` before its first run.
    pub fn recorded(plan: &Plan, cache: &Cache) -> Option<Column> {
        let record = cache.read_run(
            &plan.pipeline,
            &run::record_file(plan),
            plan.variant_label(),
        )?;
        let stages = (plan.stages.iter())
            .filter_map(|s| {
                let (_, key) = record.stages.iter().find(|(name, _)| *name == s.name)?;
                let manifest = cache.manifest(key)?;
                Some(ColumnStage {
                    name: s.name.clone(),
                    params: manifest.params.clone(),
                    headlines: s.stage.headlines(),
                    result: cache.outputs_present(&manifest).then_some(manifest),
                })
            })
            .collect();
        Some(Column {
            label: format!("{} (last run)", plan.display_name()),
            stages,
        })
    }
}

/// The params that differ between `plans` and every headline number of each.
pub fn compare(plans: &[Plan], cache: &Cache) -> Comparison {
    let columns: Vec<Column> = plans.iter().map(|p| Column::current(p, cache)).collect();
    compare_columns(&columns, cache)
}

/// The params that differ between `columns` and every headline number of each.
pub fn compare_columns(columns: &[Column], cache: &Cache) -> Comparison {
    let variants = columns.iter().map(|c| c.label.clone()).collect();
    let mut rows = param_rows(columns);
    let mut metrics: Vec<(String, BTreeMap<usize, String>)> = Vec::new();
    for (index, column) in columns.iter().enumerate() {
        for (name, value) in headline_numbers(column, cache) {
            match metrics.iter_mut().find(|(n, _)| *n == name) {
                Some((_, cells)) => {
                    cells.insert(index, value);
                }
                None => metrics.push((name, BTreeMap::from([(index, value)]))),
            }
        }
    }
    rows.extend(metrics.into_iter().map(|(name, mut cells)| Row {
        kind: RowKind::Metric,
        name,
        values: (0..columns.len()).map(|c| cells.remove(&c)).collect(),
    }));
    Comparison { variants, rows }
}

impl Comparison {
    /// Only the rows whose cells are not all the same (for `diff`).
    pub fn differences(mut self) -> Comparison {
        self.rows
            .retain(|r| r.values.iter().any(|v| *v != r.values[0]));
        self
    }

    pub fn render(&self, format: Format) -> String {
        let header: Vec<String> = std::iter::once("".to_string())
            .chain(self.variants.iter().cloned())
            .collect();
        let cells = |r: &Row| -> Vec<String> {
            std::iter::once(r.name.clone())
                .chain(
                    r.values
                        .iter()
                        .map(|v| v.clone().unwrap_or_else(|| "—".into())),
                )
                .collect()
        };
        match format {
            Format::Json => serde_json::to_string_pretty(self).expect("a comparison serializes"),
            Format::Csv => {
                let mut rows = vec![
                    ["kind", "name"]
                        .iter()
                        .map(|s| s.to_string())
                        .chain(self.variants.iter().cloned())
                        .collect(),
                ];
                for r in &self.rows {
                    let kind = match r.kind {
                        RowKind::Param => "param",
                        RowKind::Metric => "metric",
                    };
                    let mut c = vec![kind.to_string()];
                    c.extend(
                        cells(r)
                            .into_iter()
                            .map(|v| if v == "—" { String::new() } else { v }),
                    );
                    rows.push(c);
                }
                crate::tables::csv(&rows)
            }
            Format::Md => crate::tables::markdown(
                &std::iter::once(header)
                    .chain(self.rows.iter().map(cells))
                    .collect::<Vec<_>>(),
            ),
            Format::Text => {
                let table: Vec<Vec<String>> = std::iter::once(header)
                    .chain(self.rows.iter().map(cells))
                    .collect();
                // Params first, then a blank line, then the metrics.
                let first_metric = self.rows.iter().position(|r| r.kind == RowKind::Metric);
                let mut out = String::new();
                for (i, line) in volgrasp_api::aligned(&table).iter().enumerate() {
                    if i > 1 && first_metric == Some(i - 1) {
                        out += "\n";
                    }
                    out += line;
                    out += "\n";
                }
                out
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Text,
    Csv,
    Json,
    Md,
}

/// `stage.param` rows where the columns' params are not all equal.
fn param_rows(columns: &[Column]) -> Vec<Row> {
    let mut names: Vec<String> = Vec::new();
    let mut cells: BTreeMap<String, Vec<Option<String>>> = BTreeMap::new();
    for (index, column) in columns.iter().enumerate() {
        for stage in &column.stages {
            for (param, value) in stage.params.as_object().into_iter().flatten() {
                let name = format!("{}.{param}", stage.name);
                if !cells.contains_key(&name) {
                    names.push(name.clone());
                }
                cells
                    .entry(name)
                    .or_insert_with(|| vec![None; columns.len()])[index] = Some(shown(value));
            }
        }
    }
    names
        .into_iter()
        .filter_map(|name| {
            let values = cells.remove(&name)?;
            values.iter().any(|v| *v != values[0]).then_some(Row {
                kind: RowKind::Param,
                name,
                values,
            })
        })
        .collect()
}

/// (row name, value) of every headline number of the column's stages with results.
fn headline_numbers(column: &Column, cache: &Cache) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for stage in &column.stages {
        let Some(manifest) = &stage.result else {
            continue;
        };
        for h in stage.headlines {
            let Some(table) = manifest
                .outputs
                .get(h.output)
                .and_then(|a| cache.read_artifact(&a.hash).ok())
            else {
                continue;
            };
            for (key, value) in numbers(&table, h) {
                out.push((format!("{}: {key} {}", stage.name, h.value), value));
            }
        }
    }
    out
}

/// The headline's (key, value) pairs in `table`; nothing if a column is missing.
fn numbers(table: &RecordBatch, h: &volgrasp_api::Headline) -> Vec<(String, String)> {
    let text = |name: &str| -> Option<Vec<String>> {
        let column = table.column_by_name(name)?;
        let formatter = ArrayFormatter::try_new(column.as_ref(), &Default::default()).ok()?;
        Some(
            (0..column.len())
                .map(|r| formatter.value(r).to_string())
                .collect(),
        )
    };
    let Some(values) = table
        .column_by_name(h.value)
        .and_then(|c| c.as_any().downcast_ref::<Float64Array>())
    else {
        return Vec::new();
    };
    let (Some(only), Some(by)) = (
        h.only
            .iter()
            .map(|(c, v)| text(c).map(|col| (col, *v)))
            .collect::<Option<Vec<_>>>(),
        h.by.iter().map(|c| text(c)).collect::<Option<Vec<_>>>(),
    ) else {
        return Vec::new();
    };
    (0..table.num_rows())
        .filter(|&r| only.iter().all(|(col, v)| col[r] == *v))
        .map(|r| {
            let key: Vec<&str> = by.iter().map(|col| col[r].as_str()).collect();
            let v = values.value(r);
            (
                key.join(" "),
                if v.is_nan() {
                    "—".into()
                } else {
                    format!("{v:.3}")
                },
            )
        })
        .collect()
}
