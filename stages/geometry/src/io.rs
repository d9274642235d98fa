//! Reading meshes from OBJ, STL, PLY and OFF files, and writing OBJ and PLY.
//!
//! Readers return the raw mesh; call [`Mesh::repair`](crate::Mesh::repair) to drop the
//! junk real files contain. Polygons are split into triangle fans.

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;

use crate::mesh::Mesh;

/// The mesh formats volgrasp reads, by lower-case file extension.
pub const MESH_EXTENSIONS: &[&str] = &["obj", "stl", "ply", "off"];

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct MeshError {
    pub path: String,
    pub message: String,
}

fn error(path: &Path, message: impl std::fmt::Display) -> MeshError {
    MeshError {
        path: path.display().to_string(),
        message: message.to_string(),
    }
}

/// Reads a mesh; the format follows the extension.
pub fn read_mesh(path: &Path) -> Result<Mesh, MeshError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match extension.as_str() {
        "obj" => read_obj(path),
        "stl" => read_stl(path),
        "ply" => read_ply(path),
        "off" => read_off(path),
        other => Err(error(
            path,
            format!(
                "unknown mesh format `.{other}` (volgrasp reads {})",
                MESH_EXTENSIONS.join(", ")
            ),
        )),
    }
}

fn open(path: &Path) -> Result<BufReader<File>, MeshError> {
    File::open(path)
        .map(BufReader::new)
        .map_err(|e| error(path, e))
}

fn fan(polygon: &[u32], triangles: &mut Vec<[u32; 3]>) {
    for k in 1..polygon.len().saturating_sub(1) {
        triangles.push([polygon[0], polygon[k], polygon[k + 1]]);
    }
}

fn read_obj(path: &Path) -> Result<Mesh, MeshError> {
    let options = tobj::LoadOptions {
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    let (models, _) = tobj::load_obj_buf(&mut open(path)?, &options, |_| {
        Err(tobj::LoadError::OpenFileFailed)
    })
    .map_err(|e| error(path, format!("not a readable OBJ file ({e})")))?;
    let mut mesh = Mesh::default();
    for model in models {
        let part = Mesh::from_flat(
            &model
                .mesh
                .positions
                .iter()
                .map(|&c| c as f64)
                .collect::<Vec<_>>(),
            &model.mesh.indices,
        )
        .map_err(|e| error(path, e))?;
        mesh.append(&part);
    }
    Ok(mesh)
}

fn read_stl(path: &Path) -> Result<Mesh, MeshError> {
    let stl = stl_io::read_stl(&mut open(path)?)
        .map_err(|e| error(path, format!("not a readable STL file ({e})")))?;
    Ok(Mesh {
        vertices: stl
            .vertices
            .iter()
            .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
            .collect(),
        triangles: stl
            .faces
            .iter()
            .map(|f| f.vertices.map(|i| i as u32))
            .collect(),
    })
}

fn read_ply(path: &Path) -> Result<Mesh, MeshError> {
    use ply_rs::ply::Property;
    let parser = ply_rs::parser::Parser::<ply_rs::ply::DefaultElement>::new();
    let ply = parser
        .read_ply(&mut open(path)?)
        .map_err(|e| error(path, format!("not a readable PLY file ({e})")))?;
    let scalar = |p: Option<&Property>| -> f64 {
        match p {
            Some(Property::Float(v)) => *v as f64,
            Some(Property::Double(v)) => *v,
            Some(Property::Int(v)) => *v as f64,
            Some(Property::UInt(v)) => *v as f64,
            Some(Property::Short(v)) => *v as f64,
            Some(Property::UShort(v)) => *v as f64,
            Some(Property::Char(v)) => *v as f64,
            Some(Property::UChar(v)) => *v as f64,
            _ => f64::NAN,
        }
    };
    let mut mesh = Mesh::default();
    let vertices = ply
        .payload
        .get("vertex")
        .ok_or_else(|| error(path, "PLY file has no `vertex` element"))?;
    mesh.vertices = vertices
        .iter()
        .map(|v| [scalar(v.get("x")), scalar(v.get("y")), scalar(v.get("z"))])
        .collect();
    for face in ply.payload.get("face").map(|f| f.as_slice()).unwrap_or(&[]) {
        let indices: Vec<u32> = match face
            .get("vertex_indices")
            .or_else(|| face.get("vertex_index"))
        {
            Some(Property::ListInt(l)) => l.iter().map(|&i| i.max(0) as u32).collect(),
            Some(Property::ListUInt(l)) => l.clone(),
            Some(Property::ListUShort(l)) => l.iter().map(|&i| i as u32).collect(),
            Some(Property::ListShort(l)) => l.iter().map(|&i| i.max(0) as u32).collect(),
            Some(Property::ListUChar(l)) => l.iter().map(|&i| i as u32).collect(),
            Some(Property::ListChar(l)) => l.iter().map(|&i| i.max(0) as u32).collect(),
            _ => return Err(error(path, "PLY face without a `vertex_indices` list")),
        };
        fan(&indices, &mut mesh.triangles);
    }
    Ok(mesh)
}

fn read_off(path: &Path) -> Result<Mesh, MeshError> {
    let mut tokens = Vec::new();
    for line in open(path)?.lines() {
        let line = line.map_err(|e| error(path, e))?;
        let line = line.split('#').next().unwrap_or("");
        tokens.extend(line.split_whitespace().map(str::to_string));
    }
    let mut it = tokens.into_iter();
    match it.next().as_deref() {
        Some("OFF") => {}
        Some(h) if h.ends_with("OFF") => {
            return Err(error(
                path,
                format!("OFF variant `{h}` is not supported; save as plain OFF"),
            ));
        }
        _ => return Err(error(path, "not an OFF file (it must start with `OFF`)")),
    }
    let mut number = |what: &str| -> Result<f64, MeshError> {
        let t = it
            .next()
            .ok_or_else(|| error(path, format!("file ends where {what} was expected")))?;
        t.parse::<f64>()
            .map_err(|_| error(path, format!("`{t}` is not a number ({what})")))
    };
    let (nv, nf) = (
        number("the vertex count")? as usize,
        number("the face count")? as usize,
    );
    number("the edge count")?;
    let mut mesh = Mesh::default();
    for _ in 0..nv {
        mesh.vertices.push([
            number("a coordinate")?,
            number("a coordinate")?,
            number("a coordinate")?,
        ]);
    }
    for _ in 0..nf {
        let k = number("a face's vertex count")? as usize;
        let polygon = (0..k)
            .map(|_| number("a vertex index").map(|i| i.max(0.0) as u32))
            .collect::<Result<Vec<_>, _>>()?;
        fan(&polygon, &mut mesh.triangles);
    }
    Ok(mesh)
}

/// Writes ASCII PLY (opens in MeshLab, Blender, trimesh, Open3D).
pub fn write_ply(mesh: &Mesh, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(out, "ply\nformat ascii 1.0\ncomment written by volgrasp")?;
    writeln!(
        out,
        "element vertex {}\nproperty double x\nproperty double y\nproperty double z",
        mesh.vertices.len()
    )?;
    writeln!(
        out,
        "element face {}\nproperty list uchar uint vertex_indices\nend_header",
        mesh.triangles.len()
    )?;
    for v in &mesh.vertices {
        writeln!(out, "{} {} {}", v[0], v[1], v[2])?;
    }
    for t in &mesh.triangles {
        writeln!(out, "3 {} {} {}", t[0], t[1], t[2])?;
    }
    Ok(())
}

/// Writes Wavefront OBJ.
pub fn write_obj(mesh: &Mesh, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(out, "# written by volgrasp")?;
    for v in &mesh.vertices {
        writeln!(out, "v {} {} {}", v[0], v[1], v[2])?;
    }
    for t in &mesh.triangles {
        writeln!(out, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::cuboid;

    #[test]
    fn every_format_round_trips_a_box() {
        let dir = tempfile::tempdir().unwrap();
        let cube = cuboid([0.0; 3], [1.0, 2.0, 3.0]);
        let mut ply = Vec::new();
        write_ply(&cube, &mut ply).unwrap();
        let mut obj = Vec::new();
        write_obj(&cube, &mut obj).unwrap();
        let mut off = format!("OFF\n{} {} 0\n", cube.vertices.len(), cube.triangles.len());
        for v in &cube.vertices {
            off += &format!("{} {} {}\n", v[0], v[1], v[2]);
        }
        for t in &cube.triangles {
            off += &format!("3 {} {} {}\n", t[0], t[1], t[2]);
        }
        let mut stl = Vec::new();
        let triangles: Vec<_> = (0..cube.triangles.len())
            .map(|t| {
                let [a, b, c] = cube
                    .triangle(t)
                    .map(|v| stl_io::Vertex::new(v.map(|x| x as f32)));
                stl_io::Triangle {
                    normal: stl_io::Normal::new([0.0; 3]),
                    vertices: [a, b, c],
                }
            })
            .collect();
        stl_io::write_stl(&mut stl, triangles.iter()).unwrap();
        for (name, bytes) in [
            ("a.ply", ply),
            ("a.obj", obj),
            ("a.off", off.into_bytes()),
            ("a.stl", stl),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap();
            let mut mesh = read_mesh(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            mesh.repair();
            assert_eq!(mesh.triangles.len(), 12, "{name}");
            assert!((mesh.signed_volume() - 6.0).abs() < 1e-9, "{name}");
        }
    }

    #[test]
    fn broken_files_give_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        for (name, text) in [
            ("b.off", "OFF\n3 1 0\n0 0 0\n1 x 0\n"),
            ("b.ply", "ply\nformat ascii 1.0\nelement vertex 2\n"),
            ("b.stl", "solid\nfacet"),
            ("b.xyz", ""),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, text).unwrap();
            let err = read_mesh(&path).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
        }
    }
}
