//! Reading meshes from OBJ, STL, PLY and OFF files, and writing OBJ and PLY.
//!
//! Readers return the raw mesh; call [`Mesh::repair`](crate::Mesh::repair) to drop the
//! junk real files contain. Polygons are split into triangle fans.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Write};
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
    let read = match extension.as_str() {
        "obj" => read_obj,
        "stl" => read_stl,
        "ply" => read_ply,
        "off" => read_off,
        other => {
            return Err(error(
                path,
                format!(
                    "unknown mesh format `.{other}` (volgrasp reads {})",
                    MESH_EXTENSIONS.join(", ")
                ),
            ));
        }
    };
    // The format crates panic on some malformed files; such a file is broken, not a bug.
    std::panic::catch_unwind(|| read(path)).unwrap_or_else(|_| {
        Err(error(
            path,
            format!("not a readable .{extension} file (its parser gave up on it)"),
        ))
    })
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

/// A binary STL must hold exactly the triangles its header counts (84 + 50 n bytes); one
/// that holds more or fewer is truncated or mislabelled, and reading n of them would
/// silently drop the rest. A file starting with `solid` of another size is ASCII.
fn check_binary_stl_size(path: &Path) -> Result<(), MeshError> {
    let mut head = [0u8; 84];
    let mut file = File::open(path).map_err(|e| error(path, e))?;
    let size = file.metadata().map_err(|e| error(path, e))?.len();
    if size < 84 || file.read_exact(&mut head).is_err() {
        return Ok(()); // too short for binary: the ASCII reader decides
    }
    let claimed = u32::from_le_bytes([head[80], head[81], head[82], head[83]]) as u64;
    let expected = 84 + 50 * claimed;
    if size != expected && !head.starts_with(b"solid") {
        return Err(error(
            path,
            format!(
                "binary STL header counts {claimed} triangles ({expected} bytes) but the file has {size} bytes, room for {}; the file is truncated or its header is wrong",
                (size - 84) / 50
            ),
        ));
    }
    Ok(())
}

fn read_stl(path: &Path) -> Result<Mesh, MeshError> {
    check_binary_stl_size(path)?;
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

/// Every element a PLY header declares takes at least one byte, so a count larger than the
/// file is a lie; the parser would try to reserve memory for it and abort the process.
fn check_ply_counts(path: &Path) -> Result<(), MeshError> {
    let file = File::open(path).map_err(|e| error(path, e))?;
    let size = file.metadata().map_err(|e| error(path, e))?.len();
    // A header is text; 64 KiB of it is far more than any real file has.
    let mut header = Vec::new();
    BufReader::new(file)
        .take(64 * 1024)
        .read_to_end(&mut header)
        .map_err(|e| error(path, e))?;
    let header = String::from_utf8_lossy(&header);
    for line in header.lines().take_while(|l| l.trim() != "end_header") {
        let mut words = line.split_whitespace();
        if words.next() != Some("element") {
            continue;
        }
        let (name, count) = (words.next().unwrap_or("?"), words.next().unwrap_or(""));
        match count.parse::<u64>() {
            Ok(n) if n <= size => {}
            Ok(n) => {
                return Err(error(
                    path,
                    format!(
                        "PLY header declares {n} `{name}` elements, more than the file's {size} bytes can hold"
                    ),
                ));
            }
            Err(_) => {
                return Err(error(
                    path,
                    format!(
                        "PLY header declares `{count}` `{name}` elements, which is not a count"
                    ),
                ));
            }
        }
    }
    Ok(())
}

fn read_ply(path: &Path) -> Result<Mesh, MeshError> {
    use ply_rs::ply::Property;
    check_ply_counts(path)?;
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
    fn a_binary_stl_whose_header_miscounts_its_triangles_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = vec![0u8; 80];
        bytes.extend(1u32.to_le_bytes()); // claims 1 triangle, holds 12
        bytes.extend(vec![0u8; 50 * 12]);
        let path = dir.path().join("box.stl");
        std::fs::write(&path, &bytes).unwrap();
        let err = read_mesh(&path).unwrap_err().to_string();
        assert!(
            err.contains("counts 1 triangles") && err.contains("room for 12"),
            "{err}"
        );
    }

    #[test]
    fn broken_files_give_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        for (name, text) in [
            ("b.off", "OFF\n3 1 0\n0 0 0\n1 x 0\n"),
            ("b.ply", "ply\nformat ascii 1.0\nelement vertex 2\n"),
            ("b.stl", "solid\nfacet"),
            ("b.xyz", ""),
            (
                "huge.ply",
                "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\nproperty float x\nend_header\n",
            ),
            (
                "large.ply",
                "ply\nformat ascii 1.0\nelement vertex 1000000000000\nproperty float x\nend_header\n0\n",
            ),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, text).unwrap();
            let err = read_mesh(&path).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
        }
    }
}
