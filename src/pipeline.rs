//! Pipeline files: parsing with source positions, validation, and resolution of a variant
//! into a [`Plan`] (stages in dependency order, params typed and defaults filled in).
//!
//! ```toml
//! [pipeline]
//! name = "quickstart"
//! seed = 7
//!
//! [stage.scans]
//! kind = "scans"
//! in = { objects = "objects" }    # slot = "stage" or "stage.output"
//! views = 8                       # every other key is a param of the kind
//!
//! [variant.one_view]
//! "scans.views" = 1               # "stage.param" = value
//! ```

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use petgraph::graph::DiGraph;
use serde::Deserialize;
use toml::de::{DeTable, DeValue};
use volgrasp_api::{DynStage, Resources};

use crate::diagnostic::Diagnostic;
use crate::executor::ExecutorKind;
use crate::registry::Registry;

type Span = Range<usize>;

/// One `in` entry: slot ← stage (and which of its outputs).
#[derive(Debug, Clone)]
pub struct InputDecl {
    pub slot: String,
    pub stage: String,
    pub output: Option<String>,
    pub span: Span,
    pub slot_span: Span,
    /// Written as one element of a list (`x = ["a", "b"]`).
    pub listed: bool,
}

impl InputDecl {
    fn new(slot: &str, reference: &str, span: Span, slot_span: Span, listed: bool) -> Self {
        let (stage, output) = match reference.split_once('.') {
            Some((s, o)) => (s.to_string(), Some(o.to_string())),
            None => (reference.to_string(), None),
        };
        InputDecl {
            slot: slot.to_string(),
            stage,
            output,
            span,
            slot_span,
            listed,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Param {
    pub value: toml::Value,
    pub key_span: Span,
    pub value_span: Span,
}

#[derive(Debug, Clone)]
pub struct StageDecl {
    pub name: String,
    pub name_span: Span,
    pub kind: String,
    pub kind_span: Span,
    pub inputs: Vec<InputDecl>,
    pub params: BTreeMap<String, Param>,
    /// `resources = { … }`, overriding the kind's (never part of the key).
    pub resources: Option<(toml::Value, Span)>,
}

#[derive(Debug, Clone)]
pub struct Override {
    pub stage: String,
    pub param: String,
    pub value: toml::Value,
    pub key_span: Span,
    pub value_span: Span,
    /// Where it was written, which its spans point into.
    pub written: Written,
}

/// Where an override was written: the pipeline file, or `-s` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Written {
    File,
    CommandLine,
}

#[derive(Debug, Clone)]
pub struct VariantDecl {
    pub name: String,
    pub name_span: Span,
    pub overrides: Vec<Override>,
    /// Expanded from `[grid]`: a point of the grid may equal the base, and that is fine.
    pub from_grid: bool,
}

/// Params set on the command line (`-s stage.param=value`), applied after the variant's.
/// They are validated like the file's, with errors that point into the argument.
#[derive(Debug, Clone, Default)]
pub struct Settings {
    /// The arguments, one per line; the overrides' spans point into it.
    text: String,
    overrides: Vec<Override>,
}

/// What errors about `-s` arguments name as their file.
const COMMAND_LINE: &str = "command line (-s)";

impl Settings {
    /// Parses `stage.param=value` arguments; a value that is not TOML (a bare word) is a
    /// string, so `-s train.aggregation=mean` needs no quotes.
    pub fn parse(args: &[String]) -> Result<Settings, Errors> {
        let mut settings = Settings::default();
        let mut errors = Vec::new();
        for arg in args {
            let start = settings.text.len();
            settings.text += arg;
            settings.text += "\n";
            let at = |span: Span, message: String| {
                Diagnostic::at(Path::new(COMMAND_LINE), &settings.text, span, message)
            };
            let Some((key, value)) = arg.split_once('=') else {
                errors.push(
                    at(start..start + arg.len(), format!("`-s {arg}` has no value"))
                        .help("write -s STAGE.PARAM=VALUE, e.g. -s train.epochs=30"),
                );
                continue;
            };
            let Some((stage, param)) = key.trim().split_once('.') else {
                errors.push(
                    at(
                        start..start + key.len(),
                        format!("`{key}` must be \"stage.param\""),
                    )
                    .help(format!(
                        "write -s STAGE.{key}={value}, naming the stage whose param it sets"
                    )),
                );
                continue;
            };
            let parsed = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.to_string()));
            settings.overrides.push(Override {
                stage: stage.to_string(),
                param: param.to_string(),
                value: parsed,
                key_span: start..start + key.len(),
                value_span: start + key.len() + 1..start + arg.len(),
                written: Written::CommandLine,
            });
        }
        if errors.is_empty() {
            Ok(settings)
        } else {
            Err(Errors(errors))
        }
    }

    pub fn is_empty(&self) -> bool {
        self.overrides.is_empty()
    }

    /// The arguments as given, for run records and `compare`.
    pub fn args(&self) -> Vec<String> {
        self.text.lines().map(str::to_string).collect()
    }
}

/// A parsed pipeline file, before validation against a registry.
#[derive(Debug, Clone)]
pub struct PipelineFile {
    pub path: PathBuf,
    pub text: String,
    pub name: String,
    pub seed: u64,
    pub stages: Vec<StageDecl>,
    pub variants: Vec<VariantDecl>,
    /// `[executor] kind = …`: where stages compute unless `--executor` or
    /// `VOLGRASP_EXECUTOR` says otherwise. It never changes a key.
    pub executor: Option<ExecutorKind>,
}

/// A stage ready to run: its typed params (canonical JSON) and where its inputs come from.
#[derive(Clone)]
pub struct PlannedStage {
    pub name: String,
    pub kind: String,
    pub params: serde_json::Value,
    /// (slot, index of the producing stage in [`Plan::stages`], output name)
    pub inputs: Vec<(String, usize, String)>,
    pub stage: Arc<dyn DynStage>,
    /// What an executor that runs stages elsewhere gives it (`--executor slurm`).
    pub resources: Resources,
}

/// `written` (a TOML table of some of the fields) over the kind's `defaults`.
fn resources_over(defaults: Resources, written: &toml::Value) -> Result<Resources, String> {
    let toml::Value::Table(written) = written else {
        return Err(format!("must be a table, not {}", type_name(written)));
    };
    let mut merged = match toml::Value::try_from(defaults) {
        Ok(toml::Value::Table(t)) => t,
        _ => unreachable!("resources serialize to a table"),
    };
    for (key, value) in written {
        merged.insert(key.clone(), value.clone());
    }
    let r: Resources = toml::Value::Table(merged)
        .try_into()
        .map_err(|e: toml::de::Error| e.message().to_string())?;
    if !(r.memory_gb > 0.0 && r.memory_gb.is_finite()) || r.cpus == 0 || r.time_minutes == 0 {
        return Err("`cpus`, `memory_gb` and `time_minutes` must be positive".into());
    }
    Ok(r)
}

/// A param value as a person wrote it: an `f32` param holding 0.4 is stored as the f64
/// 0.4000000059604645, and is shown as 0.4.
pub fn shown(value: &serde_json::Value) -> String {
    fn tidy(value: &serde_json::Value) -> serde_json::Value {
        match value {
            serde_json::Value::Number(n) if n.is_f64() => {
                let x = n.as_f64().unwrap_or(f64::NAN);
                let short = (x as f32) as f64 == x;
                let x = if short {
                    (x as f32).to_string().parse().unwrap_or(x)
                } else {
                    x
                };
                serde_json::Number::from_f64(x).map_or(value.clone(), serde_json::Value::Number)
            }
            serde_json::Value::Array(items) => items.iter().map(tidy).collect(),
            serde_json::Value::Object(map) => map
                .iter()
                .map(|(k, v)| (k.clone(), tidy(v)))
                .collect::<serde_json::Map<_, _>>()
                .into(),
            other => other.clone(),
        }
    }
    tidy(value).to_string()
}

/// A pipeline with one variant applied, its stages in dependency order.
#[derive(Clone)]
pub struct Plan {
    pub pipeline: String,
    pub file: PathBuf,
    pub variant: Option<String>,
    pub seed: u64,
    pub base_dir: PathBuf,
    pub stages: Vec<PlannedStage>,
    /// Whether stages were left out ([`Plan::only`]): the run record then keeps what the
    /// last run recorded of them.
    pub partial: bool,
    /// Stages to compute again although cached (`run --force`); what they feed reruns
    /// only if their outputs come out different.
    pub force: Vec<String>,
    /// `-s stage.param=value` arguments applied after the variant.
    pub settings: Vec<String>,
}

impl Plan {
    pub fn variant_label(&self) -> &str {
        self.variant.as_deref().unwrap_or("base")
    }

    /// The label as a person reads it: with `-s` settings spelled out.
    pub fn display_name(&self) -> String {
        if self.settings.is_empty() {
            return self.variant_label().to_string();
        }
        let variant = variant_of_label(self.variant_label());
        format!("{variant} -s {}", self.settings.join(" -s "))
    }

    pub fn index_of(&self, stage: &str) -> Option<usize> {
        self.stages.iter().position(|s| s.name == stage)
    }

    /// The index of stage `name`, or an error naming the nearest stage.
    pub fn stage_named(&self, name: &str) -> Result<usize, String> {
        self.index_of(name).ok_or_else(|| {
            let names: Vec<&str> = self.stages.iter().map(|s| s.name.as_str()).collect();
            let hint = match crate::diagnostic::nearest(name, &names) {
                Some(best) => format!("did you mean `{best}`?"),
                None => format!("its stages are: {}", names.join(", ")),
            };
            format!(
                "error: no stage `{name}` in pipeline `{}`; {hint}",
                self.pipeline
            )
        })
    }

    /// The plan cut down to `targets` and the stages they need, in the same order; an
    /// unknown name is an error with the nearest stage.
    pub fn only(mut self, targets: &[String]) -> Result<Plan, String> {
        let mut needed = vec![false; self.stages.len()];
        for target in targets {
            needed[self.stage_named(target)?] = true;
        }
        // Stages come in dependency order, so walking back marks every ancestor.
        for i in (0..self.stages.len()).rev() {
            if needed[i] {
                for (_, from, _) in &self.stages[i].inputs {
                    needed[*from] = true;
                }
            }
        }
        let mut new_index = vec![usize::MAX; self.stages.len()];
        let mut kept = Vec::new();
        for (i, mut stage) in std::mem::take(&mut self.stages).into_iter().enumerate() {
            if needed[i] {
                for (_, from, _) in &mut stage.inputs {
                    *from = new_index[*from];
                }
                new_index[i] = kept.len();
                kept.push(stage);
            }
        }
        self.partial |= self.stages.len() != kept.len();
        self.stages = kept;
        Ok(self)
    }
}

/// Errors from loading or validating a pipeline; all of them, not just the first.
#[derive(Debug)]
pub struct Errors(pub Vec<Diagnostic>);

impl std::fmt::Display for Errors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            writeln!(f, "{d}")?;
        }
        if self.0.len() > 1 {
            write!(f, "{} errors", self.0.len())?;
        }
        Ok(())
    }
}

fn spans_of(table: &DeTable, key: &str) -> Option<(Span, Span)> {
    table
        .iter()
        .find(|(k, _)| k.get_ref().as_ref() == key)
        .map(|(k, v)| (k.span(), v.span()))
}

/// Key span, value span and subtable of each entry of `table`, by key: one pass, for the
/// tables of thousands of stages, where a lookup per key would be quadratic.
fn by_key<'a, 'i>(
    table: &'a DeTable<'i>,
) -> HashMap<&'a str, (Span, Span, Option<&'a DeTable<'i>>)> {
    table
        .iter()
        .map(|(k, v)| {
            let sub = match v.get_ref() {
                DeValue::Table(t) => Some(t),
                _ => None,
            };
            (k.get_ref().as_ref(), (k.span(), v.span(), sub))
        })
        .collect()
}

fn subtable<'a, 'i>(table: &'a DeTable<'i>, key: &str) -> Option<&'a DeTable<'i>> {
    table
        .iter()
        .find(|(k, _)| k.get_ref().as_ref() == key)
        .and_then(|(_, v)| match v.get_ref() {
            DeValue::Table(t) => Some(t),
            _ => None,
        })
}

fn type_name(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a float",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "an array",
        toml::Value::Table(_) => "a table",
    }
}

/// Converts a TOML value to the JSON that typed params deserialize from.
pub fn to_json(v: &toml::Value) -> serde_json::Value {
    match v {
        toml::Value::String(s) => serde_json::Value::String(s.clone()),
        toml::Value::Integer(i) => serde_json::Value::from(*i),
        toml::Value::Float(f) => serde_json::Number::from_f64(*f)
            .map_or(serde_json::Value::Null, serde_json::Value::Number),
        toml::Value::Boolean(b) => serde_json::Value::Bool(*b),
        toml::Value::Datetime(d) => serde_json::Value::String(d.to_string()),
        toml::Value::Array(a) => serde_json::Value::Array(a.iter().map(to_json).collect()),
        toml::Value::Table(t) => {
            serde_json::Value::Object(t.iter().map(|(k, v)| (k.clone(), to_json(v))).collect())
        }
    }
}

impl PipelineFile {
    pub fn load(path: &Path) -> Result<Self, Errors> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            Errors(vec![
                Diagnostic::whole_file(path, format!("cannot read pipeline file: {e}"))
                    .help("give the path of a pipeline .toml file, e.g. pipelines/quickstart.toml"),
            ])
        })?;
        Self::parse(path, text)
    }

    pub fn parse(path: &Path, text: String) -> Result<Self, Errors> {
        let mut errors = Vec::new();
        let diag = |span: Span, message: String| Diagnostic::at(path, &text, span, message);
        let doc = match DeTable::parse(&text) {
            Ok(doc) => doc,
            Err(e) => {
                let span = e.span().unwrap_or(0..0);
                let message = format!("invalid TOML: {}", e.message().trim());
                return Err(Errors(vec![diag(span, message)]));
            }
        };
        // The values from the document already parsed (parsing it again was a tenth of a
        // no-op rerun).
        let values = toml::Table::deserialize(toml::de::Deserializer::from(doc.clone()));
        let values: toml::Table = values.map_err(|e| {
            Errors(vec![diag(
                e.span().unwrap_or(0..0),
                e.message().to_string(),
            )])
        })?;
        let doc = doc.get_ref();

        for (key, _) in doc.iter() {
            let k = key.get_ref().as_ref();
            if !SECTIONS.contains(&k) {
                errors
                    .push(diag(key.span(), format!("unknown section `{k}`")).suggest(k, SECTIONS));
            }
        }

        // The name names a folder of run records: a file stem that is not a valid name
        // (spaces, dots, `..`) is made one.
        let mut name: String = path
            .file_stem()
            .map_or("pipeline".into(), |s| s.to_string_lossy().into_owned())
            .chars()
            .map(|c| if valid_name(&c.to_string()) { c } else { '_' })
            .collect();
        for section in SECTIONS {
            if let Some(v) = values.get(section).filter(|v| !v.is_table()) {
                let span = doc
                    .iter()
                    .find(|(k, _)| k.get_ref().as_ref() == section)
                    .map(|(k, _)| k.span())
                    .unwrap_or(0..0);
                errors.push(
                    diag(
                        span,
                        format!("`{section}` must be a table, not {}", type_name(v)),
                    )
                    .help(format!(
                        "write a [{section}] section{}",
                        if ["pipeline", "executor"].contains(&section) {
                            ""
                        } else {
                            ".NAME"
                        }
                    )),
                );
            }
        }
        let mut seed = 0u64;
        if let (Some(table), Some(toml::Value::Table(values))) =
            (subtable(doc, "pipeline"), values.get("pipeline"))
        {
            for (key, value) in values {
                let (kspan, vspan) = spans_of(table, key).unwrap_or_default();
                match (key.as_str(), value) {
                    ("name", toml::Value::String(s)) if valid_name(s) => name = s.clone(),
                    ("name", toml::Value::String(s)) => errors.push(diag(
                        vspan,
                        format!("pipeline name `{s}` must be letters, digits, `_` or `-`"),
                    )),
                    ("seed", toml::Value::Integer(i)) if *i >= 0 => seed = *i as u64,
                    ("seed", toml::Value::Integer(i)) => errors.push(diag(
                        vspan,
                        format!("seed must be a non-negative integer, not {i}"),
                    )),
                    ("seed", v) => errors.push(diag(
                        vspan,
                        format!("seed must be a non-negative integer, not {}", type_name(v)),
                    )),
                    ("name", v) => errors.push(diag(
                        vspan,
                        format!("pipeline name must be a string, not {}", type_name(v)),
                    )),
                    ("description", toml::Value::String(_)) => {}
                    (k, _) => errors.push(
                        diag(kspan, format!("unknown key `{k}` in [pipeline]"))
                            .suggest(k, ["name", "seed", "description"]),
                    ),
                }
            }
        }

        let mut executor = None;
        if let (Some(table), Some(toml::Value::Table(values))) =
            (subtable(doc, "executor"), values.get("executor"))
        {
            for (key, value) in values {
                let (kspan, vspan) = spans_of(table, key).unwrap_or_default();
                match (key.as_str(), value.as_str()) {
                    ("kind", Some("local")) => executor = Some(ExecutorKind::Local),
                    ("kind", Some("slurm")) => executor = Some(ExecutorKind::Slurm),
                    ("kind", _) => errors.push(
                        diag(vspan, format!("executor kind {value} is neither \"local\" nor \"slurm\""))
                            .help("write kind = \"local\" (stages compute in this process) or kind = \"slurm\" (heavy stages are submitted with sbatch)"),
                    ),
                    (k, _) => errors.push(
                        diag(kspan, format!("unknown key `{k}` in [executor]")).suggest(k, ["kind"]),
                    ),
                }
            }
        }

        let mut stages = Vec::new();
        if let (Some(table), Some(values)) = (subtable(doc, "stage"), values.get("stage")) {
            let toml::Value::Table(values) = values else {
                unreachable!("[stage] parsed as a table")
            };
            let entries = by_key(table);
            for (stage_name, value) in values {
                let (name_span, _, st) = entries
                    .get(stage_name.as_str())
                    .cloned()
                    .unwrap_or_default();
                let (Some(st), toml::Value::Table(fields)) = (st, value) else {
                    errors.push(diag(name_span, format!("`stage.{stage_name}` must be a table: write [stage.{stage_name}] and its keys below it")));
                    continue;
                };
                if !valid_name(stage_name) {
                    errors.push(diag(name_span.clone(), format!("stage name `{stage_name}` must be letters, digits, `_` or `-` (no dots)")));
                }
                let mut decl = StageDecl {
                    name: stage_name.clone(),
                    name_span: name_span.clone(),
                    kind: String::new(),
                    kind_span: name_span.clone(),
                    inputs: Vec::new(),
                    params: BTreeMap::new(),
                    resources: None,
                };
                for (key, value) in fields {
                    let (kspan, vspan) = spans_of(st, key).unwrap_or_default();
                    match key.as_str() {
                        "kind" => match value {
                            toml::Value::String(s) => {
                                decl.kind = s.clone();
                                decl.kind_span = vspan;
                            }
                            v => errors.push(diag(vspan, format!("`kind` must be a string naming a stage kind, not {}", type_name(v)))),
                        },
                        "resources" => decl.resources = Some((value.clone(), vspan)),
                        "in" => match (value, subtable(st, "in")) {
                            (toml::Value::Table(inputs), Some(in_table)) => {
                                for (slot, reference) in inputs {
                                    let (slot_span, ref_span) = spans_of(in_table, slot).unwrap_or_default();
                                    match reference {
                                        toml::Value::String(r) => decl.inputs.push(InputDecl::new(slot, r, ref_span, slot_span, false)),
                                        toml::Value::Array(list) if list.iter().all(|v| v.is_str()) => {
                                            for r in list.iter().filter_map(|v| v.as_str()) {
                                                decl.inputs.push(InputDecl::new(slot, r, ref_span.clone(), slot_span.clone(), true));
                                            }
                                        }
                                        v => errors.push(diag(ref_span, format!("input `{slot}` must name a stage as \"stage\" or \"stage.output\", not {}", type_name(v)))),
                                    }
                                }
                            }
                            (v, _) => errors.push(diag(vspan, format!("`in` must be a table such as {{ objects = \"objects\" }}, not {}", type_name(v)))),
                        },
                        _ => {
                            if let Some(f) = non_finite(value) {
                                errors.push(diag(vspan.clone(), format!("param `{key}` of stage `{stage_name}` is {f}; params must be finite numbers")));
                            }
                            decl.params.insert(key.clone(), Param { value: value.clone(), key_span: kspan, value_span: vspan });
                        }
                    }
                }
                if !fields.contains_key("kind") {
                    errors.push(
                        diag(name_span, format!("stage `{stage_name}` has no `kind`"))
                            .help("add a line such as kind = \"scans\" (see `volgrasp kinds`)"),
                    );
                }
                stages.push(decl);
            }
        } else if values.get("stage").is_some() {
            errors.push(diag(
                0..0,
                "`stage` must hold tables: write [stage.NAME] sections".into(),
            ));
        }

        let mut variants = Vec::new();
        if let (Some(table), Some(toml::Value::Table(values))) =
            (subtable(doc, "variant"), values.get("variant"))
        {
            let spans = by_key(table);
            for (variant_name, value) in values {
                let (name_span, _, vt) = spans
                    .get(variant_name.as_str())
                    .cloned()
                    .unwrap_or_default();
                let (Some(vt), toml::Value::Table(entries)) = (vt, value) else {
                    errors.push(diag(
                        name_span,
                        format!(
                            "`variant.{variant_name}` must be a table of \"stage.param\" = value"
                        ),
                    ));
                    continue;
                };
                if !valid_name(variant_name) {
                    errors.push(diag(name_span.clone(), format!("variant name `{variant_name}` must be letters, digits, `_` or `-` (it names a file of run records)")));
                } else if variant_name == "base" {
                    errors.push(diag(name_span.clone(), "`base` names the pipeline without a variant; give this variant another name".into()));
                }
                let overrides = overrides_in(vt, entries, &mut errors, &diag);
                variants.push(VariantDecl {
                    name: variant_name.clone(),
                    name_span,
                    overrides,
                    from_grid: false,
                });
            }
        }

        if let (Some(table), Some(value)) = (subtable(doc, "grid"), values.get("grid")) {
            let entries = value.as_table().expect("sections are checked to be tables");
            let axes = overrides_in(table, entries, &mut errors, &diag);
            variants.extend(grid_variants(&axes, &mut errors, &diag));
        }

        if errors.is_empty() {
            Ok(PipelineFile {
                path: path.to_path_buf(),
                text,
                name,
                seed,
                stages,
                variants,
                executor,
            })
        } else {
            Err(Errors(errors))
        }
    }

    fn diag(&self, span: Span, message: impl Into<String>) -> Diagnostic {
        Diagnostic::at(&self.path, &self.text, span, message)
    }

    pub fn variant_names(&self) -> Vec<&str> {
        self.variants.iter().map(|v| v.name.as_str()).collect()
    }

    /// Checks the whole file (every variant included) against `registry`.
    pub fn check(&self, registry: &Registry) -> Result<(), Errors> {
        let base = self.plan(registry, None);
        let mut errors = match &base {
            Ok(_) => Vec::new(),
            Err(e) => e.0.clone(),
        };
        if let Ok(base) = &base {
            for v in &self.variants {
                match self.plan(registry, Some(&v.name)) {
                    Ok(plan) if !v.from_grid => {
                        errors.extend(self.overrides_nothing(v, base, &plan))
                    }
                    Ok(_) => {}
                    Err(e) => errors.extend(e.0),
                }
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(Errors(errors))
        }
    }

    /// A variant that would run exactly the base pipeline: it has no overrides, or each
    /// sets a param to the value the base already has.
    fn overrides_nothing(&self, v: &VariantDecl, base: &Plan, plan: &Plan) -> Option<Diagnostic> {
        let params = |p: &Plan| -> Vec<serde_json::Value> {
            p.stages.iter().map(|s| s.params.clone()).collect()
        };
        if params(base) != params(plan) {
            return None;
        }
        let message = if v.overrides.is_empty() {
            format!("variant `{}` overrides nothing", v.name)
        } else {
            format!(
                "variant `{}` sets only values the base pipeline already has, so it would run exactly the base",
                v.name
            )
        };
        Some(
            self.diag(v.name_span.clone(), message)
                .help("give it a \"stage.param\" = value that differs from the base, or remove it"),
        )
    }

    /// Resolves the base pipeline or one variant into a runnable plan.
    /// `--variant base` is the base pipeline, as its run records are named.
    pub fn plan(&self, registry: &Registry, variant: Option<&str>) -> Result<Plan, Errors> {
        self.plan_with(registry, variant, &Settings::default())
    }

    /// [`PipelineFile::plan`] with `settings` from the command line applied last. Such a
    /// plan is labelled `VARIANT+HASH` (its run record is its own) and lists the settings.
    pub fn plan_with(
        &self,
        registry: &Registry,
        variant: Option<&str>,
        settings: &Settings,
    ) -> Result<Plan, Errors> {
        let variant = variant.filter(|v| *v != "base");
        let mut errors = Vec::new();
        let mut overrides: Vec<&Override> = match variant {
            None => Vec::new(),
            Some(name) => match self.variants.iter().find(|v| v.name == name) {
                Some(v) => v.overrides.iter().collect(),
                None => {
                    let names = self.variant_names();
                    let mut d = Diagnostic::at(
                        &self.path,
                        &self.text,
                        0..0,
                        format!("no variant `{name}` in this pipeline"),
                    );
                    d = if names.is_empty() {
                        d.help("this file has no [variant.NAME] sections")
                    } else {
                        d.suggest(name, names)
                    };
                    return Err(Errors(vec![d]));
                }
            },
        };
        overrides.extend(&settings.overrides);
        // An override's errors point into what it was written in.
        let at = |o: &Override, span: Span, message: String| match o.written {
            Written::File => self.diag(span, message),
            Written::CommandLine => {
                Diagnostic::at(Path::new(COMMAND_LINE), &settings.text, span, message)
            }
        };
        let stage_names: Vec<&str> = self.stages.iter().map(|s| s.name.as_str()).collect();
        let index: HashMap<&str, usize> = (stage_names.iter().enumerate())
            .map(|(i, name)| (*name, i))
            .collect();

        for o in &overrides {
            if !index.contains_key(o.stage.as_str()) {
                errors.push(
                    at(
                        o,
                        o.key_span.clone(),
                        format!(
                            "variant overrides `{}.{}`, but there is no stage `{}`",
                            o.stage, o.param, o.stage
                        ),
                    )
                    .suggest(&o.stage, stage_names.iter().copied()),
                );
            }
        }

        let mut planned = Vec::new();
        for decl in &self.stages {
            let Some(kind) = registry.get(&decl.kind) else {
                if !decl.kind.is_empty() {
                    errors.push(
                        self.diag(
                            decl.kind_span.clone(),
                            format!("unknown stage kind `{}`", decl.kind),
                        )
                        .suggest(&decl.kind, registry.names()),
                    );
                }
                continue;
            };
            let defaults = kind.default_params();
            let known: Vec<&str> = defaults
                .as_object()
                .map(|m| m.keys().map(String::as_str).collect())
                .unwrap_or_default();
            // Params as written, then the variant's overrides, remembering where each came from.
            let mut raw = serde_json::Map::new();
            // Where each param was written: the file (`None`) or an override.
            let mut origin: BTreeMap<String, (Span, Option<&Override>)> = BTreeMap::new();
            for (key, p) in &decl.params {
                if known.contains(&key.as_str()) {
                    raw.insert(key.clone(), to_json(&p.value));
                    origin.insert(key.clone(), (p.value_span.clone(), None));
                } else {
                    errors.push(
                        self.diag(
                            p.key_span.clone(),
                            format!(
                                "unknown param `{key}` for stage `{}` (kind `{}`)",
                                decl.name, decl.kind
                            ),
                        )
                        .suggest(key, known.iter().copied()),
                    );
                }
            }
            // Resources are no param (they never change a key), but a variant may set them
            // with its params: "train.resources" = { cpus = 8 }, or "train.resources.cpus" = 8.
            let mut resource_overrides = Vec::new();
            for o in overrides.iter().filter(|o| o.stage == decl.name) {
                if o.param == "resources" || o.param.starts_with("resources.") {
                    resource_overrides.push(*o);
                } else if o.param == "kind" || o.param == "in" {
                    errors.push(
                        at(
                            o,
                            o.key_span.clone(),
                            format!("a variant can override params, not `{}`", o.param),
                        )
                        .help("write a second stage instead, or a second pipeline file"),
                    );
                } else if known.contains(&o.param.as_str()) {
                    raw.insert(o.param.clone(), to_json(&o.value));
                    origin.insert(o.param.clone(), (o.value_span.clone(), Some(*o)));
                } else {
                    errors.push(
                        at(
                            o,
                            o.key_span.clone(),
                            format!(
                                "variant overrides `{}.{}`, but kind `{}` has no param `{}`",
                                o.stage, o.param, decl.kind, o.param
                            ),
                        )
                        .suggest(&o.param, known.iter().copied()),
                    );
                }
            }
            let params = match kind.resolve_params(serde_json::Value::Object(raw)) {
                Ok(p) => p,
                Err(e) => {
                    let top = e.path.split(['.', '[']).next().unwrap_or("");
                    let (span, written_in) = origin
                        .get(top)
                        .cloned()
                        .unwrap_or((decl.name_span.clone(), None));
                    let path = if top.is_empty() {
                        String::new()
                    } else {
                        format!(" `{}`", e.path)
                    };
                    let default = defaults.get(top).map(|d| format!("the default is {d}"));
                    let message = format!(
                        "invalid param{path} for stage `{}`: {}",
                        decl.name, e.message
                    );
                    let mut d = match written_in {
                        Some(o) => at(o, span, message),
                        None => self.diag(span, message),
                    };
                    if let Some(default) = default {
                        d = d.help(default);
                    }
                    errors.push(d);
                    continue;
                }
            };

            let slots: Vec<&str> = kind.inputs().iter().map(|s| s.name).collect();
            // A slot that takes a list may take an empty one, or be left out.
            let required = kind.inputs().iter().filter(|s| !s.many).map(|s| s.name);
            for slot in required {
                if !decl.inputs.iter().any(|i| i.slot == slot) {
                    errors.push(
                        self.diag(
                            decl.name_span.clone(),
                            format!(
                                "stage `{}` (kind `{}`) needs input `{slot}`",
                                decl.name, decl.kind
                            ),
                        )
                        .help(format!(
                            "add in = {{ {slot} = \"STAGE\" }} to [stage.{}]",
                            decl.name
                        )),
                    );
                }
            }
            let mut inputs = Vec::new();
            for input in &decl.inputs {
                if !slots.contains(&input.slot.as_str()) {
                    let d = self.diag(
                        input.slot_span.clone(),
                        format!("kind `{}` has no input `{}`", decl.kind, input.slot),
                    );
                    errors.push(if slots.is_empty() {
                        d.help(format!("kind `{}` takes no inputs", decl.kind))
                    } else {
                        d.suggest(&input.slot, slots.iter().copied())
                    });
                    continue;
                }
                let many = kind.inputs().iter().any(|s| s.name == input.slot && s.many);
                if input.listed && !many {
                    errors.push(
                        self.diag(
                            input.span.clone(),
                            format!(
                                "input `{}` of kind `{}` takes one table, not a list",
                                input.slot, decl.kind
                            ),
                        )
                        .help(format!("write {} = \"STAGE\"", input.slot)),
                    );
                    continue;
                }
                let Some(&from) = index.get(input.stage.as_str()) else {
                    errors.push(
                        self.diag(
                            input.span.clone(),
                            format!(
                                "input `{}` names stage `{}`, which does not exist",
                                input.slot, input.stage
                            ),
                        )
                        .suggest(&input.stage, stage_names.iter().copied()),
                    );
                    continue;
                };
                let producer = &self.stages[from];
                let outputs: Vec<&str> = registry
                    .get(&producer.kind)
                    .map(|k| k.outputs().iter().map(|s| s.name).collect())
                    .unwrap_or_default();
                let output = match &input.output {
                    Some(o) if outputs.contains(&o.as_str()) => o.clone(),
                    Some(o) => {
                        errors.push(
                            self.diag(
                                input.span.clone(),
                                format!("stage `{}` has no output `{o}`", producer.name),
                            )
                            .suggest(o, outputs.iter().copied()),
                        );
                        continue;
                    }
                    None => match outputs.first() {
                        Some(o) => o.to_string(),
                        None => continue, // its kind is unknown: reported above
                    },
                };
                let needs = kind.inputs().iter().find(|s| s.name == input.slot);
                let gives = registry
                    .get(&producer.kind)
                    .and_then(|k| k.outputs().iter().find(|s| s.name == output));
                if let (Some(needs), Some(gives)) = (needs, gives)
                    && !needs.columns.is_empty()
                    && !gives.columns.is_empty()
                {
                    let missing: Vec<&str> = (needs.columns.iter())
                        .filter(|c| !gives.columns.contains(c))
                        .copied()
                        .collect();
                    if !missing.is_empty() {
                        errors.push(
                            self.diag(
                                input.span.clone(),
                                format!(
                                    "input `{}` of stage `{}` reads columns {} that `{}.{output}` (kind `{}`) does not have",
                                    input.slot,
                                    decl.name,
                                    missing.iter().map(|c| format!("`{c}`")).collect::<Vec<_>>().join(", "),
                                    producer.name,
                                    producer.kind
                                ),
                            )
                            .help(format!("`{}` takes {}", input.slot, needs.doc)),
                        );
                        continue;
                    }
                }
                inputs.push((input.slot.clone(), from, output));
            }
            const RESOURCES_HELP: &str = "write resources = { job = true, cpus = 4, memory_gb = 16.0, gpus = 0, time_minutes = 120 } (any of these keys)";
            let mut resources = match &decl.resources {
                None => kind.resources(),
                Some((value, span)) => match resources_over(kind.resources(), value) {
                    Ok(r) => r,
                    Err(why) => {
                        errors.push(
                            self.diag(
                                span.clone(),
                                format!("`resources` of stage `{}`: {why}", decl.name),
                            )
                            .help(RESOURCES_HELP),
                        );
                        continue;
                    }
                },
            };
            for o in resource_overrides {
                let value = match o.param.strip_prefix("resources.") {
                    Some(field) => toml::Value::Table(toml::Table::from_iter([(
                        field.to_string(),
                        o.value.clone(),
                    )])),
                    None => o.value.clone(),
                };
                match resources_over(resources, &value) {
                    Ok(r) => resources = r,
                    Err(why) => errors.push(
                        at(
                            o,
                            o.value_span.clone(),
                            format!("`resources` of stage `{}`: {why}", decl.name),
                        )
                        .help(RESOURCES_HELP),
                    ),
                }
            }
            planned.push((
                decl,
                PlannedStage {
                    name: decl.name.clone(),
                    kind: decl.kind.clone(),
                    params,
                    inputs,
                    stage: kind.clone(),
                    resources,
                },
            ));
        }
        if !errors.is_empty() {
            return Err(Errors(errors));
        }

        // Dependency order; a cycle is named stage by stage.
        let mut graph = DiGraph::<usize, ()>::new();
        let nodes: Vec<_> = (0..self.stages.len()).map(|i| graph.add_node(i)).collect();
        for (i, (_, p)) in planned.iter().enumerate() {
            for (_, from, _) in &p.inputs {
                graph.add_edge(nodes[*from], nodes[i], ());
            }
        }
        let order = match petgraph::algo::toposort(&graph, None) {
            Ok(order) => order,
            Err(_) => {
                let mut cycles = petgraph::algo::tarjan_scc(&graph);
                cycles.retain(|c| c.len() > 1 || graph.contains_edge(c[0], c[0]));
                let diags = cycles
                    .into_iter()
                    .map(|mut cycle| {
                        cycle.sort();
                        let names: Vec<&str> = cycle.iter().map(|n| self.stages[graph[*n]].name.as_str()).collect();
                        let first = &self.stages[graph[cycle[0]]];
                        let span = first.inputs.iter().find(|i| names.contains(&i.stage.as_str())).map_or(first.name_span.clone(), |i| i.span.clone());
                        let mut path = names.clone();
                        path.push(names[0]);
                        self.diag(span, format!("stages form a cycle: {}", path.join(" → "))).help("a stage cannot depend on its own output; remove one of these inputs")
                    })
                    .collect();
                return Err(Errors(diags));
            }
        };
        // Re-index inputs to positions in the ordered list.
        let position: Vec<usize> = {
            let mut p = vec![0; order.len()];
            for (k, n) in order.iter().enumerate() {
                p[graph[*n]] = k;
            }
            p
        };
        let mut stages: Vec<Option<PlannedStage>> =
            planned.into_iter().map(|(_, p)| Some(p)).collect();
        let ordered = order
            .iter()
            .map(|n| {
                let mut s = stages[graph[*n]].take().expect("each stage once");
                for input in &mut s.inputs {
                    input.1 = position[input.1];
                }
                s
            })
            .collect();
        let base_dir = self
            .path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        Ok(Plan {
            pipeline: self.name.clone(),
            file: self.path.clone(),
            variant: if settings.is_empty() {
                variant.map(str::to_string)
            } else {
                Some(settings_label(variant, settings))
            },
            seed: self.seed,
            base_dir: if base_dir.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                base_dir
            },
            stages: ordered,
            partial: false,
            force: Vec::new(),
            settings: settings.args(),
        })
    }
}

/// The first non-finite float in `v` (TOML allows `nan` and `inf`; no param means them).
fn non_finite(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => Some(*f),
        toml::Value::Array(a) => a.iter().find_map(non_finite),
        toml::Value::Table(t) => t.values().find_map(non_finite),
        _ => None,
    }
}

/// The label of a plan with `-s` settings: its variant, `+`, and a hash of the settings
/// (so that its run record is its own).
fn settings_label(variant: Option<&str>, settings: &Settings) -> String {
    let hash = blake3::hash(settings.text.as_bytes()).to_hex();
    format!("{}+{}", variant.unwrap_or("base"), &hash[..8])
}

/// The variant a label names: the label less the settings' hash, if it has one.
pub fn variant_of_label(label: &str) -> &str {
    label.split_once('+').map_or(label, |(variant, _)| variant)
}

/// The top-level tables of a pipeline file.
const SECTIONS: [&str; 5] = ["pipeline", "stage", "variant", "grid", "executor"];

/// The most variants one `[grid]` may expand into.
const MAX_GRID_VARIANTS: usize = 1000;

/// The `"stage.param" = value` entries of a `[variant.NAME]` or `[grid]` table.
fn overrides_in(
    table: &DeTable,
    entries: &toml::Table,
    errors: &mut Vec<Diagnostic>,
    diag: &dyn Fn(Span, String) -> Diagnostic,
) -> Vec<Override> {
    let mut overrides = Vec::new();
    for (key, value) in entries {
        let (key_span, value_span) = spans_of(table, key).unwrap_or_default();
        match (key.split_once('.'), value) {
            (Some((stage, param)), _) => overrides.push(Override {
                stage: stage.into(),
                param: param.into(),
                value: value.clone(),
                key_span,
                value_span,
                written: Written::File,
            }),
            // Unquoted dotted keys (scans.views = 1) arrive as a nested table.
            (None, toml::Value::Table(params)) => {
                let inner = subtable(table, key);
                for (param, value) in params {
                    let (k, v) = inner
                        .and_then(|t| spans_of(t, param))
                        .unwrap_or((key_span.clone(), value_span.clone()));
                    overrides.push(Override {
                        stage: key.clone(),
                        param: param.clone(),
                        value: value.clone(),
                        key_span: k,
                        value_span: v,
                        written: Written::File,
                    });
                }
            }
            (None, _) => errors.push(
                diag(key_span, format!("key `{key}` must be \"stage.param\"")).help(format!(
                    "write \"STAGE.{key}\" = ..., naming the stage whose param it sets"
                )),
            ),
        }
    }
    overrides
}

/// `[grid]`: every combination of its lists of values, as variants named by the values
/// (`epochs=20,latent=64`; the stage is named too where two stages share a param name).
fn grid_variants(
    axes: &[Override],
    errors: &mut Vec<Diagnostic>,
    diag: &dyn Fn(Span, String) -> Diagnostic,
) -> Vec<VariantDecl> {
    let mut lists = Vec::new();
    for axis in axes {
        match &axis.value {
            toml::Value::Array(values) if !values.is_empty() => lists.push(values.as_slice()),
            _ => {
                errors.push(
                    diag(
                        axis.value_span.clone(),
                        format!(
                            "`grid` takes a list of values for \"{}.{}\"",
                            axis.stage, axis.param
                        ),
                    )
                    .help("write e.g. \"train.epochs\" = [20, 40, 60]; a list-valued param takes a list of lists"),
                );
                return Vec::new();
            }
        }
    }
    let count = lists.iter().map(|l| l.len()).product::<usize>();
    if axes.is_empty() || count > MAX_GRID_VARIANTS {
        if count > MAX_GRID_VARIANTS {
            errors.push(diag(
                axes[0].key_span.clone(),
                format!("`grid` expands into {count} variants, more than {MAX_GRID_VARIANTS}"),
            ));
        }
        return Vec::new();
    }
    let label = |axis: &Override| {
        let shared = axes.iter().filter(|a| a.param == axis.param).count() > 1;
        if shared {
            format!("{}.{}", axis.stage, axis.param)
        } else {
            axis.param.clone()
        }
    };
    (0..count)
        .map(|mut n| {
            let mut overrides = Vec::new();
            let mut name = Vec::new();
            for (axis, values) in axes.iter().zip(&lists) {
                let value = values[n % values.len()].clone();
                n /= values.len();
                let shown = match &value {
                    toml::Value::String(s) => s.clone(),
                    other => other.to_string(),
                };
                name.push(format!(
                    "{}={}",
                    label(axis),
                    shown.replace(['/', ' '], "_")
                ));
                overrides.push(Override {
                    value,
                    ..axis.clone()
                });
            }
            VariantDecl {
                name: name.join(","),
                name_span: axes[0].key_span.clone(),
                overrides,
                from_grid: true,
            }
        })
        .collect()
}

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

#[cfg(test)]
mod tests {
    #[test]
    fn f32_params_are_shown_as_written() {
        let stored = serde_json::json!({"threshold": 0.4f32 as f64, "views": [1, 2], "m": 0.1});
        assert_eq!(
            super::shown(&stored),
            r#"{"m":0.1,"threshold":0.4,"views":[1,2]}"#
        );
    }
}
