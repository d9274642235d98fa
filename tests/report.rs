//! `volgrasp report`: the HTML page, its figure files and tables, and (with Chromium) that
//! a real browser draws every figure with data and logs no error.

mod common;

use common::{Project, RECONSTRUCTION};

fn scored() -> String {
    format!(
        "[pipeline]\nname = \"small\"\nseed = 3\n{RECONSTRUCTION}\n[variant.one_epoch]\n\"train.epochs\" = 1\n"
    )
}

/// A project whose pipeline ran, and its report's folder.
fn reported() -> (Project, std::path::PathBuf) {
    let p = Project::new();
    p.write("p.toml", &scored());
    let run = p.run(&["run", "p.toml"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let dir = p.path("cache/reports/small/base");
    assert!(
        run.stdout
            .contains(&format!("report: {}", dir.join("index.html").display())),
        "{}",
        run.stdout
    );
    (p, dir)
}

#[test]
fn run_writes_a_report_with_every_figure_and_its_tables() {
    let (p, dir) = reported();
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    let figures: Vec<String> = std::fs::read_dir(dir.join("figures"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    // Learning curves (losses, validation IoU), IoU by views for test and validation
    // objects, IoU per category: one SVG and one CSV each.
    for name in ["train-1", "train-2", "metrics-1", "metrics-3"] {
        assert!(figures.contains(&format!("{name}.svg")), "{figures:?}");
        assert!(figures.contains(&format!("{name}.csv")), "{figures:?}");
    }
    let curve = std::fs::read_to_string(dir.join("figures/train-1.csv")).unwrap();
    // One point per epoch of each loss.
    assert_eq!(
        curve
            .lines()
            .filter(|l| l.starts_with("reconstruction"))
            .count(),
        2,
        "{curve}"
    );
    let by_views = std::fs::read_to_string(dir.join("figures/metrics-1.csv")).unwrap();
    for method in ["rgan", "partial_input", "space_carving"] {
        assert!(by_views.contains(&format!("\n{method},")), "{by_views}");
    }
    assert_eq!(
        html.matches("<figure class=\"chart\"").count(),
        figures.len() / 2
    );
    // Pictures of test objects: their truth and each method's reconstruction.
    assert!(html.contains("ground truth, "), "no truth pictured");
    assert!(
        html.contains("space_carving, 4 views: IoU"),
        "no reconstruction pictured"
    );
    assert!(html.matches("data:image/png;base64,").count() >= 4);
    // What a stage warned of is on the page (here: objects too small to score).
    assert!(
        html.contains("<p class=\"warning\">warning: "),
        "no warning shown"
    );
    // The DAG, the stage table and the variants compared.
    assert!(html.contains("<h2>Pipeline</h2>") && html.contains(">space_carving<"));
    let stages = std::fs::read_to_string(dir.join("stages.csv")).unwrap();
    assert!(
        stages.starts_with("stage,kind,state,seconds,summary\nobjects,objects,fresh,"),
        "{stages}"
    );
    assert!(
        std::fs::read_to_string(dir.join("stages.md"))
            .unwrap()
            .starts_with("| stage |")
    );
    let compare = std::fs::read_to_string(dir.join("compare.csv")).unwrap();
    assert!(
        compare.starts_with("kind,name,base,one_epoch\n"),
        "{compare}"
    );

    // Nothing changed: the report is not drawn again.
    let again = p.run(&["run", "p.toml"]);
    assert!(again.stdout.contains("(unchanged)"), "{}", again.stdout);
    // `report` writes it anywhere, reading the cache only.
    let elsewhere = p.run(&["report", "p.toml", "--out", "out/r"]);
    assert_eq!(elsewhere.code, 0, "{}", elsewhere.stderr);
    assert!(p.path("out/r/index.html").exists());
    assert!(elsewhere.stdout.contains("charts,"), "{}", elsewhere.stdout);
}

#[test]
fn a_report_never_replaces_a_folder_of_other_files() {
    let p = Project::new();
    p.write("p.toml", &scored());
    p.write("mine/thesis.tex", "months of work");
    let refused = p.run(&["report", "p.toml", "--out", "mine"]);
    assert_ne!(refused.code, 0);
    assert!(
        refused
            .stderr
            .contains("holds files that are not a volgrasp report"),
        "{}",
        refused.stderr
    );
    assert_eq!(
        std::fs::read_to_string(p.path("mine/thesis.tex")).unwrap(),
        "months of work"
    );
    // An earlier report is replaced.
    assert_eq!(p.run(&["report", "p.toml", "--out", "r"]).code, 0);
    assert_eq!(p.run(&["report", "p.toml", "--out", "r"]).code, 0);
}

#[test]
fn a_report_before_any_run_says_what_is_missing_and_creates_no_cache() {
    let p = Project::new();
    p.write("p.toml", &scored());
    let report = p.run(&["report", "p.toml", "--out", "r"]);
    assert_eq!(report.code, 0, "{}", report.stderr);
    assert!(
        report.stdout.contains("0 charts, 0 pictures"),
        "{}",
        report.stdout
    );
    assert!(!p.path("cache").exists());
    let html = std::fs::read_to_string(p.path("r/index.html")).unwrap();
    assert!(
        html.contains(">stale<"),
        "the stage table shows what has not run"
    );
}

/// The chromium binary, where Debian's package puts it.
fn chromium() -> Option<&'static str> {
    ["/usr/bin/chromium", "/usr/bin/chromium-headless-shell"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
}

#[test]
#[ignore = "needs Chromium (Debian's `chromium`; `.ci/install-browser` installs it): CI runs it"]
fn a_real_browser_draws_every_figure_with_data_and_logs_no_error() {
    let browser = chromium().expect("no Chromium at /usr/bin/chromium: run .ci/install-browser");
    let (p, dir) = reported();
    let profile = p.path("chromium-profile");
    let out = std::process::Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=5000",
            &format!("--user-data-dir={}", profile.display()),
            "--dump-dom",
        ])
        .arg(format!("file://{}", dir.join("index.html").display()))
        .output()
        .unwrap();
    let (dom, log) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{log}");
    let attribute = |name: &str| -> (usize, usize) {
        let at = dom
            .find(&format!("data-{name}=\""))
            .unwrap_or_else(|| panic!("the page's check did not run: {log}"));
        let value = &dom[at + name.len() + 7..];
        let value = &value[..value.find('"').unwrap()];
        let (a, b) = value.split_once('/').unwrap();
        (a.parse().unwrap(), b.parse().unwrap())
    };
    let (drawn, charts) = attribute("charts");
    let (shown, pictures) = attribute("pictures");
    assert!(
        charts >= 5 && drawn == charts,
        "{drawn} of {charts} charts drawn"
    );
    assert!(
        pictures >= 4 && shown == pictures,
        "{shown} of {pictures} pictures shown"
    );
    let errors: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("CONSOLE") || l.contains("Uncaught"))
        .collect();
    assert!(errors.is_empty(), "console: {errors:#?}");
}

#[test]
fn sweep_writes_the_report_of_every_variant() {
    let p = Project::new();
    p.write("p.toml", common::SMALL);
    let sweep = p.run(&["sweep", "p.toml"]);
    assert_eq!(sweep.code, 0, "{}", sweep.stderr);
    for variant in ["base", "three_views", "fine"] {
        let index = p.path(&format!("cache/reports/small/{variant}/index.html"));
        assert!(index.is_file(), "{variant}: {}", sweep.stdout);
    }
}
