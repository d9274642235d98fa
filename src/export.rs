//! `volgrasp export`: one object's grid as a mesh (PLY/OBJ) or `.binvox`, one view's depth
//! image as a 16-bit PNG, or a grasp for a robot (JSON) or to look at (OBJ/PLY).

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use arrow_array::types::Float32Type;
use arrow_array::{ListArray, RecordBatch, StringArray, UInt32Array};
use volgrasp_api::{column, list_values};
use volgrasp_geometry::export::{grid_to_mesh, write_binvox, write_depth_png};
use volgrasp_geometry::io::{write_obj, write_ply};

/// Writes `object` (and `view`, for per-view tables) of `table` to `out`; the format is the
/// extension of `out`. Returns a line describing what was written.
pub fn export(
    table: &RecordBatch,
    object: &str,
    view: Option<u32>,
    out: &Path,
) -> Result<String, String> {
    let ids = column::<StringArray>(table, "object_id").map_err(|e| e.to_string())?;
    // Per-view tables (scans, partials) have a `view` column; reconstructions one row per
    // view count (`views`). `--view` picks the row in either.
    let (counts, label) = match table.column_by_name("view") {
        Some(c) => (Some(c), "view"),
        None => (table.column_by_name("views"), "view count"),
    };
    let counts = counts.and_then(|c| c.as_any().downcast_ref::<UInt32Array>());
    let rows: Vec<usize> = (0..table.num_rows())
        .filter(|&r| ids.value(r) == object)
        .collect();
    if rows.is_empty() {
        let some: Vec<&str> = (0..table.num_rows().min(5)).map(|r| ids.value(r)).collect();
        return Err(format!(
            "no object `{object}` in this output (objects include: {})",
            some.join(", ")
        ));
    }
    let listed = |v: &UInt32Array| {
        let all: Vec<String> = rows.iter().map(|&r| v.value(r).to_string()).collect();
        all.join(", ")
    };
    let row = match (counts, view) {
        (Some(v), Some(want)) => *rows.iter().find(|&&r| v.value(r) == want).ok_or_else(|| {
            format!(
                "object `{object}` has no {label} {want} in this output (it has {})",
                listed(v)
            )
        })?,
        (Some(v), None) if rows.len() > 1 => {
            return Err(format!(
                "this output has `{object}` at {label}s {}: pick one with --view N",
                listed(v)
            ));
        }
        (None, Some(_)) => {
            return Err(
                "this output has one row per object, not per view: leave out --view".to_string(),
            );
        }
        _ => rows[0],
    };
    let extension = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let file = File::create(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut w = BufWriter::new(file);
    let io = |e: std::io::Error| format!("{}: {e}", out.display());
    match extension.as_str() {
        "ply" | "obj" | "binvox" => {
            let grid = volgrasp_voxels::read_grid(table, row).map_err(|e| e.to_string())?;
            let spec = *volgrasp_voxels::grid_specs(table)
                .map_err(|e| e.to_string())?
                .get(object)
                .expect("row exists");
            if extension == "binvox" {
                write_binvox(&grid, &spec, &mut w).map_err(io)?;
                return Ok(format!(
                    "wrote {} ({}³ grid, {} occupied voxels)",
                    out.display(),
                    grid.size(),
                    grid.count()
                ));
            }
            let mesh = grid_to_mesh(&grid, &spec);
            if extension == "ply" {
                write_ply(&mesh, &mut w)
            } else {
                write_obj(&mesh, &mut w)
            }
            .map_err(io)?;
            Ok(format!(
                "wrote {} ({} triangles, metres, object frame)",
                out.display(),
                mesh.triangles.len()
            ))
        }
        "png" => {
            let depth = column::<ListArray>(table, "depth").map_err(|_| "this output has no depth images: set `keep_depth = true` on the scans stage and rerun".to_string())?;
            let width = column::<UInt32Array>(table, "width")
                .map_err(|e| e.to_string())?
                .value(row) as usize;
            let height = column::<UInt32Array>(table, "height")
                .map_err(|e| e.to_string())?
                .value(row) as usize;
            let values = list_values::<Float32Type>(depth, row).map_err(|e| e.to_string())?;
            write_depth_png(values, width, height, &mut w).map_err(|e| e.to_string())?;
            Ok(format!(
                "wrote {} ({width}x{height}, 16-bit depth in millimetres)",
                out.display()
            ))
        }
        other => Err(format!(
            "cannot export to `.{other}`: use .ply, .obj or .binvox for grids, .png for depth images"
        )),
    }
}

/// Writes one grasp of a `grasp.eval` `grasps` table; `objects` is that stage's meshes
/// table, for the object the hand holds.
pub fn export_grasp(
    grasps: &RecordBatch,
    objects: &RecordBatch,
    (object, task, method): (&str, &str, &str),
    out: &Path,
) -> Result<String, String> {
    let meshes = volgrasp_objects::read_meshes(objects).map_err(|e| e.to_string())?;
    let (_, _, mesh) = meshes
        .iter()
        .find(|(id, ..)| id == object)
        .ok_or_else(|| format!("no object `{object}` among the grasped objects"))?;
    volgrasp_grasp::export::write_grasp(grasps, mesh, (object, task, method), out)
}
