//! The AffordPose knowledge base (`kb`) and Chamfer-distance grasp retrieval (`retrieve`).

pub mod affordpose;
pub mod household;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use arrow_array::types::Float64Type;
use arrow_array::{Array, Float64Array, ListArray, RecordBatch, StringArray, UInt32Array};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column,
    list_column, list_values, report,
};
use volgrasp_geometry::align::align;
use volgrasp_geometry::camera::pose_matrix;
use volgrasp_geometry::cloud::{Indexed, chamfer_bounded, sample_grid_surface, sample_surface};
use volgrasp_geometry::{Mesh, Vec3};
use volgrasp_objects::Source;

use crate::affordpose::Interaction;

/// The paper's four task categories and the AffordPose affordance each is made of.
pub const TASKS: &[(&str, &str)] = &[
    ("handle_grasp", "Handle-grasp"),
    ("wrap_grasp", "Wrap-grasp"),
    ("lift", "Lift"),
    ("press", "Press"),
];

/// The task an affordance belongs to, if any (Twist, Support, Pull and Lever are indexed
/// but serve none of the four tasks).
pub fn task_of(affordance: &str) -> Option<&'static str> {
    TASKS
        .iter()
        .find(|(_, a)| *a == affordance)
        .map(|(t, _)| *t)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KbParams {
    /// `"builtin"` (default): the procedural household knowledge base; or `{ dir = "…" }`:
    /// a download of AffordPose (the folder holding `AffordPose/`, or that folder itself).
    pub source: Source,
    /// Built-in: objects per class (default 4).
    pub per_class: usize,
    /// Built-in: segments around round features (default 32).
    pub segments: usize,
    /// Surface points sampled per object (default 2048).
    pub points: usize,
    /// Fraction of each class's objects held out of the index and output as `queries`, for
    /// measuring retrieval (default 0.25; 0 indexes everything).
    pub holdout: f64,
    /// A file that does not parse is an error instead of being skipped (default false).
    pub strict: bool,
}

impl Default for KbParams {
    fn default() -> Self {
        KbParams {
            source: Source::Named("builtin".into()),
            per_class: 4,
            segments: 32,
            points: 2048,
            holdout: 0.25,
            strict: false,
        }
    }
}

pub struct Kb;

struct KbObject {
    id: String,
    class: String,
    mesh: Mesh,
    interactions: Vec<Interaction>,
}

/// Area-uniform samples of each labelled part of `o`.
fn part_samples(o: &KbObject, n: usize, rng: &mut rand_chacha::ChaCha8Rng) -> Vec<(u8, Vec<Vec3>)> {
    o.interactions[0]
        .parts()
        .into_iter()
        .map(|(label, mesh)| (label, sample_surface(&mesh, n, rng)))
        .collect()
}

fn palm_pose(i: &Interaction) -> Isometry3<f64> {
    let [w, x, y, z] = i.palm_rotation;
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    Isometry3::from_parts(Translation3::from(i.palm_translation), rotation)
}

impl Stage for Kb {
    type Params = KbParams;
    const KIND: &'static str = "kb";
    // 3: `parts` covers the held-out queries too. 4: long handles are grasped from the side.
    // 5: nothing is grasped from below, wraps come from the side, a lid is lifted by its knob.
    const VERSION: u32 = 5;
    const DOC: &'static str = "The AffordPose knowledge base: interactions read from the published layout (the built-in household set is written in that format and read back by the same loader), regrouped into the tasks handle_grasp, wrap_grasp, lift and press, with area-uniform surface samples per object and part.";
    const INPUTS: &'static [Slot] = &[];
    const OUTPUTS: &'static [Slot] = &[
        Slot::new(
            "objects",
            "object_id, class, points (flat xyz, m), tasks: the indexed objects",
        ),
        Slot::new(
            "grasps",
            "object_id, class, affordance, task, palm (4x4 object frame, row-major), approach, dofs, contacts (hand vertices within 1 cm of the object)",
        ),
        Slot::new(
            "parts",
            "object_id, label, affordance, points: each labelled part's surface samples, for every object including the held-out queries",
        ),
        Slot::new(
            "queries",
            "the held-out objects as a meshes table (as `objects` outputs; category = class), to scan and retrieve",
        ),
    ];

    fn validate(&self, p: &KbParams) -> Result<(), ParamError> {
        p.source.check("path/to/AffordPose")?;
        if !(0.0..1.0).contains(&p.holdout) {
            return Err(ParamError::new(
                "holdout",
                format!("{} is not a fraction in [0, 1)", p.holdout),
            ));
        }
        if p.points < 16 {
            return Err(ParamError::new("points", "needs at least 16 points"));
        }
        volgrasp_api::limits::at_most("points", p.points, 1_000_000, "points")?;
        Ok(())
    }

    fn external_files(&self, p: &KbParams, base: &Path) -> Result<Vec<PathBuf>, StageError> {
        match &p.source {
            Source::Named(_) => Ok(Vec::new()),
            Source::Folder { dir } => Ok(affordpose::files(&base.join(dir))
                .map_err(|e| StageError::msg(e.to_string()))?
                .0
                .into_iter()
                .map(|(f, _)| f)
                .collect()),
        }
    }

    fn run(&self, p: &KbParams, _: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let dataset = match &p.source {
            Source::Named(_) => {
                // Written to disk and read back, so the loader of real downloads is the one used.
                let dir = tempfile::tempdir()
                    .map_err(|e| StageError::msg(format!("temporary folder: {e}")))?;
                household::write(dir.path(), p.per_class, p.segments, |id| {
                    ctx.rng(&[id.as_bytes()])
                })
                .map_err(|e| {
                    StageError::msg(format!("writing the built-in knowledge base: {e}"))
                })?;
                affordpose::load(dir.path(), true)
            }
            Source::Folder { dir } => affordpose::load(&ctx.base_dir().join(dir), p.strict),
        }
        .map_err(|e| StageError::msg(e.to_string()))?;
        for skipped in &dataset.skipped {
            ctx.warn(&format!("skipped {skipped}"));
        }
        // Interactions of one object share its mesh.
        let mut objects: BTreeMap<(String, String), KbObject> = BTreeMap::new();
        for i in dataset.interactions {
            let key = (i.class_name.clone(), i.object_id.clone());
            let o = objects.entry(key).or_insert_with(|| KbObject {
                id: format!("{}/{}", i.class_name, i.object_id),
                class: i.class_name.clone(),
                mesh: i.object.clone(),
                interactions: Vec::new(),
            });
            o.interactions.push(i);
        }
        let mut by_class: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        let objects: Vec<KbObject> = objects.into_values().collect();
        for (k, o) in objects.iter().enumerate() {
            by_class.entry(o.class.clone()).or_default().push(k);
        }
        let mut held_out = vec![false; objects.len()];
        for (class, members) in &mut by_class {
            let mut n = (members.len() as f64 * p.holdout).round() as usize;
            if p.holdout > 0.0 && members.len() >= 2 {
                n = n.clamp(1, members.len() - 1);
            }
            members.shuffle(&mut ctx.rng(&[b"holdout", class.as_bytes()]));
            members[..n].iter().for_each(|&k| held_out[k] = true);
        }
        let indexed: Vec<&KbObject> = objects
            .iter()
            .zip(&held_out)
            .filter(|(_, h)| !**h)
            .map(|(o, _)| o)
            .collect();
        let queries: Vec<&KbObject> = objects
            .iter()
            .zip(&held_out)
            .filter(|(_, h)| **h)
            .map(|(o, _)| o)
            .collect();
        if indexed.is_empty() {
            return Err(StageError::msg(
                "the knowledge base is empty once held-out objects are removed (lower `holdout`)",
            ));
        }

        let progress = ctx.progress("objects", indexed.len() as u64);
        let sampled: Vec<(Vec<Vec3>, Vec<(u8, Vec<Vec3>)>, Indexed)> = indexed
            .par_iter()
            .map(|o| {
                let mut rng = ctx.rng(&[o.id.as_bytes()]);
                let cloud = sample_surface(&o.mesh, p.points, &mut rng);
                let parts = part_samples(o, p.points / 4, &mut rng);
                // A dense sample finds where the hand touches the object.
                let dense = Indexed::new(sample_surface(&o.mesh, 20_000, &mut rng));
                progress.advance(1);
                (cloud, parts, dense)
            })
            .collect();

        let objects_table = TableBuilder::new()
            .column(
                "object_id",
                StringArray::from_iter_values(indexed.iter().map(|o| &o.id)),
            )
            .column(
                "class",
                StringArray::from_iter_values(indexed.iter().map(|o| &o.class)),
            )
            .column(
                "points",
                list_column::<Float64Type>(
                    &sampled
                        .iter()
                        .map(|s| s.0.iter().flatten().copied().collect())
                        .collect::<Vec<_>>(),
                ),
            )
            .column(
                "tasks",
                StringArray::from_iter_values(indexed.iter().map(|o| {
                    let mut t: Vec<&str> = o
                        .interactions
                        .iter()
                        .filter_map(|i| task_of(&i.affordance))
                        .collect();
                    t.sort();
                    t.dedup();
                    t.join(",")
                })),
            )
            .build()?;

        let mut g = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for (o, s) in indexed.iter().zip(&sampled) {
            for i in &o.interactions {
                let pose = palm_pose(i);
                let contacts: Vec<f64> = i
                    .hand
                    .vertices
                    .iter()
                    .filter(|v| s.2.nearest(v) < 0.01 * 0.01)
                    .flatten()
                    .copied()
                    .collect();
                g.0.push(o.id.clone());
                g.1.push(o.class.clone());
                g.2.push(i.affordance.clone());
                g.3.push(task_of(&i.affordance).unwrap_or("").to_string());
                g.4.push(pose_matrix(&pose).to_vec());
                g.5.push((pose.rotation * nalgebra::Vector3::z()).as_slice().to_vec());
                g.6.push(i.dofs.clone());
                g.7.push(contacts);
            }
        }
        let grasps = TableBuilder::new()
            .column("object_id", StringArray::from(g.0))
            .column("class", StringArray::from(g.1))
            .column("affordance", StringArray::from(g.2))
            .column("task", StringArray::from(g.3))
            .column("palm", list_column::<Float64Type>(&g.4))
            .column("approach", list_column::<Float64Type>(&g.5))
            .column("dofs", list_column::<Float64Type>(&g.6))
            .column("contacts", list_column::<Float64Type>(&g.7))
            .build()?;

        // The held-out objects' parts too: a grasp trial on a query needs the part its task
        // must touch.
        let query_parts: Vec<Vec<(u8, Vec<Vec3>)>> = queries
            .iter()
            .map(|o| part_samples(o, p.points / 4, &mut ctx.rng(&[b"parts", o.id.as_bytes()])))
            .collect();
        let part_rows: Vec<(&str, u8, &Vec<Vec3>)> = indexed
            .iter()
            .zip(sampled.iter().map(|s| &s.1))
            .chain(queries.iter().zip(&query_parts))
            .flat_map(|(o, parts)| parts.iter().map(move |(l, c)| (o.id.as_str(), *l, c)))
            .collect();
        let parts = TableBuilder::new()
            .column(
                "object_id",
                StringArray::from_iter_values(part_rows.iter().map(|r| r.0)),
            )
            .column(
                "label",
                UInt32Array::from_iter_values(part_rows.iter().map(|r| r.1 as u32)),
            )
            .column(
                "affordance",
                StringArray::from_iter_values(
                    part_rows
                        .iter()
                        .map(|r| affordpose::label_name(r.1).unwrap_or("none")),
                ),
            )
            .column(
                "points",
                list_column::<Float64Type>(
                    &part_rows
                        .iter()
                        .map(|r| r.2.iter().flatten().copied().collect())
                        .collect::<Vec<_>>(),
                ),
            )
            .build()?;

        let queries_table = volgrasp_objects::meshes_table(
            &queries
                .iter()
                .map(|o| volgrasp_objects::MeshRow {
                    id: o.id.clone(),
                    category: o.class.clone(),
                    origin: format!("affordpose:{}", o.id),
                    mesh: o.mesh.clone(),
                    repair: Default::default(),
                })
                .collect::<Vec<_>>(),
        )?;

        let summary = format!(
            "{} objects in {} classes indexed with {} grasps ({} held out as queries, {} files skipped)",
            indexed.len(),
            by_class.len(),
            grasps.num_rows(),
            queries.len(),
            dataset.skipped.len()
        );
        Ok(Outputs::new()
            .with("objects", objects_table)
            .with("grasps", grasps)
            .with("parts", parts)
            .with("queries", queries_table)
            .summary(summary))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Alignment {
    /// Principal axes with four sign hypotheses, each refined by ICP.
    PcaIcp,
    /// Compare the clouds as they are.
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scale {
    /// Compare in metres: size and volume count.
    Metric,
    /// Scale each knowledge-base cloud to the query's RMS radius first: shape only.
    Normalized,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetrieveParams {
    /// Tasks to retrieve a grasp for (default: all four).
    pub tasks: Vec<String>,
    /// Matches kept per query and task (default 5).
    pub top_k: usize,
    /// Points sampled from each query's surface voxels (default 2048).
    pub points: usize,
    /// `"pca_icp"` (default) or `"none"`.
    pub alignment: Alignment,
    /// ICP iterations per hypothesis (default 10).
    pub icp_iterations: usize,
    /// `"metric"` (default) or `"normalized"`.
    pub scale: Scale,
    /// With a reconstructions table as queries: the method whose grids to retrieve with
    /// (required when the table holds several).
    pub method: Option<String>,
    /// With a reconstructions table as queries: the number of views whose grids to
    /// retrieve with (required when the table holds several).
    pub views: Option<u32>,
}

impl Default for RetrieveParams {
    fn default() -> Self {
        RetrieveParams {
            tasks: TASKS.iter().map(|(t, _)| t.to_string()).collect(),
            top_k: 5,
            points: 2048,
            alignment: Alignment::PcaIcp,
            icp_iterations: 10,
            scale: Scale::Metric,
            method: None,
            views: None,
        }
    }
}

pub struct Retrieve;

/// One query object: its id, category and surface cloud.
struct Query {
    id: String,
    category: String,
    cloud: Indexed,
}

/// One query per object of `table` (a `voxels` or `partials` output, or a
/// reconstruction): the union of its rows, so several partial views form one query.
/// The rows of a reconstructions table that `method` and `views` select. A table of
/// several methods or view counts needs the choice: uniting them would mix methods.
fn selected_rows(table: &RecordBatch, p: &RetrieveParams) -> Result<Vec<bool>, StageError> {
    let mut keep = vec![true; table.num_rows()];
    let choices: [(&str, Option<String>); 2] = [
        ("method", p.method.clone()),
        ("views", p.views.map(|v| v.to_string())),
    ];
    for (name, chosen) in choices {
        let Some(column) = table.column_by_name(name) else {
            if let Some(chosen) = chosen {
                return Err(StageError::msg(format!(
                    "`{name} = {chosen}` selects among a reconstructions table's rows, but the queries table has no `{name}` column"
                )));
            }
            continue;
        };
        let values: Vec<String> = if let Some(a) = column.as_any().downcast_ref::<StringArray>() {
            a.iter()
                .map(|v| v.unwrap_or_default().to_string())
                .collect()
        } else if let Some(a) = column.as_any().downcast_ref::<UInt32Array>() {
            a.iter()
                .map(|v| v.unwrap_or_default().to_string())
                .collect()
        } else {
            return Err(StageError::msg(format!(
                "the queries' `{name}` column is neither text nor a count"
            )));
        };
        let distinct: std::collections::BTreeSet<&str> =
            values.iter().map(|v| v.as_str()).collect();
        let listed = distinct.iter().copied().collect::<Vec<_>>().join(", ");
        match chosen {
            Some(chosen) if !distinct.contains(chosen.as_str()) => {
                return Err(StageError::msg(format!(
                    "`{name} = {chosen}` matches no query row (the queries hold {name} {listed})"
                )));
            }
            Some(chosen) => {
                for (k, v) in keep.iter_mut().zip(&values) {
                    *k &= *v == chosen;
                }
            }
            None if distinct.len() > 1 => {
                return Err(StageError::msg(format!(
                    "the queries hold several values of `{name}` ({listed}); choose one with `{name} = ...` (their grids would otherwise be united into one)"
                )));
            }
            None => {}
        }
    }
    Ok(keep)
}

fn queries(
    table: &RecordBatch,
    p: &RetrieveParams,
    ctx: &Context,
) -> Result<Vec<Query>, StageError> {
    let points = p.points;
    let keep = selected_rows(table, p)?;
    Ok(volgrasp_voxels::grids_by_object_where(table, |r| keep[r])?
        .into_iter()
        .filter_map(|(id, (category, spec, grid))| {
            let cloud = sample_grid_surface(&grid, &spec, points, &mut ctx.rng(&[id.as_bytes()]));
            if cloud.is_empty() {
                ctx.warn(&format!("query `{id}` has an empty grid and is left out"));
                return None;
            }
            Some(Query {
                id,
                category,
                cloud: Indexed::new(cloud),
            })
        })
        .collect())
}

fn rms_radius(points: &[Vec3]) -> f64 {
    let n = points.len().max(1) as f64;
    let c = [0, 1, 2].map(|k| points.iter().map(|p| p[k]).sum::<f64>() / n);
    (points
        .iter()
        .map(|p| (0..3).map(|k| (p[k] - c[k]).powi(2)).sum::<f64>())
        .sum::<f64>()
        / n)
        .sqrt()
}

/// The best transform of `kb` onto `query` and the Chamfer distance after it; `None` if
/// it cannot beat `bound` (the exact best match with early termination).
pub fn match_one(
    query: &Indexed,
    kb: &Indexed,
    alignment: Alignment,
    icp_iterations: usize,
    bound: f64,
) -> Option<(Isometry3<f64>, f64)> {
    match alignment {
        Alignment::None => chamfer_bounded(query, kb, &Isometry3::identity(), bound)
            .map(|d| (Isometry3::identity(), d)),
        Alignment::PcaIcp => align(query, kb, icp_iterations, bound),
    }
}

impl Stage for Retrieve {
    type Params = RetrieveParams;
    const KIND: &'static str = "retrieve";
    // 2: Chamfer sums add the nearest distances in tree order; ICP runs on patches of
    // points in tree order.
    // 3: a reconstructions table is filtered by `method` and `views`, never united across them.
    const VERSION: u32 = 3;
    const DOC: &'static str = "For each query object (any voxel grids: ground truth, partial views, reconstructions) and task, the Chamfer distance of eq. 6 (sums of squared nearest-neighbour distances both ways) to every knowledge-base object offering that task, after rigid alignment; the top-k with the grasp carried into the query's frame. Queries whose category is a knowledge-base class also give retrieval accuracy.";
    const INPUTS: &'static [Slot] = &[
        Slot::new(
            "queries",
            "a grids table (`voxels`, `partials`, or a reconstruction); rows of one object are united (of a reconstructions table, those of the chosen `method` and `views`)",
        ),
        Slot::new("kb", "the `objects` output of a `kb` stage"),
        Slot::new("grasps", "the `grasps` output of the same `kb` stage"),
    ];
    const OUTPUTS: &'static [Slot] = &[
        Slot::new(
            "matches",
            "query_id, query_category, task, rank, kb_object, kb_class, chamfer (m², eq. 6), scale (kb cloud scale factor; 1 for metric), transform (scaled kb to query, 4x4), palm (transferred, 4x4), dofs",
        ),
        Slot::new(
            "accuracy",
            "class, queries, top1, top5, chance_top1, chance_top5 (queries whose category is a kb class; `all` pools them)",
        ),
    ];

    fn validate(&self, p: &RetrieveParams) -> Result<(), ParamError> {
        for t in &p.tasks {
            if task_of_name(t).is_none() {
                return Err(ParamError::new(
                    "tasks",
                    format!(
                        "no task `{t}` (tasks: {})",
                        TASKS.iter().map(|t| t.0).collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
        }
        if p.top_k == 0 {
            return Err(ParamError::new("top_k", "must keep at least one match"));
        }
        if p.points < 16 {
            return Err(ParamError::new("points", "needs at least 16 points"));
        }
        volgrasp_api::limits::at_most("points", p.points, 1_000_000, "points")?;
        Ok(())
    }

    fn report(
        &self,
        _: &RetrieveParams,
        results: &report::Results,
    ) -> Result<report::Exhibits, StageError> {
        let accuracy = results.output("accuracy")?;
        let classes = column::<StringArray>(&accuracy, "class")?;
        let bars = |name: &str, values: &[f64]| {
            let points = (0..accuracy.num_rows())
                .map(|r| report::Point::bar(classes.value(r), 100.0 * values[r]))
                .collect();
            report::Series::new(name, points)
        };
        let [top1, top5, chance1] =
            ["top1", "top5", "chance_top1"].map(|c| report::numbers(&accuracy, c));
        let mut chance = bars("chance, top-1", &chance1?);
        chance.reference = true;
        Ok(report::Exhibits {
            charts: vec![report::Chart {
                title: "Retrieval: the nearest knowledge-base object's class is the query's".into(),
                x_label: "class".into(),
                y_label: "queries %".into(),
                style: report::ChartStyle::Bars,
                series: vec![bars("top-1", &top1?), bars("top-5", &top5?), chance],
                y_range: Some((0.0, 100.0)),
            }],
            pictures: Vec::new(),
        })
    }

    fn run(
        &self,
        p: &RetrieveParams,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let queries = queries(inputs.get("queries")?, p, ctx)?;
        let kb = inputs.get("kb")?;
        let kb_ids = column::<StringArray>(kb, "object_id")?;
        let kb_classes = column::<StringArray>(kb, "class")?;
        let kb_points = column::<ListArray>(kb, "points")?;
        let clouds: Vec<Indexed> = (0..kb.num_rows())
            .map(|r| {
                Ok(Indexed::new(
                    list_values::<Float64Type>(kb_points, r)?
                        .chunks_exact(3)
                        .map(|c| [c[0], c[1], c[2]])
                        .collect(),
                ))
            })
            .collect::<Result<_, StageError>>()?;
        let grasps = inputs.get("grasps")?;
        let g_ids = column::<StringArray>(grasps, "object_id")?;
        let g_tasks = column::<StringArray>(grasps, "task")?;
        let g_palms = column::<ListArray>(grasps, "palm")?;
        let g_dofs = column::<ListArray>(grasps, "dofs")?;
        // (kb object, task) → grasp row
        let mut grasp_of: HashMap<(&str, &str), usize> = HashMap::new();
        for r in 0..grasps.num_rows() {
            grasp_of
                .entry((g_ids.value(r), g_tasks.value(r)))
                .or_insert(r);
        }

        let progress = ctx.progress("queries", queries.len() as u64);
        // Every (query, kb object) pair once; tasks only filter the candidates.
        let scored: Vec<Vec<Scored>> = queries
            .par_iter()
            .map(|q| {
                ctx.check_cancelled()?;
                let mut row: Vec<Scored> = clouds
                    .iter()
                    .enumerate()
                    .map(|(k, c)| {
                        let factor = match p.scale {
                            Scale::Metric => 1.0,
                            Scale::Normalized => {
                                rms_radius(&q.cloud.points) / rms_radius(&c.points).max(1e-12)
                            }
                        };
                        let scaled;
                        let candidate = if factor == 1.0 {
                            c
                        } else {
                            scaled = Indexed::new(
                                c.points.iter().map(|x| x.map(|v| v * factor)).collect(),
                            );
                            &scaled
                        };
                        let (t, d) = match_one(
                            &q.cloud,
                            candidate,
                            p.alignment,
                            p.icp_iterations,
                            f64::INFINITY,
                        )
                        .expect("an unbounded match");
                        (k, t, d, factor)
                    })
                    .collect();
                row.sort_by(|a, b| a.2.total_cmp(&b.2).then(a.0.cmp(&b.0)));
                progress.advance(1);
                Ok(row)
            })
            .collect::<Result<_, StageError>>()?;

        let mut m = Matches::default();
        for (q, row) in queries.iter().zip(&scored) {
            for task in &p.tasks {
                let candidates = row
                    .iter()
                    .filter(|(k, ..)| grasp_of.contains_key(&(kb_ids.value(*k), task.as_str())));
                for (rank, (k, t, d, factor)) in candidates.take(p.top_k).enumerate() {
                    let g = grasp_of[&(kb_ids.value(*k), task.as_str())];
                    let palm = transfer(list_values::<Float64Type>(g_palms, g)?, t, *factor);
                    let dofs = list_values::<Float64Type>(g_dofs, g)?.to_vec();
                    m.push(
                        q,
                        task,
                        rank,
                        kb_ids.value(*k),
                        kb_classes.value(*k),
                        *d,
                        *factor,
                        pose_matrix(t),
                        palm,
                        dofs,
                    );
                }
            }
        }
        let accuracy = accuracy(&queries, &scored, kb_classes)?;
        let all = (0..accuracy.num_rows()).find(|&r| {
            column::<StringArray>(&accuracy, "class")
                .map(|c| c.value(r) == "all")
                .unwrap_or(false)
        });
        let summary = match all {
            Some(r) => format!(
                "{} queries × {} tasks against {} kb objects; class top-1 {:.0}% (chance {:.0}%), top-5 {:.0}%",
                queries.len(),
                p.tasks.len(),
                clouds.len(),
                100.0 * column::<Float64Array>(&accuracy, "top1")?.value(r),
                100.0 * column::<Float64Array>(&accuracy, "chance_top1")?.value(r),
                100.0 * column::<Float64Array>(&accuracy, "top5")?.value(r)
            ),
            None => format!(
                "{} queries × {} tasks against {} kb objects",
                queries.len(),
                p.tasks.len(),
                clouds.len()
            ),
        };
        Ok(Outputs::new()
            .with("matches", m.table()?)
            .with("accuracy", accuracy)
            .summary(summary))
    }
}

fn task_of_name(task: &str) -> Option<&'static str> {
    TASKS.iter().find(|(t, _)| *t == task).map(|(t, _)| *t)
}

#[derive(Default)]
struct Matches {
    query: Vec<String>,
    category: Vec<String>,
    task: Vec<String>,
    rank: Vec<u32>,
    kb_object: Vec<String>,
    kb_class: Vec<String>,
    chamfer: Vec<f64>,
    scale: Vec<f64>,
    transform: Vec<Vec<f64>>,
    palm: Vec<Vec<f64>>,
    dofs: Vec<Vec<f64>>,
}

impl Matches {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        q: &Query,
        task: &str,
        rank: usize,
        kb_object: &str,
        kb_class: &str,
        chamfer: f64,
        scale: f64,
        transform: [f64; 16],
        palm: [f64; 16],
        dofs: Vec<f64>,
    ) {
        self.query.push(q.id.clone());
        self.category.push(q.category.clone());
        self.task.push(task.to_string());
        self.rank.push(rank as u32 + 1);
        self.kb_object.push(kb_object.to_string());
        self.kb_class.push(kb_class.to_string());
        self.chamfer.push(chamfer);
        self.scale.push(scale);
        self.transform.push(transform.to_vec());
        self.palm.push(palm.to_vec());
        self.dofs.push(dofs);
    }

    fn table(self) -> Result<RecordBatch, StageError> {
        TableBuilder::new()
            .column("query_id", StringArray::from(self.query))
            .column("query_category", StringArray::from(self.category))
            .column("task", StringArray::from(self.task))
            .column("rank", UInt32Array::from(self.rank))
            .column("kb_object", StringArray::from(self.kb_object))
            .column("kb_class", StringArray::from(self.kb_class))
            .column("chamfer", Float64Array::from(self.chamfer))
            .column("scale", Float64Array::from(self.scale))
            .column("transform", list_column::<Float64Type>(&self.transform))
            .column("palm", list_column::<Float64Type>(&self.palm))
            .column("dofs", list_column::<Float64Type>(&self.dofs))
            .build()
    }
}

/// (kb object index, transform of the scaled kb cloud onto the query, Chamfer, scale)
type Scored = (usize, Isometry3<f64>, f64, f64);

/// A palm pose (4x4 row-major, kb object frame) carried into the query's frame: the kb
/// object is scaled by `factor`, then moved by `t`. The palm turns with the object; it
/// is not itself scaled.
pub fn transfer(palm: &[f64], t: &Isometry3<f64>, factor: f64) -> [f64; 16] {
    let palm = nalgebra::Matrix4::from_row_slice(palm);
    let position = t * Point3::new(
        palm[(0, 3)] * factor,
        palm[(1, 3)] * factor,
        palm[(2, 3)] * factor,
    );
    let rotation = t.rotation.to_rotation_matrix().matrix() * palm.fixed_view::<3, 3>(0, 0);
    let mut out = nalgebra::Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation);
    out[(0, 3)] = position.x;
    out[(1, 3)] = position.y;
    out[(2, 3)] = position.z;
    std::array::from_fn(|i| out[(i / 4, i % 4)])
}

/// Probability that `k` draws without replacement from `n` objects, `hits` of them of the
/// right class, include at least one of that class.
fn chance_in_top(k: usize, hits: usize, n: usize) -> f64 {
    let mut miss = 1.0;
    for i in 0..k.min(n) {
        miss *= (n - hits).saturating_sub(i) as f64 / (n - i) as f64;
    }
    1.0 - miss
}

/// Class accuracy of the nearest knowledge-base objects, per query class and pooled.
fn accuracy(
    queries: &[Query],
    scored: &[Vec<Scored>],
    kb_classes: &StringArray,
) -> Result<RecordBatch, StageError> {
    let n = kb_classes.len();
    let count = |class: &str| (0..n).filter(|&k| kb_classes.value(k) == class).count();
    let mut per_class: BTreeMap<String, (usize, usize, usize, f64, f64)> = BTreeMap::new();
    for (q, row) in queries.iter().zip(scored) {
        let hits = count(&q.category);
        if hits == 0 {
            continue; // the query's class is not in the knowledge base: no right answer
        }
        let top1 = kb_classes.value(row[0].0) == q.category;
        let top5 = row
            .iter()
            .take(5)
            .any(|(k, ..)| kb_classes.value(*k) == q.category);
        let e = per_class.entry(q.category.clone()).or_default();
        e.0 += 1;
        e.1 += top1 as usize;
        e.2 += top5 as usize;
        e.3 += hits as f64 / n as f64;
        e.4 += chance_in_top(5, hits, n);
    }
    let total = per_class.values().fold((0, 0, 0, 0.0, 0.0), |a, e| {
        (a.0 + e.0, a.1 + e.1, a.2 + e.2, a.3 + e.3, a.4 + e.4)
    });
    if total.0 > 0 {
        per_class.insert("all".into(), total);
    }
    let rows: Vec<_> = per_class.into_iter().collect();
    let frac = |f: fn(&(usize, usize, usize, f64, f64)) -> f64| {
        Float64Array::from_iter_values(rows.iter().map(|(_, e)| f(e) / e.0 as f64))
    };
    TableBuilder::new()
        .column(
            "class",
            StringArray::from_iter_values(rows.iter().map(|r| &r.0)),
        )
        .column(
            "queries",
            UInt32Array::from_iter_values(rows.iter().map(|r| r.1.0 as u32)),
        )
        .column("top1", frac(|e| e.1 as f64))
        .column("top5", frac(|e| e.2 as f64))
        .column("chance_top1", frac(|e| e.3))
        .column("chance_top5", frac(|e| e.4))
        .build()
}

/// Applies a 4x4 row-major transform to a point (for tests and readers of `transform`).
pub fn transform_point(t: &[f64], p: Vec3) -> Vec3 {
    let m = nalgebra::Matrix4::from_row_slice(t);
    let q = m.transform_point(&Point3::new(p[0], p[1], p[2]));
    [q.x, q.y, q.z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Moves a mesh rigidly.
    fn moved(mesh: &Mesh, t: &Isometry3<f64>) -> Mesh {
        let mut m = mesh.clone();
        m.map_vertices(|v| {
            let p = t * Point3::from(v);
            [p.x, p.y, p.z]
        });
        m
    }

    #[test]
    fn alignment_recovers_a_posed_kb_object_and_the_grasp_lands_on_the_same_part() {
        for (class, seed) in [("mug", 1u64), ("drill", 2), ("spray", 3), ("hammer", 4)] {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let parts = household::build(class, &mut rng, 32);
            let interaction = household::interactions(class, "x", &parts)
                .into_iter()
                .next()
                .unwrap();
            let axis = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ) * 2.5;
            let truth = Isometry3::new(Vector3::new(0.05, -0.02, 0.1), axis);
            let kb = Indexed::new(sample_surface(&interaction.object, 2048, &mut rng));
            let scene = moved(&interaction.object, &truth);
            let query = Indexed::new(sample_surface(&scene, 2048, &mut rng));
            let (found, _) = align(&query, &kb, 20, f64::INFINITY).unwrap();
            let angle = (found.rotation.inverse() * truth.rotation)
                .angle()
                .to_degrees();
            let offset = (found.translation.vector - truth.translation.vector).norm();
            // Tolerance: 6° and 5 mm (the spray bottle is nearly symmetric about its axis).
            assert!(
                angle < 6.0 && offset < 0.005,
                "{class}: {angle:.2}° and {:.1} mm off",
                offset * 1e3
            );

            // The grasp moves with the object: its palm ends up facing the same part.
            let palm = pose_matrix(&palm_pose(&interaction));
            let transferred = transfer(&palm, &found, 1.0);
            let expected = transfer(&palm, &truth, 1.0);
            let (a, b) = (
                [transferred[3], transferred[7], transferred[11]],
                [expected[3], expected[7], expected[11]],
            );
            let miss = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
            assert!(miss < 0.01, "{class}: palm lands {:.1} mm away", miss * 1e3);
            // The part nearest the palm is the same in the posed object as in the original.
            let nearest_label = |p: Vec3, mesh: &Mesh| {
                let (i, _) = Indexed::new(mesh.vertices.clone()).nearest_index(&p);
                interaction.labels[i]
            };
            let original = [palm[3], palm[7], palm[11]];
            assert_eq!(
                nearest_label(a, &scene),
                nearest_label(original, &interaction.object),
                "{class}: the grasp left its part"
            );
        }
    }

    #[test]
    fn a_scaled_transfer_moves_the_palm_but_does_not_scale_its_rotation() {
        let palm = pose_matrix(&Isometry3::new(
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
        ));
        let t = Isometry3::new(
            Vector3::new(0.0, 0.5, 0.0),
            Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let out = transfer(&palm, &t, 2.0);
        // (0.1, 0, 0) scaled to (0.2, 0, 0), turned 90° about z to (0, 0.2, 0), moved by 0.5 in y.
        assert!(
            (out[3]).abs() < 1e-12 && (out[7] - 0.7).abs() < 1e-12 && out[11].abs() < 1e-12,
            "{out:?}"
        );
        let r = nalgebra::Matrix3::new(
            out[0], out[1], out[2], out[4], out[5], out[6], out[8], out[9], out[10],
        );
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn chance_of_a_hit_in_the_top_k() {
        assert!((chance_in_top(1, 3, 30) - 0.1).abs() < 1e-12);
        assert!((chance_in_top(5, 1, 10) - 0.5).abs() < 1e-12);
        assert_eq!(chance_in_top(5, 0, 10), 0.0);
    }
}
