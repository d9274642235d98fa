//! The `objects` stage: object meshes, from the built-in catalogue or a folder of files.

pub mod catalogue;

use std::path::{Path, PathBuf};

use arrow_array::types::{Float64Type, UInt32Type};
use arrow_array::{Float64Array, RecordBatch, StringArray, UInt32Array};
use serde::{Deserialize, Serialize};
use volgrasp_api::files::{self, Listing};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, limits,
    list_column,
};
use volgrasp_geometry::io::{MESH_EXTENSIONS, read_mesh};
use volgrasp_geometry::{Mesh, RepairReport};

/// Where meshes come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Source {
    /// `"builtin"`: the procedural catalogue.
    Named(String),
    /// `{ dir = "meshes" }`: every OBJ/STL/PLY/OFF file under `dir/<category>/`.
    Folder { dir: PathBuf },
}

impl Source {
    /// A named source must be `"builtin"`; `example` shows a folder in the message.
    pub fn check(&self, example: &str) -> Result<(), ParamError> {
        match self {
            Source::Named(name) if name != "builtin" => Err(ParamError::new(
                "source",
                format!("`{name}` is not a source: write \"builtin\" or {{ dir = \"{example}\" }}"),
            )),
            _ => Ok(()),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectsParams {
    /// `"builtin"` (default) or `{ dir = "path" }`, relative to the pipeline file.
    pub source: Source,
    /// Built-in catalogue: objects per category (default 4).
    pub per_category: usize,
    /// Built-in catalogue: which categories (default: all six).
    pub categories: Vec<String>,
    /// Built-in catalogue: segments around round features (default 48).
    pub segments: usize,
    /// Files: multiply coordinates by this to get metres (default 1.0; 0.001 for mm).
    pub scale: f64,
    /// Files: move each mesh's bounding-box centre to the origin (default true; catalogue
    /// parts are always centred).
    pub center: bool,
    /// Files: a file that cannot be read is an error rather than skipped (default false).
    pub strict: bool,
}

impl Default for ObjectsParams {
    fn default() -> Self {
        ObjectsParams {
            source: Source::Named("builtin".into()),
            per_category: 4,
            categories: catalogue::CATEGORIES
                .iter()
                .map(|c| c.name.to_string())
                .collect(),
            segments: 48,
            scale: 1.0,
            center: true,
            strict: false,
        }
    }
}

pub struct Objects;

/// One row of a meshes table (the `objects` stage's output, and any stage's that makes
/// objects other stages can scan and voxelize).
pub struct MeshRow {
    pub id: String,
    pub category: String,
    /// Where the mesh came from (`builtin:<part>`, a file path, …).
    pub origin: String,
    pub mesh: Mesh,
    pub repair: RepairReport,
}

impl Stage for Objects {
    type Params = ObjectsParams;
    const KIND: &'static str = "objects";
    // 2: gaskets thick enough to fill a voxel at 32³.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Object meshes in metres: the built-in catalogue of CAD-like parts in six categories, or a folder of OBJ/STL/PLY/OFF files whose subfolder names are the categories. Junk in files (non-finite vertices, degenerate or duplicate faces) is repaired and counted.";
    const INPUTS: &'static [Slot] = &[];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "meshes",
        "object_id, category, source, vertices (flat xyz, m), triangles (flat indices), volume_m3, repair counts",
    ).with_columns(volgrasp_api::columns::MESHES)];

    fn validate(&self, p: &ObjectsParams) -> Result<(), ParamError> {
        p.source.check("path/to/meshes")?;
        for c in &p.categories {
            if !catalogue::CATEGORIES.iter().any(|k| k.name == c) {
                let names: Vec<_> = catalogue::CATEGORIES.iter().map(|k| k.name).collect();
                return Err(ParamError::new(
                    "categories",
                    format!(
                        "no category `{c}` in the catalogue (it has: {})",
                        names.join(", ")
                    ),
                ));
            }
        }
        if p.segments < 6 {
            return Err(ParamError::new("segments", "needs at least 6 segments"));
        }
        // A part has up to about segments² triangles: 4096 gives meshes of millions.
        limits::at_most("segments", p.segments, 4096, "segments")?;
        limits::at_most(
            "per_category",
            p.per_category,
            100_000,
            "objects per category",
        )?;
        if !(p.scale > 0.0 && p.scale.is_finite()) {
            return Err(ParamError::new(
                "scale",
                format!("{} is not a positive scale", p.scale),
            ));
        }
        Ok(())
    }

    fn external_files(&self, p: &ObjectsParams, base: &Path) -> Result<Vec<PathBuf>, StageError> {
        match &p.source {
            Source::Named(_) => Ok(Vec::new()),
            Source::Folder { dir } => Ok(mesh_listing(&base.join(dir))?.files),
        }
    }

    fn run(
        &self,
        p: &ObjectsParams,
        _inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let entries = match &p.source {
            Source::Named(_) => builtin(p, ctx)?,
            Source::Folder { dir } => from_folder(p, &ctx.base_dir().join(dir), ctx)?,
        };
        let categories: std::collections::BTreeSet<_> =
            entries.iter().map(|e| e.category.as_str()).collect();
        let triangles: usize = entries.iter().map(|e| e.mesh.triangles.len()).sum();
        let summary = format!(
            "{} objects in {} categories, {} triangles",
            entries.len(),
            categories.len(),
            triangles
        );
        Ok(Outputs::new()
            .with("meshes", meshes_table(&entries)?)
            .summary(summary))
    }
}

fn builtin(p: &ObjectsParams, ctx: &Context) -> Result<Vec<MeshRow>, StageError> {
    let mut entries = Vec::new();
    for category in catalogue::CATEGORIES
        .iter()
        .filter(|c| p.categories.iter().any(|n| n == c.name))
    {
        for i in 0..p.per_category {
            ctx.check_cancelled()?;
            let part = category.parts[i % category.parts.len()];
            let id = format!("{}/{part}_{i:03}", category.name);
            let mut mesh = catalogue::build(part, &mut ctx.rng(&[id.as_bytes()]), p.segments);
            let repair = mesh.repair();
            entries.push(MeshRow {
                id,
                category: category.name.into(),
                origin: format!("builtin:{part}"),
                mesh,
                repair,
            });
        }
    }
    Ok(entries)
}

/// Mesh files under `dir`, sorted, so the cache key and the output order are stable, and
/// the entries named like meshes that are not readable files (skipped with a warning).
fn mesh_listing(dir: &Path) -> Result<Listing, StageError> {
    if !dir.is_dir() {
        return Err(StageError::msg(format!(
            "mesh folder `{}` does not exist (set `source = {{ dir = \"...\" }}` to a folder of <category>/<name>.obj|stl|ply|off files, relative to the pipeline file)",
            dir.display()
        )));
    }
    let listing = files::regular_files(dir, |path| {
        path.extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| MESH_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
    });
    if listing.files.is_empty() {
        return Err(StageError::msg(format!(
            "no mesh files in `{}` (expected <category>/<name>.{{{}}}){}",
            dir.display(),
            MESH_EXTENSIONS.join(","),
            listing
                .skipped
                .iter()
                .map(|s| format!("\n  skipped {s}"))
                .collect::<String>()
        )));
    }
    Ok(listing)
}

fn from_folder(p: &ObjectsParams, dir: &Path, ctx: &Context) -> Result<Vec<MeshRow>, StageError> {
    let Listing {
        files,
        skipped: unreadable,
    } = mesh_listing(dir)?;
    if p.strict && !unreadable.is_empty() {
        return Err(StageError::msg(format!(
            "{} (strict = true)",
            unreadable[0]
        )));
    }
    for why in &unreadable {
        ctx.warn(&format!("skipped {why}"));
    }
    let progress = ctx.progress("meshes", files.len() as u64);
    let mut entries = Vec::new();
    let mut skipped = unreadable.len();
    for path in files {
        ctx.check_cancelled()?;
        progress.advance(1);
        let relative = path.strip_prefix(dir).unwrap_or(&path);
        let category = match relative.components().count() {
            1 => "uncategorized".to_string(),
            _ => relative
                .components()
                .next()
                .unwrap()
                .as_os_str()
                .to_string_lossy()
                .into_owned(),
        };
        let id = relative
            .with_extension("")
            .to_string_lossy()
            .replace('\\', "/");
        let mut mesh = match read_mesh(&path) {
            Ok(mesh) => mesh,
            Err(e) if p.strict => return Err(StageError::msg(format!("{e} (strict = true)"))),
            Err(e) => {
                ctx.warn(&format!("skipped {e}"));
                skipped += 1;
                continue;
            }
        };
        let repair = mesh.repair();
        if mesh.is_empty() {
            let message = format!("{}: no usable triangles ({repair})", path.display());
            if p.strict {
                return Err(StageError::msg(message));
            }
            ctx.warn(&format!("skipped {message}"));
            skipped += 1;
            continue;
        }
        if repair.changed_anything() || repair.boundary_edges > 0 {
            ctx.warn(&format!("{}: {repair}", path.display()));
        }
        mesh.scale(p.scale);
        if p.center {
            mesh.center();
        }
        if let Some(problem) = implausible_size(&mesh) {
            let message = format!("{}: {problem}", path.display());
            if p.strict {
                return Err(StageError::msg(message));
            }
            ctx.warn(&format!("skipped {message}"));
            skipped += 1;
            continue;
        }
        if let Some(first) = entries.iter().find(|e: &&MeshRow| e.id == id) {
            let message = format!(
                "{}: object id `{id}` is already taken by {}; rename one of the two files",
                path.display(),
                first.origin
            );
            if p.strict {
                return Err(StageError::msg(message));
            }
            ctx.warn(&format!("skipped {message}"));
            skipped += 1;
            continue;
        }
        entries.push(MeshRow {
            id,
            category,
            origin: relative.to_string_lossy().into_owned(),
            mesh,
            repair,
        });
    }
    if entries.is_empty() {
        return Err(StageError::msg(format!(
            "none of the mesh files in `{}` could be used ({skipped} skipped)",
            dir.display()
        )));
    }
    Ok(entries)
}

/// Objects are metres across; a mesh 10 km across (coordinates near 1e200 from a broken
/// exporter, or millimetres read as metres a million times over) would give infinite
/// volumes and empty scans downstream.
fn implausible_size(mesh: &Mesh) -> Option<String> {
    const LIMIT_M: f64 = 1e4;
    let (lo, hi) = mesh.bounds()?;
    let extent = (0..3).map(|i| hi[i] - lo[i]).fold(0.0, f64::max);
    let far = (0..3)
        .map(|i| lo[i].abs().max(hi[i].abs()))
        .fold(0.0, f64::max);
    (!(extent < LIMIT_M && far < LIMIT_M)).then(|| {
        format!("the mesh spans {extent:.3e} m (coordinates up to {far:.3e}); objects must lie within {LIMIT_M} m (set `scale` if the file is not in metres)")
    })
}

/// The meshes table of `entries`; [`read_meshes`] reads it back.
pub fn meshes_table(entries: &[MeshRow]) -> Result<RecordBatch, StageError> {
    let count = |f: fn(&RepairReport) -> usize| {
        UInt32Array::from_iter_values(entries.iter().map(|e| f(&e.repair) as u32))
    };
    TableBuilder::new()
        .column(
            "object_id",
            StringArray::from_iter_values(entries.iter().map(|e| &e.id)),
        )
        .column(
            "category",
            StringArray::from_iter_values(entries.iter().map(|e| &e.category)),
        )
        .column(
            "source",
            StringArray::from_iter_values(entries.iter().map(|e| &e.origin)),
        )
        .column(
            "vertices",
            list_column::<Float64Type>(
                &entries
                    .iter()
                    .map(|e| e.mesh.flat_vertices())
                    .collect::<Vec<_>>(),
            ),
        )
        .column(
            "triangles",
            list_column::<UInt32Type>(
                &entries
                    .iter()
                    .map(|e| e.mesh.flat_triangles())
                    .collect::<Vec<_>>(),
            ),
        )
        .column(
            "volume_m3",
            Float64Array::from_iter_values(entries.iter().map(|e| e.mesh.signed_volume())),
        )
        .column("nonfinite_vertices", count(|r| r.nonfinite_vertices))
        .column("degenerate_triangles", count(|r| r.degenerate_triangles))
        .column("duplicate_triangles", count(|r| r.duplicate_triangles))
        .column("boundary_edges", count(|r| r.boundary_edges))
        .build()
}

/// Reads the meshes table back: (object_id, category, mesh) per row.
pub fn read_meshes(table: &RecordBatch) -> Result<Vec<(String, String, Mesh)>, StageError> {
    use volgrasp_api::{column, list_values};
    let ids = column::<StringArray>(table, "object_id")?;
    let categories = column::<StringArray>(table, "category")?;
    let vertices = column::<arrow_array::ListArray>(table, "vertices")?;
    let triangles = column::<arrow_array::ListArray>(table, "triangles")?;
    (0..table.num_rows())
        .map(|row| {
            let mesh = Mesh::from_flat(
                list_values::<Float64Type>(vertices, row)?,
                list_values::<UInt32Type>(triangles, row)?,
            )
            .map_err(|e| StageError::msg(format!("object {}: {e}", ids.value(row))))?;
            Ok((
                ids.value(row).to_string(),
                categories.value(row).to_string(),
                mesh,
            ))
        })
        .collect()
}
