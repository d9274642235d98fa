//! The command line: `volgrasp run | report | compare | diff | sweep | status | check |
//! dag | show | path | export | gc | verify | kinds`. `flags` defines them, `print`
//! renders what they print; this file runs them.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use arrow_array::RecordBatch;
use clap::Parser;

use crate::cache::{Cache, OnRemote};
use crate::compare::{Column, compare_columns};
use crate::executor::{Executor, ExecutorKind, Local, machine_cores};
use crate::noop;
use crate::output::{errln, out, outln};
use crate::pipeline::{PipelineFile, Plan, Settings};
use crate::progress::Reporter;
use crate::registry::Registry;
use crate::remote::Remote;
use crate::run::{self, Report, RunError, State};
use crate::slurm::Slurm;

mod flags;
mod print;

use flags::{Cli, Command, RowFormat};
use print::{
    dag, made_by, preview, print_report, print_results_hint, print_status, to_csv, to_json_rows,
    with_output_paths,
};

/// The `volgrasp` program with the built-in stage kinds.
pub fn main() -> ExitCode {
    main_with(Registry::builtin())
}

/// The `volgrasp` program with the stage kinds of `registry` (add your own to it).
pub fn main_with(registry: Registry) -> ExitCode {
    let cli = Cli::parse();
    match dispatch(cli, &registry) {
        Ok(code) => code,
        Err(message) => {
            errln!("{}", message.trim_end());
            ExitCode::FAILURE
        }
    }
}

fn load_plan(
    path: &Path,
    registry: &Registry,
    variant: Option<&str>,
    settings: &Settings,
) -> Result<(PipelineFile, Plan), String> {
    let file = PipelineFile::load(path).map_err(|e| e.to_string())?;
    let plan = file
        .plan_with(registry, variant, settings)
        .map_err(|e| e.to_string())?;
    Ok((file, plan))
}

fn open_cache(dir: &Path, remote: Option<&str>) -> Result<Cache, String> {
    let cache = Cache::open(dir).map_err(|e| format!("error: cannot open the cache: {e}"))?;
    with_remote(cache, remote)
}

/// For commands that only read: creates no folder.
fn open_read_only_cache(dir: &Path, remote: Option<&str>) -> Result<Cache, String> {
    let cache =
        Cache::open_read_only(dir).map_err(|e| format!("error: cannot open the cache: {e}"))?;
    with_remote(cache, remote)
}

fn with_remote(cache: Cache, remote: Option<&str>) -> Result<Cache, String> {
    match remote {
        Some(url) => Ok(cache.with_remote(Remote::open(url).map_err(|e| format!("error: {e}"))?)),
        None => Ok(cache),
    }
}

fn open_existing_cache(dir: &Path) -> Result<Cache, String> {
    Cache::open_existing(dir).map_err(|e| format!("error: {e}"))
}

const NO_REMOTE: &str = "error: no remote cache: give one with --remote URL or VOLGRASP_REMOTE (s3://BUCKET/PREFIX or a folder)";

/// Raised by Ctrl-C (or SIGTERM): running stages stop at their next step.
static CANCEL: AtomicBool = AtomicBool::new(false);

/// The run's stop signal; the handler is installed when the run first computes a stage.
fn ctrl_c() -> run::Cancel<'static> {
    run::Cancel {
        flag: &CANCEL,
        arm: install_ctrl_c,
    }
}

fn install_ctrl_c() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        let _ = ctrlc::set_handler(|| {
            if CANCEL.swap(true, Ordering::SeqCst) {
                // A second Ctrl-C: stop now. Writes are atomic, so the cache stays whole.
                errln!("\nstopped");
                std::process::exit(130);
            }
            errln!("\ninterrupting: finishing the running stages' current step (Ctrl-C again to stop at once)");
        });
    });
}

/// Slurm's executor where one was chosen, else `local`.
fn executor<'a>(slurm: &'a Option<Slurm>, local: &'a Local) -> &'a dyn Executor {
    match slurm {
        Some(slurm) => slurm,
        None => local,
    }
}

fn jobs_or_default(jobs: Option<usize>) -> usize {
    jobs.unwrap_or_else(machine_cores).max(1)
}

fn dispatch(cli: Cli, registry: &Registry) -> Result<ExitCode, String> {
    let settings = Settings::parse(&cli.set).map_err(|e| e.to_string())?;
    // The command line or VOLGRASP_EXECUTOR, else the pipeline's [executor] table.
    let slurm_for = |file: &PipelineFile| match cli.executor.or(file.executor) {
        Some(ExecutorKind::Slurm) => Slurm::new(&cli.cache, cli.remote.as_deref())
            .map(Some)
            .map_err(|e| format!("error: {e}")),
        _ => Ok(None),
    };
    let local = Local::default();
    match cli.command {
        Command::Run {
            pipeline,
            stages,
            variant,
            force,
            dry_run,
            jobs,
            json,
        } => {
            let command = noop::Command {
                pipeline: &pipeline,
                stages: &stages,
                variant: variant.as_deref(),
                settings: &cli.set,
            };
            // The shortcut answers for the local cache alone, and only for the table.
            let shortcut = force.is_empty()
                && !dry_run
                && !json
                && cli.remote.is_none()
                && cli.executor != Some(ExecutorKind::Slurm);
            if shortcut {
                let started = std::time::Instant::now();
                if let Some(replayed) = noop::replay(&cli.cache, &command) {
                    for line in &replayed.warnings {
                        errln!("{line}");
                    }
                    let report = &replayed.report;
                    print_report(report, Some(started.elapsed().as_secs_f64()));
                    print_results_hint(&pipeline, &cli.cache);
                    outln!("report: {} (unchanged)", replayed.report_page.display());
                    return Ok(ExitCode::SUCCESS);
                }
            }
            let (file, full) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let mut plan = full.clone();
            if !stages.is_empty() {
                plan = plan.only(&stages)?;
            }
            for name in &force {
                plan.stage_named(name)?;
            }
            plan.force = force;
            if dry_run {
                let cache = open_read_only_cache(&cli.cache, cli.remote.as_deref())?;
                print_status(&run::status(&plan, &cache), json, &cli.cache, true);
                return Ok(ExitCode::SUCCESS);
            }
            let cache = open_cache(&cli.cache, cli.remote.as_deref())?;
            let slurm = slurm_for(&file)?;
            let (code, report) = run_one(
                &plan,
                &cache,
                jobs_or_default(jobs),
                json,
                executor(&slurm, &local),
            )?;
            if let Some(report) = report.filter(|_| !json) {
                refresh_report(&file, &full, &report, &cache, registry);
                if shortcut && slurm.is_none() {
                    noop::remember(&cache, &command, &plan, &report);
                }
            }
            Ok(code)
        }
        Command::Report {
            pipeline,
            variant,
            out,
        } => {
            let (file, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            // Written into the cache, the report needs the cache to exist (a new folder
            // holding only a report would not be one).
            let cache = match out {
                Some(_) => open_read_only_cache(&cli.cache, cli.remote.as_deref())?,
                None => open_cache(&cli.cache, cli.remote.as_deref())?,
            };
            let dir = out.unwrap_or_else(|| cache.report_dir(&plan.pipeline, plan.variant_label()));
            let written = write_report(&file, &plan, &cache, registry, &dir)
                .map_err(|e| format!("error: {e}"))?;
            outln!(
                "report: {} ({} charts, {} pictures; reading {})",
                written.index.display(),
                written.charts,
                written.pictures,
                cache.root().display()
            );
            for (stage, why) in &written.failed {
                errln!("warning: stage `{stage}`: could not draw its report: {why}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare {
            pipeline,
            variant,
            format,
        } => {
            let (file, cache) = (
                load_checked(&pipeline, registry)?,
                open_read_only_cache(&cli.cache, cli.remote.as_deref())?,
            );
            let plans = if variant.is_empty() {
                every_plan(&file, registry, &cache)?
            } else {
                plans_of(&file, registry, &variant, &settings)?
            };
            out!("{}", crate::compare::compare(&plans, &cache).render(format));
            Ok(ExitCode::SUCCESS)
        }
        Command::Diff {
            pipeline,
            a,
            b,
            format,
        } => {
            let (file, cache) = (
                load_checked(&pipeline, registry)?,
                open_read_only_cache(&cli.cache, cli.remote.as_deref())?,
            );
            let comparison = match b {
                Some(b) => {
                    crate::compare::compare(&plans_of(&file, registry, &[a, b], &settings)?, &cache)
                }
                None => {
                    let plan = &plans_of(&file, registry, &[a], &settings)?[0];
                    let last = Column::recorded(plan, &cache).ok_or_else(|| {
                        format!(
                            "error: `{}` has not run yet: nothing to compare the file with",
                            plan.display_name()
                        )
                    })?;
                    compare_columns(&[last, Column::current(plan, &cache)], &cache)
                }
            };
            let differences = comparison.differences();
            if differences.rows.is_empty() && format == crate::compare::Format::Text {
                outln!("no params or headline numbers differ");
            } else {
                out!("{}", differences.render(format));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep {
            pipeline,
            jobs,
            json,
        } => {
            let file = PipelineFile::load(&pipeline).map_err(|e| e.to_string())?;
            file.check(registry).map_err(|e| e.to_string())?;
            let cache = open_cache(&cli.cache, cli.remote.as_deref())?;
            let slurm = slurm_for(&file)?;
            let variants: Vec<Option<String>> = std::iter::once(None)
                .chain(file.variants.iter().map(|v| Some(v.name.clone())))
                .collect();
            let reporter = Reporter::new();
            let mut plans = Vec::new();
            let mut reports = Vec::new();
            for v in &variants {
                let plan = file
                    .plan_with(registry, v.as_deref(), &settings)
                    .map_err(|e| e.to_string())?;
                reporter.line(&format!("== {} / {}", plan.pipeline, plan.variant_label()));
                match run::run(
                    &plan,
                    &cache,
                    jobs_or_default(jobs),
                    &reporter,
                    ctrl_c(),
                    executor(&slurm, &local),
                ) {
                    Ok(r) => reports.push(r),
                    Err(e) => return Err(run_error(e)),
                }
                plans.push(plan);
            }
            if json {
                outln!(
                    "{}",
                    serde_json::to_string_pretty(&reports).expect("reports serialize")
                );
            } else {
                for r in &reports {
                    print_report(r, None);
                }
                let executed: usize = reports
                    .iter()
                    .map(|r| {
                        r.stages
                            .iter()
                            .filter(|s| s.state == State::Executed)
                            .count()
                    })
                    .sum();
                let distinct: std::collections::BTreeSet<_> = reports
                    .iter()
                    .flat_map(|r| r.stages.iter().filter_map(|s| s.key.clone()))
                    .collect();
                outln!(
                    "sweep: {} runs, {} distinct stage keys, {executed} stage executions",
                    reports.len(),
                    distinct.len()
                );
                for (plan, report) in plans.iter().zip(&reports) {
                    refresh_report(&file, plan, report, &cache, registry);
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Status {
            pipeline,
            variant,
            json,
        } => {
            let (file, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let cache = open_read_only_cache(&cli.cache, cli.remote.as_deref())?;
            let mut report = run::status(&plan, &cache);
            if let Some(slurm) = &slurm_for(&file)? {
                let jobs = slurm.queued().map_err(|e| format!("error: {e}"))?;
                for line in &mut report.stages {
                    let Some(key) = &line.key else { continue };
                    let name = Slurm::job_name(&line.name, key);
                    for (id, state) in jobs
                        .iter()
                        .filter(|(_, n, _)| *n == name)
                        .map(|(i, _, s)| (i, s))
                    {
                        line.reasons.push(format!("Slurm job {id} is {state}"));
                    }
                }
            }
            print_status(&report, json, &cli.cache, false);
            Ok(ExitCode::SUCCESS)
        }
        Command::Check { pipeline } => {
            let file = PipelineFile::load(&pipeline).map_err(|e| e.to_string())?;
            file.check(registry).map_err(|e| e.to_string())?;
            let plan = file.plan(registry, None).map_err(|e| e.to_string())?;
            outln!(
                "{}: ok ({} stages, {} variants)",
                pipeline.display(),
                plan.stages.len(),
                file.variants.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Dag {
            pipeline,
            variant,
            format,
        } => {
            let (_, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            out!("{}", dag(&plan, format));
            Ok(ExitCode::SUCCESS)
        }
        Command::Show {
            pipeline,
            stage,
            variant,
            output,
            format,
            rows,
            log,
        } => {
            let (_, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let cache = open_read_only_cache(&cli.cache, cli.remote.as_deref())?;
            if log {
                let StageOutput { manifest, .. } = output_table(&plan, &cache, &stage, None)?;
                let text = cache.read_log(&manifest.key).ok_or_else(|| {
                    format!("error: no log is kept for this result of `{stage}` (it was computed by an earlier release)")
                })?;
                out!("{text}");
                return Ok(ExitCode::SUCCESS);
            }
            let StageOutput {
                table,
                path,
                name,
                manifest,
            } = output_table(&plan, &cache, &stage, output.as_deref())?;
            match format {
                RowFormat::Table => {
                    outln!(
                        "{stage}.{name}: {} rows, file {}",
                        table.num_rows(),
                        path.display()
                    );
                    outln!("{}", made_by(&manifest));
                    outln!("schema:");
                    for f in table.schema().fields() {
                        outln!("  {}: {}", f.name(), f.data_type());
                    }
                    out!("{}", preview(&table, rows));
                }
                RowFormat::Csv => out!("{}", to_csv(&table)),
                RowFormat::Json => outln!(
                    "{}",
                    serde_json::to_string(&to_json_rows(&table)).expect("rows serialize")
                ),
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Path {
            pipeline,
            stage,
            variant,
            output,
        } => {
            let (_, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let cache = open_read_only_cache(&cli.cache, cli.remote.as_deref())?;
            let Some(stage) = stage else {
                let (_, manifests) = run::inspect(&plan, &cache);
                for (s, m) in plan.stages.iter().zip(manifests) {
                    for (name, artifact) in m.iter().flat_map(|m| &m.outputs) {
                        outln!(
                            "{}.{name}\t{}",
                            s.name,
                            cache.artifact_path(&artifact.hash).display()
                        );
                    }
                }
                return Ok(ExitCode::SUCCESS);
            };
            let index = plan.stage_named(&stage)?;
            let manifest =
                run::fresh_manifest(&plan, &cache, &stage).map_err(|e| format!("error: {e}"))?;
            let name =
                output.unwrap_or_else(|| plan.stages[index].stage.outputs()[0].name.to_string());
            let artifact = manifest.outputs.get(&name).ok_or_else(|| {
                let have: Vec<&str> = manifest.outputs.keys().map(String::as_str).collect();
                format!(
                    "error: stage `{stage}` has no output `{name}` (it has: {})",
                    have.join(", ")
                )
            })?;
            outln!("{}", cache.artifact_path(&artifact.hash).display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Export {
            pipeline,
            stage,
            object,
            view,
            task,
            method,
            variant,
            output,
            out,
        } => {
            let (_, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let cache = open_read_only_cache(&cli.cache, cli.remote.as_deref())?;
            let is_grasp_eval = plan
                .index_of(&stage)
                .is_some_and(|i| plan.stages[i].kind == "grasp.eval");
            let line = if is_grasp_eval {
                let (Some(task), Some(method)) = (task, method) else {
                    return Err("error: a grasp is exported with --task and --method (see `volgrasp show P STAGE --output grasps`)".into());
                };
                let grasps = output_table(&plan, &cache, &stage, Some("grasps"))?.table;
                let i = plan.index_of(&stage).expect("checked above");
                let (_, from, slot_output) = plan.stages[i]
                    .inputs
                    .iter()
                    .find(|(slot, ..)| slot == "objects")
                    .expect("grasp.eval has an objects input");
                let objects =
                    output_table(&plan, &cache, &plan.stages[*from].name, Some(slot_output))?
                        .table;
                crate::export::export_grasp(&grasps, &objects, (&object, &task, &method), &out)
            } else {
                let table = output_table(&plan, &cache, &stage, output.as_deref())?.table;
                crate::export::export(&table, &object, view, &out)
            }
            .map_err(|e| format!("error: {e}"))?;
            outln!("{line}");
            Ok(ExitCode::SUCCESS)
        }
        Command::Push { pipeline, variant } => {
            let (_, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let cache = open_read_only_cache(&cli.cache, cli.remote.as_deref())?;
            let remote = cache.remote().ok_or(NO_REMOTE)?.location().to_string();
            let (report, manifests) = run::inspect(&plan, &cache);
            let (mut stages, mut objects) = (0, 0);
            for (line, manifest) in report.stages.iter().zip(&manifests) {
                let Some(m) = manifest.as_ref().filter(|_| line.state == State::Fresh) else {
                    continue;
                };
                objects += cache
                    .publish(m)
                    .map_err(|e| format!("error: [{}] {e}", line.name))?;
                stages += 1;
            }
            if let Some(record) = cache.read_run(
                &plan.pipeline,
                &run::record_file(&plan),
                plan.variant_label(),
            ) {
                cache
                    .publish_run(&record)
                    .map_err(|e| format!("error: {e}"))?;
            }
            let missing = report.stages.len() - stages;
            outln!(
                "pushed {stages} stages of {} / {} to {remote} ({objects} objects uploaded, the rest were there){}",
                plan.pipeline,
                plan.variant_label(),
                if missing > 0 {
                    format!("; {missing} stages have no local result to push")
                } else {
                    String::new()
                }
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Pull { pipeline, variant } => {
            let (_, plan) = load_plan(&pipeline, registry, variant.as_deref(), &settings)?;
            let cache = open_cache(&cli.cache, cli.remote.as_deref())?;
            let remote = cache.remote().ok_or(NO_REMOTE)?.location().to_string();
            let (report, _) = run::inspect(&plan, &cache);
            let (mut stages, mut bytes) = (0, 0);
            for line in report.stages.iter().filter(|l| l.state == State::Remote) {
                let key = line
                    .key
                    .as_deref()
                    .expect("a stage on the remote has a key");
                let fail = |e: crate::cache::CacheError| format!("error: [{}] {e}", line.name);
                let OnRemote::Whole(m) = cache.fetch_remote(key).map_err(fail)? else {
                    continue;
                };
                for a in m.outputs.values() {
                    cache.read_artifact(&a.hash).map_err(fail)?;
                    bytes += a.bytes;
                }
                stages += 1;
            }
            let stale = report
                .stages
                .iter()
                .filter(|l| !l.state.has_results())
                .count();
            outln!(
                "pulled {stages} stages of {} / {} from {remote} ({:.1} MB, each checked against its hash){}",
                plan.pipeline,
                plan.variant_label(),
                bytes as f64 / 1e6,
                if stale > 0 {
                    format!("; {stale} stages are on neither cache")
                } else {
                    String::new()
                }
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Gc {
            dry_run,
            keep_last,
            remote_grace_hours,
        } => {
            let cache = open_existing_cache(&cli.cache)?;
            if let Some(hours) = remote_grace_hours {
                if !(hours >= 0.0 && hours.is_finite()) {
                    return Err(format!(
                        "error: --remote-grace-hours {hours} must be zero or more hours"
                    ));
                }
                let cache = with_remote(cache.clone(), cli.remote.as_deref())?;
                let remote = cache.remote().ok_or(NO_REMOTE)?.location().to_string();
                let grace = std::time::Duration::from_secs_f64(hours * 3600.0);
                let r = cache
                    .gc_remote(dry_run, grace)
                    .map_err(|e| format!("error: {e}"))?;
                let verb = if dry_run { "would remove" } else { "removed" };
                outln!(
                    "{remote}: {verb} {} objects ({:.1} MB) that none of its {} run records uses; kept {} younger than {hours} h",
                    r.removed.len(),
                    r.bytes as f64 / 1e6,
                    r.runs,
                    r.young
                );
            }
            let r = cache
                .gc(dry_run, keep_last)
                .map_err(|e| format!("error: {e}"))?;
            let verb = if dry_run { "would remove" } else { "removed" };
            for g in &r.results {
                outln!(
                    "{verb} a result of stage `{}` ({}) of {} / {}, {:.1} MB",
                    g.stage,
                    g.kind,
                    g.pipeline,
                    g.variant,
                    g.bytes as f64 / 1e6
                );
            }
            if r.forgotten_runs > 0 {
                outln!(
                    "{verb} the records of {} runs older than the last {} of their variant",
                    r.forgotten_runs,
                    keep_last.max(1)
                );
            }
            for p in &r.checkpoints {
                outln!(
                    "{verb} the checkpoints of an abandoned run: {}",
                    p.display()
                );
            }
            outln!(
                "{verb} {} artifacts and {} abandoned checkpoints ({:.1} MB), {} manifests, {} temporary files",
                r.artifacts.len(),
                r.checkpoints.len(),
                r.bytes as f64 / 1e6,
                r.manifests.len(),
                r.other.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Verify { repair } => {
            let cache = open_existing_cache(&cli.cache)?;
            let r = cache.verify(repair).map_err(|e| format!("error: {e}"))?;
            for bad in &r.bad {
                outln!("bad: {bad}");
            }
            for path in &r.repaired {
                outln!("removed {}", path.display());
            }
            outln!("{} files checked, {} bad", r.checked, r.bad.len());
            if !r.repaired.is_empty() {
                outln!("the next run recomputes the stages whose files were removed");
            }
            Ok(if r.bad.is_empty() || repair {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Command::Kinds { kind } => {
            if let Some(wanted) = kind.as_deref()
                && !registry.iter().any(|k| k.kind() == wanted)
            {
                let kinds: Vec<&str> = registry.iter().map(|k| k.kind()).collect();
                let hint = match crate::diagnostic::nearest(wanted, &kinds) {
                    Some(best) => format!("did you mean `{best}`?"),
                    None => format!("the kinds are: {}", kinds.join(", ")),
                };
                return Err(format!("error: no stage kind `{wanted}`; {hint}"));
            }
            for k in registry
                .iter()
                .filter(|k| kind.as_deref().is_none_or(|n| n == k.kind()))
            {
                outln!("{} (version {})\n  {}", k.kind(), k.version(), k.doc());
                for s in k.inputs() {
                    outln!("  in  {}: {}", s.name, s.doc);
                    if !s.columns.is_empty() {
                        outln!("        reads columns {}", s.columns.join(", "));
                    }
                }
                for s in k.outputs() {
                    outln!("  out {}: {}", s.name, s.doc);
                }
                if let Some(params) = k.default_params().as_object().filter(|p| !p.is_empty()) {
                    outln!("  params (defaults):");
                    for (name, value) in params {
                        outln!("    {name} = {}", crate::pipeline::shown(value));
                    }
                }
                outln!();
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// A pipeline file, checked as a whole (every variant).
fn load_checked(path: &Path, registry: &Registry) -> Result<PipelineFile, String> {
    let file = PipelineFile::load(path).map_err(|e| e.to_string())?;
    file.check(registry).map_err(|e| e.to_string())?;
    Ok(file)
}

/// The plans of the named variants (`base` is the base pipeline), with `settings`.
fn plans_of(
    file: &PipelineFile,
    registry: &Registry,
    names: &[String],
    settings: &Settings,
) -> Result<Vec<Plan>, String> {
    names
        .iter()
        .map(|v| {
            file.plan_with(registry, Some(v), settings)
                .map_err(|e| e.to_string())
        })
        .collect()
}

/// The base, every variant, and every recorded run of this file with `-s` settings of
/// its own (as `VARIANT+HASH`), for `compare` and the report.
fn every_plan(
    file: &PipelineFile,
    registry: &Registry,
    cache: &Cache,
) -> Result<Vec<Plan>, String> {
    let mut plans = vec![file.plan(registry, None).map_err(|e| e.to_string())?];
    for name in file.variant_names() {
        plans.push(file.plan(registry, Some(name)).map_err(|e| e.to_string())?);
    }
    let recorded = cache.runs_of(&plans[0].pipeline, &run::record_file(&plans[0]));
    for record in recorded.iter().filter(|r| !r.settings.is_empty()) {
        let variant = Some(crate::pipeline::variant_of_label(&record.variant));
        // A record whose settings no longer apply (the file changed) is left out.
        let Ok(settings) = Settings::parse(&record.settings) else {
            continue;
        };
        if let Ok(plan) = file.plan_with(registry, variant, &settings) {
            plans.push(plan);
        }
    }
    Ok(plans)
}

/// The report of `plan`, with every variant of `file` compared when it has any.
fn write_report(
    file: &PipelineFile,
    plan: &Plan,
    cache: &Cache,
    registry: &Registry,
    dir: &Path,
) -> Result<crate::report::Written, String> {
    let variants = every_plan(file, registry, cache)?;
    let contents = crate::report::gather(plan, &variants, cache);
    crate::report::write(&contents, dir)
}

/// After a run: writes the report again when a stage executed (or there is none yet), and
/// says where it is. A failure to write it is a warning: the run's results are cached.
fn refresh_report(
    file: &PipelineFile,
    plan: &Plan,
    ran: &Report,
    cache: &Cache,
    registry: &Registry,
) {
    let dir = cache.report_dir(&plan.pipeline, plan.variant_label());
    let stamp = cache.report_stamp(&plan.pipeline, plan.variant_label());
    let keys: String = ran
        .stages
        .iter()
        .map(|s| format!("{} {}\n", s.name, s.key.as_deref().unwrap_or("-")))
        .collect();
    if std::fs::read_to_string(&stamp).is_ok_and(|k| k == keys) {
        outln!("report: {} (unchanged)", dir.join("index.html").display());
        return;
    }
    match write_report(file, plan, cache, registry, &dir) {
        Ok(written) => {
            let _ = std::fs::write(&stamp, keys);
            outln!("report: {}", written.index.display());
        }
        Err(e) => errln!("warning: the report was not written: {e}"),
    }
}

/// Runs `plan`; the report of a successful run comes back with its exit code.
fn run_one(
    plan: &Plan,
    cache: &Cache,
    jobs: usize,
    json: bool,
    executor: &dyn Executor,
) -> Result<(ExitCode, Option<Report>), String> {
    let reporter = Reporter::new();
    let started = std::time::Instant::now();
    match run::run(plan, cache, jobs, &reporter, ctrl_c(), executor) {
        Ok(report) => {
            if json {
                outln!(
                    "{}",
                    serde_json::to_string_pretty(&with_output_paths(&report, cache))
                        .expect("reports serialize")
                );
            } else {
                print_report(&report, Some(started.elapsed().as_secs_f64()));
                print_results_hint(&plan.file, cache.root());
            }
            Ok((ExitCode::SUCCESS, Some(report)))
        }
        Err(e) => {
            let interrupted = matches!(e, RunError::Cancelled { .. });
            let message = run_error(e);
            if interrupted {
                errln!("{message}");
                return Ok((ExitCode::from(130), None));
            }
            Err(message)
        }
    }
}

fn run_error(e: RunError) -> String {
    match &e {
        RunError::Stage { report, .. } | RunError::Cancelled { report, .. } => {
            let done: Vec<&str> = report
                .stages
                .iter()
                .filter(|s| matches!(s.state, State::Executed | State::Cached))
                .map(|s| s.name.as_str())
                .collect();
            format!(
                "error: {e}\n({} stages finished and stay cached: {})",
                done.len(),
                if done.is_empty() {
                    "none".into()
                } else {
                    done.join(", ")
                }
            )
        }
        RunError::Cache(_) => format!("error: {e}"),
    }
}

/// One output of a cached stage, and the manifest that produced it.
struct StageOutput {
    table: RecordBatch,
    path: PathBuf,
    name: String,
    manifest: crate::cache::Manifest,
}

fn output_table(
    plan: &Plan,
    cache: &Cache,
    stage: &str,
    output: Option<&str>,
) -> Result<StageOutput, String> {
    let index = plan.stage_named(stage)?;
    let manifest = match run::fresh_manifest(plan, cache, stage) {
        Ok(m) => m,
        // After an edit upstream, the last result is still worth seeing, said to be stale.
        Err(e) => match run::last_recorded_manifest(plan, cache, stage) {
            Some(m) => {
                errln!(
                    "note: `{stage}` is stale (its inputs or params changed since); this is the result of its last recorded run"
                );
                m
            }
            None => return Err(format!("error: {e}")),
        },
    };
    let name = output
        .map(str::to_string)
        .unwrap_or_else(|| plan.stages[index].stage.outputs()[0].name.to_string());
    let artifact = manifest.outputs.get(&name).ok_or_else(|| {
        format!(
            "error: stage `{stage}` has no output `{name}` (it has: {})",
            manifest
                .outputs
                .keys()
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        )
    })?;
    let table = cache
        .read_artifact(&artifact.hash)
        .map_err(|e| format!("error: {e}"))?;
    Ok(StageOutput {
        table,
        path: cache.artifact_path(&artifact.hash),
        name,
        manifest,
    })
}
