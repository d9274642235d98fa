//! `volgrasp report`: one self-contained HTML page of a pipeline variant's results — the
//! DAG, the stage table with times, every chart and picture the stages declare
//! (`Stage::report`), and the variants side by side — with the figures also as SVG, PNG
//! and CSV files and the tables as CSV and Markdown beside it. Reads the cache only.

mod chart;
mod dag;
mod html;

use std::fs;
use std::path::{Path, PathBuf};

use volgrasp_api::report::{Chart, ChartStyle, Exhibits, Results};
use volgrasp_api::{Inputs, StageError};

use crate::cache::{Cache, Manifest, file_safe};
use crate::compare::{self, Comparison, Format};
use crate::pipeline::Plan;
use crate::run::{self, Report};
use crate::tables;

/// The file that marks a folder as a report, which a later report may replace.
const MARKER: &str = ".volgrasp-report";

/// What a stage contributed, or why it contributed nothing.
pub struct Section {
    pub stage: String,
    pub kind: String,
    pub exhibits: Exhibits,
    /// Whether the cache holds fresh results of the stage (else it shows nothing).
    pub fresh: bool,
    /// Why the stage's report could not be drawn from its results.
    pub failed: Option<String>,
    /// What the stage warned of when it computed these results.
    pub warnings: Vec<String>,
}

/// The report of one variant, ready to write.
pub struct Contents {
    pub plan_name: String,
    pub variant: String,
    pub file: PathBuf,
    pub seed: u64,
    pub status: Report,
    pub dag_svg: String,
    pub sections: Vec<Section>,
    pub comparison: Option<Comparison>,
}

/// Where a written report is and what it holds.
#[derive(Debug, serde::Serialize)]
pub struct Written {
    pub index: PathBuf,
    pub charts: usize,
    pub pictures: usize,
    /// Stages with results whose report could not be drawn, with the reason.
    pub failed: Vec<(String, String)>,
}

/// Gathers the report of `plan` from `cache`: every stage with fresh results shows its
/// exhibits; `variants` (the pipeline's plans, `plan` among them) are compared when there
/// are several.
pub fn gather(plan: &Plan, variants: &[Plan], cache: &Cache) -> Contents {
    let (status, manifests) = run::inspect(plan, cache);
    let mut sections = Vec::new();
    for (i, stage) in plan.stages.iter().enumerate() {
        let mut section = Section {
            stage: stage.name.clone(),
            kind: stage.kind.clone(),
            exhibits: Exhibits::default(),
            fresh: manifests[i].is_some(),
            failed: None,
            warnings: manifests[i]
                .iter()
                .flat_map(|m| m.warnings.clone())
                .collect(),
        };
        if let Some(manifest) = &manifests[i] {
            let output = |name: &str| read_output(cache, manifest, name);
            let inputs = || {
                let mut inputs = Inputs::new();
                for (slot, from, output) in &stage.inputs {
                    let upstream = manifests[*from].as_ref().ok_or_else(|| {
                        StageError::msg(format!("input `{slot}` has no fresh results"))
                    })?;
                    inputs.insert(slot, read_output(cache, upstream, output)?);
                }
                Ok(inputs)
            };
            let results = Results {
                output: &output,
                inputs: &inputs,
            };
            match stage.stage.report(&stage.params, &results) {
                Ok(mut exhibits) => {
                    // A chart without a number to draw is left out, not drawn empty.
                    exhibits.charts.retain(|c| {
                        c.series
                            .iter()
                            .flat_map(|s| &s.points)
                            .any(|p| p.y.is_finite())
                    });
                    section.exhibits = exhibits;
                }
                Err(e) => section.failed = Some(e.to_string()),
            }
        }
        sections.push(section);
    }
    Contents {
        plan_name: plan.pipeline.clone(),
        variant: plan.variant_label().to_string(),
        file: plan.file.clone(),
        seed: plan.seed,
        dag_svg: dag::svg(plan, &status),
        status,
        sections,
        comparison: (variants.len() > 1).then(|| compare::compare(variants, cache)),
    }
}

fn read_output(
    cache: &Cache,
    manifest: &Manifest,
    name: &str,
) -> Result<arrow_array::RecordBatch, StageError> {
    let artifact = manifest.outputs.get(name).ok_or_else(|| {
        StageError::msg(format!("stage `{}` has no output `{name}`", manifest.stage))
    })?;
    cache
        .read_artifact(&artifact.hash)
        .map_err(|e| StageError::msg(e.to_string()))
}

/// Writes `contents` into `dir` (replacing an earlier report there): `index.html`, and
/// `figures/`, `pictures/`, `stages.{csv,md}`, `compare.{csv,md}` beside it.
pub fn write(contents: &Contents, dir: &Path) -> Result<Written, String> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| format!("writing the report at {}: {e}", path.display())
    };
    // Only an earlier report is replaced: never a folder of someone's own files.
    let holds_other_files =
        fs::read_dir(dir).is_ok_and(|mut d| d.next().is_some()) && !dir.join(MARKER).is_file();
    if holds_other_files {
        return Err(format!(
            "{} holds files that are not a volgrasp report; pass --out with a new or empty folder",
            dir.display()
        ));
    }
    let parent = dir.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(io(parent))?;
    // Built beside the old report, then swapped in, so a reader never sees half of one.
    let staging = tempfile::Builder::new()
        .prefix(".report-")
        .tempdir_in(parent)
        .map_err(io(parent))?;
    let root = staging.path();
    for sub in ["figures", "pictures"] {
        fs::create_dir_all(root.join(sub)).map_err(io(&root.join(sub)))?;
    }
    let mut drawn = Vec::new();
    let mut written = Written {
        index: dir.join("index.html"),
        charts: 0,
        pictures: 0,
        failed: Vec::new(),
    };
    for section in &contents.sections {
        if let Some(why) = &section.failed {
            written.failed.push((section.stage.clone(), why.clone()));
        }
        let mut charts = Vec::new();
        for (n, chart) in section.exhibits.charts.iter().enumerate() {
            let name = format!("{}-{}", file_safe(&section.stage), n + 1);
            let svg = chart::svg(chart)?;
            let svg_path = root.join("figures").join(format!("{name}.svg"));
            fs::write(&svg_path, &svg).map_err(io(&svg_path))?;
            let csv_path = root.join("figures").join(format!("{name}.csv"));
            fs::write(&csv_path, chart_csv(chart)).map_err(io(&csv_path))?;
            charts.push((name, svg));
            written.charts += 1;
        }
        let mut rows = Vec::new();
        for (r, row) in section.exhibits.pictures.iter().enumerate() {
            let mut pictures = Vec::new();
            for (k, picture) in row.pictures.iter().enumerate() {
                let png = encode_png(picture.width, picture.height, &picture.rgb)?;
                let name = format!("{}-{}-{}.png", file_safe(&section.stage), r + 1, k + 1);
                let path = root.join("pictures").join(&name);
                fs::write(&path, &png).map_err(io(&path))?;
                pictures.push((picture.caption.clone(), png));
                written.pictures += 1;
            }
            rows.push((row.title.clone(), pictures));
        }
        drawn.push(html::Drawn {
            section,
            charts,
            pictures: rows,
        });
    }
    let stages = stage_rows(&contents.status);
    for (name, text) in [
        ("stages.csv", tables::csv(&stages)),
        ("stages.md", tables::markdown(&stages)),
    ] {
        fs::write(root.join(name), text).map_err(io(&root.join(name)))?;
    }
    if let Some(comparison) = &contents.comparison {
        for (name, format) in [("compare.csv", Format::Csv), ("compare.md", Format::Md)] {
            fs::write(root.join(name), comparison.render(format)).map_err(io(&root.join(name)))?;
        }
    }
    fs::write(root.join(MARKER), "1\n").map_err(io(&root.join(MARKER)))?;
    let index = root.join("index.html");
    fs::write(&index, html::page(contents, &drawn, &stages)).map_err(io(&index))?;

    // Swap: the old report goes aside, the new one in, the old one away.
    let old = parent.join(format!(".old-{}", std::process::id()));
    if dir.exists() {
        fs::rename(dir, &old).map_err(io(dir))?;
    }
    let staged = staging.keep();
    fs::rename(&staged, dir).map_err(io(dir))?;
    let _ = fs::remove_dir_all(&old);
    Ok(written)
}

/// The stage table: name, kind, state, seconds, first summary line.
fn stage_rows(status: &Report) -> Vec<Vec<String>> {
    let mut rows = vec![vec![
        "stage".to_string(),
        "kind".into(),
        "state".into(),
        "seconds".into(),
        "summary".into(),
    ]];
    for s in &status.stages {
        rows.push(vec![
            s.name.clone(),
            s.kind.clone(),
            s.state.to_string(),
            format!("{:.2}", s.seconds),
            s.summary.first().cloned().unwrap_or_default(),
        ]);
    }
    rows
}

/// A chart's data: one row per point.
fn chart_csv(chart: &Chart) -> String {
    let x = match chart.style {
        ChartStyle::Lines => chart.x_label.clone(),
        ChartStyle::Bars => "category".into(),
    };
    let mut rows = vec![vec![
        "series".to_string(),
        x,
        chart.y_label.clone(),
        "low".into(),
        "high".into(),
    ]];
    for s in &chart.series {
        for p in &s.points {
            let (low, high) = p.interval.map_or((String::new(), String::new()), |(l, h)| {
                (l.to_string(), h.to_string())
            });
            rows.push(vec![
                s.name.clone(),
                match chart.style {
                    ChartStyle::Lines => p.x.to_string(),
                    ChartStyle::Bars => p.category.clone(),
                },
                p.y.to_string(),
                low,
                high,
            ]);
        }
    }
    tables::csv(&rows)
}

fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, String> {
    if rgb.len() != width * height * 3 {
        return Err(format!(
            "a picture of {width}×{height} needs {} bytes, not {}",
            width * height * 3,
            rgb.len()
        ));
    }
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(|e| e.to_string())?;
    writer.write_image_data(rgb).map_err(|e| e.to_string())?;
    writer.finish().map_err(|e| e.to_string())?;
    Ok(out)
}
