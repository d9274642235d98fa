//! The report's one HTML page: everything inline (SVG charts, PNG pictures as data URLs),
//! so it can be mailed or archived as one file.

use base64::Engine;

use super::{Contents, Section};

/// One section's figures, drawn: (file stem, SVG) per chart, and rows of (caption, PNG).
pub struct Drawn<'a> {
    pub section: &'a Section,
    pub charts: Vec<(String, String)>,
    pub pictures: Vec<(String, Vec<(String, Vec<u8>)>)>,
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}\
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}\
table{border-collapse:collapse;font-size:.9em;margin:.5em 0}td,th{border:1px solid #ddd;padding:.25em .5em;text-align:left;vertical-align:top}\
th{background:#f4f4f4}td.num{text-align:right;font-variant-numeric:tabular-nums}\
.fresh{color:#1a7f37}.stale{color:#9a6700}figure{display:inline-block;margin:.5em;vertical-align:top}\
figure.picture img{border:1px solid #ddd}figcaption{font-size:.85em;text-align:center;max-width:240px}\
pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.85em}.note{color:#777}\
.dag{overflow-x:auto}.warning{background:#fff8c5;border-left:4px solid #d4a72c;padding:.4em .6em;font-size:.9em}";

/// Counts the figures the browser really drew and the pictures it decoded, into
/// `data-charts` and `data-pictures` on `<body>` ("drawn/total"), and says so on the
/// page: a figure without data is visible as such, and a test can read it.
const SELF_CHECK: &str = r#"window.addEventListener("load", () => {
  const charts = [...document.querySelectorAll("figure.chart svg")];
  const drawn = charts.filter(s => s.getBBox().width > 0 && s.querySelectorAll("path,polyline,rect,circle").length > 2);
  const pictures = [...document.querySelectorAll("figure.picture img")];
  const decoded = pictures.filter(i => i.complete && i.naturalWidth > 0);
  document.body.dataset.charts = drawn.length + "/" + charts.length;
  document.body.dataset.pictures = decoded.length + "/" + pictures.length;
  document.getElementById("check").textContent =
    drawn.length + " of " + charts.length + " charts drawn, " + decoded.length + " of " + pictures.length + " pictures shown";
});"#;

pub fn page(contents: &Contents, drawn: &[Drawn], stages: &[Vec<String>]) -> String {
    let mut out = String::new();
    let title = format!("{} · {}", contents.plan_name, contents.variant);
    out += &format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n",
        esc(&title)
    );
    let fresh = contents
        .status
        .stages
        .iter()
        .filter(|s| s.state.has_results())
        .count();
    let seconds: f64 = contents.status.stages.iter().map(|s| s.seconds).sum();
    out += &format!(
        "<h1>{}</h1>\n<p>{} · seed {} · {fresh} of {} stages with fresh results, {:.1} s of compute · volgrasp {} · <span id=\"check\">figures not checked (scripts are off)</span></p>\n",
        esc(&title),
        esc(&contents.file.display().to_string()),
        contents.seed,
        contents.status.stages.len(),
        seconds,
        env!("CARGO_PKG_VERSION"),
    );

    out += "<h2>Pipeline</h2>\n<div class=\"dag\">";
    out += &contents.dag_svg;
    out += "</div>\n<h2>Stages</h2>\n";
    out += &table(stages, |r, c| {
        (c == 2).then(|| stages[r][2].clone()).filter(|_| r > 0)
    });

    for d in drawn {
        let status = contents
            .status
            .stages
            .iter()
            .find(|s| s.name == d.section.stage);
        let summary = status.map(|s| s.summary.as_slice()).unwrap_or_default();
        // A one-line summary is already in the stage table.
        if d.charts.is_empty()
            && d.pictures.is_empty()
            && summary.len() < 2
            && d.section.warnings.is_empty()
        {
            continue;
        }
        out += &format!(
            "<h2 id=\"{}\">{} <small>({})</small></h2>\n",
            esc(&d.section.stage),
            esc(&d.section.stage),
            esc(&d.section.kind)
        );
        if let Some(why) = &d.section.failed {
            out += &format!(
                "<p class=\"note\">could not draw its report: {}</p>\n",
                esc(why)
            );
        }
        for warning in &d.section.warnings {
            out += &format!("<p class=\"warning\">warning: {}</p>\n", esc(warning));
        }
        if !summary.is_empty() {
            out += &format!("<pre>{}</pre>\n", esc(&summary.join("\n")));
        }
        for (name, svg) in &d.charts {
            out += &format!(
                "<figure class=\"chart\" id=\"{}\">{svg}<figcaption><a href=\"figures/{0}.svg\">SVG</a> · <a href=\"figures/{0}.csv\">data</a></figcaption></figure>\n",
                esc(name)
            );
        }
        for (title, pictures) in &d.pictures {
            out += &format!("<h3>{}</h3>\n<div>", esc(title));
            for (caption, png) in pictures {
                out += &format!(
                    "<figure class=\"picture\"><img alt=\"{0}\" src=\"data:image/png;base64,{1}\"><figcaption>{0}</figcaption></figure>",
                    esc(caption),
                    base64::engine::general_purpose::STANDARD.encode(png)
                );
            }
            out += "</div>\n";
        }
    }

    if let Some(comparison) = &contents.comparison {
        out += "<h2>Variants</h2>\n<p>The params that differ, then each stage's headline numbers (<a href=\"compare.csv\">CSV</a>, <a href=\"compare.md\">Markdown</a>).</p>\n";
        let mut rows = vec![
            std::iter::once(String::new())
                .chain(comparison.variants.iter().cloned())
                .collect::<Vec<_>>(),
        ];
        for r in &comparison.rows {
            rows.push(
                std::iter::once(r.name.clone())
                    .chain(
                        r.values
                            .iter()
                            .map(|v| v.clone().unwrap_or_else(|| "—".into())),
                    )
                    .collect(),
            );
        }
        out += &table(&rows, |_, _| None);
    }
    out += &format!("<script>{SELF_CHECK}</script>\n</body></html>\n");
    out
}

/// An HTML table whose first row is the header; `class` may give a cell a class.
fn table(rows: &[Vec<String>], class: impl Fn(usize, usize) -> Option<String>) -> String {
    let mut out = String::from("<table>\n");
    for (r, row) in rows.iter().enumerate() {
        out += "<tr>";
        for (c, cell) in row.iter().enumerate() {
            let tag = if r == 0 { "th" } else { "td" };
            let numeric = r > 0 && cell.parse::<f64>().is_ok();
            let classes: Vec<String> = class(r, c)
                .into_iter()
                .chain(numeric.then(|| "num".to_string()))
                .collect();
            let attr = if classes.is_empty() {
                String::new()
            } else {
                format!(" class=\"{}\"", classes.join(" "))
            };
            out += &format!("<{tag}{attr}>{}</{tag}>", esc(cell));
        }
        out += "</tr>\n";
    }
    out + "</table>\n"
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}
