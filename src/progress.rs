//! Progress for people: bars on a terminal, plain timestamped-free lines otherwise
//! (logs, CI), always on stderr so stdout stays for results and `--json`.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use volgrasp_api::ProgressSink;

use crate::output::errln;

/// The run-wide reporter; one [`StageProgress`] per running stage.
pub struct Reporter {
    multi: Option<MultiProgress>,
}

impl Default for Reporter {
    fn default() -> Self {
        Self::new()
    }
}

impl Reporter {
    pub fn new() -> Self {
        let multi = std::io::stderr()
            .is_terminal()
            .then(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr()));
        Reporter { multi }
    }

    pub fn line(&self, message: &str) {
        match &self.multi {
            Some(m) => {
                let _ = m.println(message);
            }
            None => errln!("{message}"),
        }
    }

    pub fn stage(&self, name: &str) -> StageProgress<'_> {
        StageProgress {
            reporter: self,
            name: name.to_string(),
            bar: Mutex::new(None),
            plain: Mutex::new(None),
            warnings: Mutex::new(Vec::new()),
            log: Mutex::new(Vec::new()),
            started: Instant::now(),
        }
    }
}

struct Plain {
    unit: String,
    total: u64,
    done: u64,
    started: Instant,
    printed: Instant,
}

pub struct StageProgress<'r> {
    reporter: &'r Reporter,
    name: String,
    bar: Mutex<Option<ProgressBar>>,
    plain: Mutex<Option<Plain>>,
    warnings: Mutex<Vec<String>>,
    /// Everything the stage said, each line with the seconds since it started.
    log: Mutex<Vec<String>>,
    started: Instant,
}

impl StageProgress<'_> {
    /// The warnings the stage gave, in order: kept with its manifest, so that a cached
    /// run can say them again.
    pub fn warnings(&self) -> Vec<String> {
        self.warnings
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Every note, warning and phase the stage reported, timed: kept beside its result.
    pub fn log(&self) -> Vec<String> {
        self.log.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn record(&self, line: String) {
        let at = self.started.elapsed().as_secs_f64();
        (self.log.lock().unwrap_or_else(|e| e.into_inner())).push(format!("{at:9.2} s  {line}"));
    }
}

fn eta(done: u64, total: u64, elapsed: Duration) -> String {
    if done == 0 {
        return "?".into();
    }
    let left = elapsed.as_secs_f64() * (total.saturating_sub(done)) as f64 / done as f64;
    format!("{left:.0}s")
}

impl ProgressSink for StageProgress<'_> {
    fn start(&self, unit: &str, total: u64) {
        self.record(format!("{total} {unit} to go"));
        if let Some(multi) = &self.reporter.multi {
            let bar = multi.add(ProgressBar::new(total));
            bar.set_style(
                ProgressStyle::with_template(
                    "{prefix:>12} [{bar:30}] {pos}/{len} {msg} {per_sec} ETA {eta}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            bar.set_prefix(self.name.clone());
            bar.set_message(unit.to_string());
            if let Some(old) = self.bar.lock().unwrap().replace(bar) {
                old.finish_and_clear();
            }
        } else {
            let now = Instant::now();
            *self.plain.lock().unwrap() = Some(Plain {
                unit: unit.into(),
                total,
                done: 0,
                started: now,
                printed: now,
            });
        }
    }

    fn advance(&self, items: u64) {
        if let Some(bar) = &*self.bar.lock().unwrap() {
            bar.inc(items);
            return;
        }
        let mut plain = self.plain.lock().unwrap();
        if let Some(p) = plain.as_mut() {
            p.done += items;
            let now = Instant::now();
            if now - p.printed >= Duration::from_secs(5)
                || p.done == p.total && p.total > 0 && now - p.started >= Duration::from_secs(5)
            {
                p.printed = now;
                let elapsed = now - p.started;
                let rate = p.done as f64 / elapsed.as_secs_f64().max(1e-9);
                errln!(
                    "[{}] {} {}/{} ({:.0}%), {rate:.1}/s, ETA {}",
                    self.name,
                    p.unit,
                    p.done,
                    p.total,
                    100.0 * p.done as f64 / p.total.max(1) as f64,
                    eta(p.done, p.total, elapsed)
                );
            }
        }
    }

    fn note(&self, message: &str) {
        self.record(message.to_string());
        self.reporter.line(&format!("[{}] {message}", self.name));
    }

    fn warn(&self, message: &str) {
        self.record(format!("warning: {message}"));
        self.warnings
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(message.to_string());
        self.reporter
            .line(&format!("warning: [{}] {message}", self.name));
    }
}

impl Drop for StageProgress<'_> {
    fn drop(&mut self) {
        if let Some(bar) = self.bar.lock().unwrap().take() {
            bar.finish_and_clear();
        }
    }
}
