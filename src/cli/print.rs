//! What the commands print: run and status tables, the DAG, table previews, CSV and
//! JSON rows.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{Array, RecordBatch};

use super::flags::DagFormat;
use crate::cache::Cache;
use crate::output::{out, outln};
use crate::pipeline::Plan;
use crate::run::{Report, State};

/// `status`, or `run --dry-run`, which also adds up what would run.
pub(super) fn print_status(report: &Report, json: bool, cache: &Path, dry_run: bool) {
    if json {
        let text = serde_json::to_string_pretty(report).expect("reports serialize");
        outln!("{text}");
        return;
    }
    print_report(report, None);
    if dry_run {
        let stale: Vec<_> = report
            .stages
            .iter()
            .filter(|s| s.state == State::Stale)
            .collect();
        outln!(
            "would run {} of {} stages (about {:.0} s, from their last runs)",
            stale.len(),
            report.stages.len(),
            stale.iter().map(|s| s.seconds).sum::<f64>()
        );
    }
    outln!("(cache {})", cache.display());
}

/// The report as JSON, each stage with results naming its output files (`outputs`:
/// output name → Arrow file), so scripts need not parse `show`.
pub(super) fn with_output_paths(report: &Report, cache: &Cache) -> serde_json::Value {
    let mut json = serde_json::to_value(report).expect("reports serialize");
    let stages = json["stages"].as_array_mut().expect("a report has stages");
    for (line, stage) in report.stages.iter().zip(stages) {
        let Some(manifest) = line.key.as_deref().and_then(|k| cache.manifest(k)) else {
            continue;
        };
        let outputs: serde_json::Map<String, serde_json::Value> = manifest
            .outputs
            .iter()
            .map(|(name, a)| {
                let path = cache.artifact_path(&a.hash).display().to_string();
                (name.clone(), path.into())
            })
            .collect();
        stage["outputs"] = outputs.into();
    }
    json
}

/// Prints the run table in one write: a no-op rerun's cost is mostly system calls.
pub(super) fn print_report(report: &Report, wall: Option<f64>) {
    out!("{}", render_report(report, wall));
}

/// The line after a run's table: where its results are.
pub(super) fn print_results_hint(pipeline: &Path, cache: &Path) {
    outln!(
        "\nresults: `volgrasp show {} STAGE` prints a stage's output; files under {}",
        pipeline.display(),
        cache.display()
    );
}

fn render_report(report: &Report, wall: Option<f64>) -> String {
    use std::fmt::Write;
    let mut text = String::new();
    let width = report
        .stages
        .iter()
        .map(|s| s.name.len())
        .max()
        .unwrap_or(5)
        .max(5);
    let kind_width = report
        .stages
        .iter()
        .map(|s| s.kind.len())
        .max()
        .unwrap_or(4)
        .max(4);
    let _ = writeln!(text, "{} / {}", report.pipeline, report.variant);
    let _ = writeln!(
        text,
        "  {:width$}  {:kind_width$}  {:8}  {:>8}  {:8}  reasons",
        "stage", "kind", "state", "seconds", "key"
    );
    for s in &report.stages {
        let key = s.key.as_deref().map_or("-", |k| &k[..8]);
        let _ = writeln!(
            text,
            "  {:width$}  {:kind_width$}  {:8}  {:>8.2}  {:8}  {}",
            s.name,
            s.kind,
            s.state,
            s.seconds,
            key,
            s.reasons.join("; ")
        );
    }
    let count = |state: State| report.stages.iter().filter(|s| s.state == state).count();
    let (executed, cached, remote) = (
        count(State::Executed),
        count(State::Cached),
        count(State::Remote),
    );
    if let Some(wall) = wall {
        let remote = match remote {
            0 => String::new(),
            n => format!(", {n} from the remote cache"),
        };
        let _ = writeln!(
            text,
            "{executed} executed, {cached} cached{remote}, {wall:.2} s"
        );
    }
    let summaries: Vec<_> = report
        .stages
        .iter()
        .filter(|s| !s.summary.is_empty())
        .collect();
    if !summaries.is_empty() {
        let _ = writeln!(text, "\nsummary:");
        for s in summaries {
            for line in &s.summary {
                let _ = writeln!(text, "  {:width$}  {line}", s.name);
            }
        }
    }
    text
}

pub(super) fn dag(plan: &Plan, format: DagFormat) -> String {
    let mut out = String::new();
    match format {
        DagFormat::Text => {
            for s in &plan.stages {
                let inputs: Vec<String> = s
                    .inputs
                    .iter()
                    .map(|(slot, from, output)| {
                        format!("{slot} ← {}.{output}", plan.stages[*from].name)
                    })
                    .collect();
                let inputs = if inputs.is_empty() {
                    String::new()
                } else {
                    format!("  [{}]", inputs.join(", "))
                };
                out += &format!("{} ({}){inputs}\n", s.name, s.kind);
            }
        }
        DagFormat::Dot => {
            out += &format!(
                "digraph \"{}\" {{\n  rankdir=LR;\n  node [shape=box];\n",
                plan.pipeline
            );
            for s in &plan.stages {
                out += &format!("  \"{}\" [label=\"{}\\n({})\"];\n", s.name, s.name, s.kind);
            }
            for s in &plan.stages {
                for (slot, from, output) in &s.inputs {
                    out += &format!(
                        "  \"{}\" -> \"{}\" [label=\"{output} → {slot}\"];\n",
                        plan.stages[*from].name, s.name
                    );
                }
            }
            out += "}\n";
        }
    }
    out
}

/// How and where a stage's outputs were computed, in one line.
pub(super) fn made_by(manifest: &crate::cache::Manifest) -> String {
    let p = &manifest.provenance;
    let known = |s: &str, unknown: &str| -> String {
        if s.is_empty() {
            unknown.to_string()
        } else {
            s.to_string()
        }
    };
    let mut line = format!(
        "computed in {:.2} s by volgrasp {} on {}",
        manifest.seconds,
        known(&p.volgrasp_version, "(unknown version)"),
        known(&p.host, "an unknown host")
    );
    if let Some(revision) = &p.git_revision {
        line += &format!(", revision {}", &revision[..revision.len().min(12)]);
    }
    if let Some(backend) = &manifest.backend {
        line += &format!(", backend {backend}");
    }
    if let Some(remote) = &p.fetched_from {
        line += &format!("; taken from the remote cache {remote}");
    }
    line
}

/// One cell for people: binary columns as their size, long lists as their length and head.
pub(super) fn cell(array: &Arc<dyn Array>, row: usize) -> String {
    use arrow_array::cast::AsArray;
    use arrow_schema::DataType;
    match array.data_type() {
        DataType::Binary => format!("<{} bytes>", array.as_binary::<i32>().value(row).len()),
        DataType::List(_) => {
            let list = array.as_list::<i32>().value(row);
            let head: Vec<String> = (0..list.len().min(3)).map(|i| cell(&list, i)).collect();
            let more = if list.len() > 3 { ", …" } else { "" };
            format!("[{} values: {}{more}]", list.len(), head.join(", "))
        }
        _ => arrow_cast::display::ArrayFormatter::try_new(array.as_ref(), &Default::default())
            .map_or("?".into(), |f| f.value(row).to_string()),
    }
}

pub(super) fn preview(table: &RecordBatch, rows: usize) -> String {
    let names: Vec<String> = table
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    let shown = rows.min(table.num_rows());
    let cells: Vec<Vec<String>> = (0..shown)
        .map(|r| {
            table
                .columns()
                .iter()
                .map(|c| truncate(&cell(c, r), 40))
                .collect()
        })
        .collect();
    let widths: Vec<usize> = (0..names.len())
        .map(|c| {
            cells
                .iter()
                .map(|r| r[c].chars().count())
                .chain([names[c].len()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |values: &[String]| {
        values
            .iter()
            .zip(&widths)
            .map(|(v, w)| format!("{v:w$}"))
            .collect::<Vec<_>>()
            .join(" | ")
            + "\n"
    };
    let mut out = format!("first {shown} rows:\n");
    out += &line(&names);
    for r in &cells {
        out += &line(r);
    }
    out
}

pub(super) fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}

/// A cell as JSON: numbers, strings and booleans as themselves, lists in full, binary as
/// its size.
pub(super) fn json_cell(array: &Arc<dyn Array>, row: usize) -> serde_json::Value {
    use arrow_array::cast::AsArray;
    use arrow_array::types::*;
    use arrow_schema::DataType;
    use serde_json::Value;
    if array.is_null(row) {
        return Value::Null;
    }
    match array.data_type() {
        DataType::Utf8 => Value::from(array.as_string::<i32>().value(row)),
        DataType::Boolean => Value::from(array.as_boolean().value(row)),
        DataType::UInt32 => Value::from(array.as_primitive::<UInt32Type>().value(row)),
        DataType::UInt64 => Value::from(array.as_primitive::<UInt64Type>().value(row)),
        DataType::Int32 => Value::from(array.as_primitive::<Int32Type>().value(row)),
        DataType::Int64 => Value::from(array.as_primitive::<Int64Type>().value(row)),
        DataType::Float32 => Value::from(array.as_primitive::<Float32Type>().value(row) as f64),
        DataType::Float64 => Value::from(array.as_primitive::<Float64Type>().value(row)),
        DataType::Binary => {
            serde_json::json!({ "bytes": array.as_binary::<i32>().value(row).len() })
        }
        DataType::List(_) => {
            let list = array.as_list::<i32>().value(row);
            Value::Array((0..list.len()).map(|i| json_cell(&list, i)).collect())
        }
        _ => Value::from(cell(array, row)),
    }
}

pub(super) fn to_json_rows(table: &RecordBatch) -> Vec<serde_json::Map<String, serde_json::Value>> {
    let schema = table.schema();
    (0..table.num_rows())
        .map(|r| {
            schema
                .fields()
                .iter()
                .zip(table.columns())
                .map(|(f, c)| (f.name().clone(), json_cell(c, r)))
                .collect()
        })
        .collect()
}

pub(super) fn to_csv(table: &RecordBatch) -> String {
    let header = (table.schema().fields().iter())
        .map(|f| f.name().clone())
        .collect();
    let rows = (0..table.num_rows()).map(|r| {
        (table.columns().iter())
            .map(|c| match json_cell(c, r) {
                serde_json::Value::String(s) => s,
                v => v.to_string(),
            })
            .collect()
    });
    crate::tables::csv(&std::iter::once(header).chain(rows).collect::<Vec<_>>())
}
