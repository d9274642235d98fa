//! A grasp for a robot: the palm pose, the SDH's joint angles by URDF name and the approach
//! direction as JSON, or the posed hand together with the object as one mesh.

use std::io::Write;
use std::path::Path;

use arrow_array::types::Float64Type;
use arrow_array::{ListArray, RecordBatch, StringArray};
use volgrasp_api::{column, list_values};
use volgrasp_geometry::Mesh;
use volgrasp_geometry::io::{write_obj, write_ply};

use crate::hand::{HandParams, JOINT_NAMES, Joints, posed_surface};

/// Writes the grasp of `method` for `task` on `object` from a `grasp.eval` `grasps` table to
/// `out`: `.json` for a robot, `.obj` or `.ply` for the posed hand with `object_mesh`.
pub fn write_grasp(
    grasps: &RecordBatch,
    object_mesh: &Mesh,
    (object, task, method): (&str, &str, &str),
    out: &Path,
) -> Result<String, String> {
    let text = |name| column::<StringArray>(grasps, name).map_err(|e| e.to_string());
    let (ids, tasks, methods) = (text("object_id")?, text("task")?, text("method")?);
    let row = (0..grasps.num_rows())
        .find(|&r| ids.value(r) == object && tasks.value(r) == task && methods.value(r) == method)
        .ok_or_else(|| {
            let tried: std::collections::BTreeSet<String> = (0..grasps.num_rows())
                .filter(|&r| ids.value(r) == object)
                .map(|r| format!("{} × {}", tasks.value(r), methods.value(r)))
                .collect();
            match tried.is_empty() {
                true => format!("no grasp of object `{object}` in this output"),
                false => format!(
                    "no grasp of `{object}` for task `{task}` by method `{method}` (it has: {})",
                    tried.into_iter().collect::<Vec<_>>().join(", ")
                ),
            }
        })?;
    let list = |name| -> Result<Vec<f64>, String> {
        let l = column::<ListArray>(grasps, name).map_err(|e| e.to_string())?;
        Ok(list_values::<Float64Type>(l, row)
            .map_err(|e| e.to_string())?
            .to_vec())
    };
    let palm: [f64; 16] = list("palm")?
        .try_into()
        .map_err(|_| "a palm pose is 16 numbers")?;
    let joints: Joints = list("joints")?
        .try_into()
        .map_err(|_| "a grasp has 8 joint angles")?;
    let io = |e: std::io::Error| format!("{}: {e}", out.display());
    let mut file = std::io::BufWriter::new(std::fs::File::create(out).map_err(io)?);
    let extension = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match extension.as_str() {
        "json" => {
            let pose: Vec<&[f64]> = palm.chunks(4).collect();
            let named: serde_json::Map<String, serde_json::Value> = JOINT_NAMES
                .iter()
                .zip(joints)
                .map(|(n, v)| (n.to_string(), v.into()))
                .collect();
            let doc = serde_json::json!({
                "object_id": object,
                "task": task,
                "method": method,
                "hand": "Schunk Dexterous Hand (SDH), joints in URDF order and names",
                "frame": "the object's mesh frame; metres and radians",
                "palm_pose": pose,
                "joints": named,
                "approach": [palm[2], palm[6], palm[10]],
            });
            serde_json::to_writer_pretty(&mut file, &doc).map_err(|e| e.to_string())?;
            writeln!(file).map_err(io)?;
            Ok(format!(
                "wrote {} (palm pose, 8 joint angles, approach)",
                out.display()
            ))
        }
        "obj" | "ply" => {
            let mut scene = posed_surface(&HandParams::default(), &palm, &joints);
            scene.append(object_mesh);
            match extension.as_str() {
                "obj" => write_obj(&scene, &mut file),
                _ => write_ply(&scene, &mut file),
            }
            .map_err(io)?;
            Ok(format!(
                "wrote {} (the posed hand and the object, {} triangles, object frame)",
                out.display(),
                scene.triangles.len()
            ))
        }
        other => Err(format!(
            "cannot export a grasp to `.{other}`: use .json for a robot, .obj or .ply to look at it"
        )),
    }
}
