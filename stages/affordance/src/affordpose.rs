//! The AffordPose dataset in its published layout,
//! `AffordPose/<class_name>/<object_id>/<object_id>_<Affordance>/<k>.json`, read and written.
//!
//! Each JSON holds the object mesh as OBJ lines whose vertex lines carry a fifth token, the
//! vertex's affordance label; the posed hand mesh (OBJ lines, metres, object frame); 16
//! joint values; the palm translation in millimetres and rotation as (w, x, y, z).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use volgrasp_api::files;
use volgrasp_geometry::Mesh;

/// Affordance label ids as AffordPose numbers them (2 is unused).
pub const LABELS: &[(u8, &str)] = &[
    (0, "none"),
    (1, "Handle-grasp"),
    (3, "Press"),
    (4, "Lift"),
    (5, "Wrap-grasp"),
    (6, "Twist"),
    (7, "Support"),
    (8, "Pull"),
    (9, "Lever"),
];

pub fn label_id(affordance: &str) -> Option<u8> {
    LABELS
        .iter()
        .find(|(_, n)| n.eq_ignore_ascii_case(affordance))
        .map(|(i, _)| *i)
}

pub fn label_name(id: u8) -> Option<&'static str> {
    LABELS.iter().find(|(i, _)| *i == id).map(|(_, n)| *n)
}

/// One hand-object interaction.
#[derive(Debug, Clone, PartialEq)]
pub struct Interaction {
    pub class_name: String,
    pub object_id: String,
    pub affordance: String,
    /// The object mesh (metres) and each vertex's affordance label.
    pub object: Mesh,
    pub labels: Vec<u8>,
    /// The posed hand, metres, in the object frame.
    pub hand: Mesh,
    pub dofs: Vec<f64>,
    /// Palm translation in metres (the file stores millimetres).
    pub palm_translation: [f64; 3],
    /// Palm rotation as a unit quaternion (w, x, y, z).
    pub palm_rotation: [f64; 4],
}

impl Interaction {
    /// The object split into one mesh per affordance label: a triangle belongs to the label
    /// most of its vertices carry (the first vertex's when all differ).
    pub fn parts(&self) -> BTreeMap<u8, Mesh> {
        let mut parts: BTreeMap<u8, Mesh> = BTreeMap::new();
        for t in &self.object.triangles {
            let l = t.map(|i| self.labels[i as usize]);
            let label = if l[1] == l[2] { l[1] } else { l[0] };
            let part = parts.entry(label).or_default();
            let base = part.vertices.len() as u32;
            part.vertices
                .extend(t.map(|i| self.object.vertices[i as usize]));
            part.triangles.push([base, base + 1, base + 2]);
        }
        for part in parts.values_mut() {
            part.repair();
        }
        parts
    }
}

/// A file that is not a valid interaction, with what is wrong with it.
#[derive(Debug, Clone, PartialEq)]
pub struct FormatError {
    pub path: String,
    pub message: String,
}

impl std::fmt::Display for FormatError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path, self.message)
    }
}

fn err(path: &str, message: impl Into<String>) -> FormatError {
    FormatError {
        path: path.to_string(),
        message: message.into(),
    }
}

fn numbers<const N: usize>(doc: &Value, key: &str, path: &str) -> Result<[f64; N], FormatError> {
    let list = doc
        .get(key)
        .ok_or_else(|| err(path, format!("missing key `{key}`")))?;
    let list = list
        .as_array()
        .ok_or_else(|| err(path, format!("`{key}` must be a list of {N} numbers")))?;
    if list.len() != N {
        return Err(err(
            path,
            format!("`{key}` has {} values, not {N}", list.len()),
        ));
    }
    let mut out = [0.0; N];
    for (o, v) in out.iter_mut().zip(list) {
        *o = v
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| err(path, format!("`{key}` holds {v}, not a finite number")))?;
    }
    Ok(out)
}

/// Parses OBJ lines; with `labelled`, each vertex line's fifth token is its label.
fn obj_lines(
    doc: &Value,
    key: &str,
    labelled: bool,
    path: &str,
) -> Result<(Mesh, Vec<u8>), FormatError> {
    let lines = doc
        .get(key)
        .ok_or_else(|| err(path, format!("missing key `{key}`")))?;
    let lines = lines
        .as_array()
        .ok_or_else(|| err(path, format!("`{key}` must be a list of OBJ lines")))?;
    let mut mesh = Mesh::default();
    let mut labels = Vec::new();
    for (n, line) in lines.iter().enumerate() {
        let line = line
            .as_str()
            .ok_or_else(|| err(path, format!("`{key}`[{n}] is not a string")))?;
        let mut tokens = line.split_whitespace();
        let bad = |what: &str| {
            err(
                path,
                format!("`{key}`[{n}] = {:?}: {what}", line.trim_end()),
            )
        };
        match tokens.next() {
            Some("v") => {
                let mut v = [0.0; 3];
                for c in &mut v {
                    *c = tokens
                        .next()
                        .and_then(|t| t.parse::<f64>().ok())
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| bad("a vertex needs three finite coordinates"))?;
                }
                mesh.vertices.push(v);
                if labelled {
                    let label = tokens
                        .next()
                        .and_then(|t| t.parse::<u8>().ok())
                        .ok_or_else(|| {
                            bad("an object vertex needs a fifth token, its affordance label")
                        })?;
                    if label_name(label).is_none() {
                        return Err(bad("unknown affordance label"));
                    }
                    labels.push(label);
                }
            }
            Some("f") => {
                let indices: Vec<u32> = tokens
                    .map(|t| {
                        t.split('/')
                            .next()
                            .and_then(|i| i.parse::<u32>().ok())
                            .filter(|&i| i >= 1)
                            .map(|i| i - 1)
                    })
                    .collect::<Option<_>>()
                    .ok_or_else(|| bad("face indices must be positive integers"))?;
                if indices.len() < 3 {
                    return Err(bad("a face needs three vertices"));
                }
                for k in 1..indices.len() - 1 {
                    mesh.triangles
                        .push([indices[0], indices[k], indices[k + 1]]);
                }
            }
            _ => {} // comments, normals, groups
        }
    }
    let n = mesh.vertices.len() as u32;
    if let Some(t) = mesh.triangles.iter().find(|t| t.iter().any(|&i| i >= n)) {
        return Err(err(
            path,
            format!(
                "`{key}` has a face {:?} that refers past its {n} vertices",
                t.map(|i| i + 1)
            ),
        ));
    }
    Ok((mesh, labels))
}

/// Parses one interaction file's text; `path` names it in errors.
pub fn parse(path: &str, text: &str) -> Result<Interaction, FormatError> {
    let doc: Value =
        serde_json::from_str(text).map_err(|e| err(path, format!("not valid JSON ({e})")))?;
    if !doc.is_object() {
        return Err(err(
            path,
            "not an AffordPose interaction (expected a JSON object)",
        ));
    }
    let text_of = |key: &str| -> Result<String, FormatError> {
        doc.get(key)
            .ok_or_else(|| err(path, format!("missing key `{key}`")))?
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| err(path, format!("`{key}` must be a string")))
    };
    let (object, labels) = obj_lines(&doc, "object_mesh", true, path)?;
    let (hand, _) = obj_lines(&doc, "rhand_mesh", false, path)?;
    let dofs = doc
        .get("dofs")
        .ok_or_else(|| err(path, "missing key `dofs`"))?;
    let dofs: Vec<f64> = dofs
        .as_array()
        .ok_or_else(|| err(path, "`dofs` must be a list of numbers"))?
        .iter()
        .map(|v| v.as_f64().filter(|x| x.is_finite()))
        .collect::<Option<_>>()
        .ok_or_else(|| err(path, "`dofs` must hold finite numbers"))?;
    let translation_mm: [f64; 3] = numbers(&doc, "rhand_trans", path)?;
    let q: [f64; 4] = numbers(&doc, "rhand_quat", path)?;
    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if norm < 1e-9 {
        return Err(err(path, "`rhand_quat` is zero, not a rotation"));
    }
    let affordance = text_of("afford_name")?;
    if label_id(&affordance).is_none() {
        return Err(err(
            path,
            format!("`afford_name` {affordance:?} is not an AffordPose affordance"),
        ));
    }
    if object.triangles.is_empty() {
        return Err(err(path, "`object_mesh` has no faces"));
    }
    // Sampling by area needs area; distances of objects a kilometre across overflow the
    // Chamfer sums (coordinates near 1e200 square to infinity).
    let area = object.area();
    if !(area > 1e-12 && area.is_finite()) {
        return Err(err(
            path,
            format!(
                "`object_mesh` has no surface (area {area:e} m²): all its faces are degenerate"
            ),
        ));
    }
    let far = object
        .vertices
        .iter()
        .flatten()
        .fold(0.0f64, |m, c| m.max(c.abs()));
    if far > 1e3 {
        return Err(err(
            path,
            format!(
                "`object_mesh` has a coordinate of {far:e}; AffordPose objects are in metres, within a few metres of the origin"
            ),
        ));
    }
    if hand.vertices.is_empty() {
        return Err(err(
            path,
            "`rhand_mesh` has no vertices: the hand is missing",
        ));
    }
    if translation_mm.iter().any(|x| x.abs() > 1e6) {
        return Err(err(
            path,
            format!(
                "`rhand_trans` {translation_mm:?} mm puts the palm more than a kilometre from the object"
            ),
        ));
    }
    Ok(Interaction {
        class_name: text_of("class_name")?,
        object_id: String::new(),
        affordance,
        object,
        labels,
        hand,
        dofs,
        palm_translation: translation_mm.map(|x| x / 1000.0),
        palm_rotation: q.map(|x| x / norm),
    })
}

/// Writes an interaction as AffordPose JSON (what [`parse`] reads back).
pub fn to_json(i: &Interaction) -> String {
    let mut object_lines: Vec<String> = i
        .object
        .vertices
        .iter()
        .zip(&i.labels)
        .map(|(v, l)| format!("v {:.8} {:.8} {:.8} {l}\n", v[0], v[1], v[2]))
        .collect();
    object_lines.extend(
        i.object
            .triangles
            .iter()
            .map(|t| format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1)),
    );
    let mut hand_lines: Vec<String> = i
        .hand
        .vertices
        .iter()
        .map(|v| format!("v {:.8} {:.8} {:.8}\n", v[0], v[1], v[2]))
        .collect();
    hand_lines.extend(
        i.hand
            .triangles
            .iter()
            .map(|t| format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1)),
    );
    json!({
        "rhand_mesh": hand_lines,
        "dofs": i.dofs,
        "rhand_trans": i.palm_translation.map(|x| x * 1000.0),
        "rhand_quat": i.palm_rotation,
        "object_mesh": object_lines,
        "trans_obj": [0, 0, 0],
        "quat_obj": [1, 0, 0, 0],
        "afford_name": i.affordance,
        "class_name": i.class_name,
    })
    .to_string()
}

/// What [`load`] found: the interactions, and the files it skipped with the reason.
#[derive(Debug, Default)]
pub struct Dataset {
    pub interactions: Vec<Interaction>,
    pub skipped: Vec<FormatError>,
}

/// The interaction files under `root` (the `AffordPose` folder or one that contains it),
/// sorted, each with its object id from the layout; and the entries named `*.json` in the
/// layout that are not readable files (a folder, a device, a link loop), as errors.
pub fn files(root: &Path) -> Result<(Vec<(PathBuf, String)>, Vec<FormatError>), FormatError> {
    let shown = root.display().to_string();
    let layout = "expected AffordPose/<class_name>/<object_id>/<object_id>_<Affordance>/<k>.json";
    if !root.is_dir() {
        return Err(err(&shown, format!("no such folder ({layout})")));
    }
    let root = if root.join("AffordPose").is_dir() {
        root.join("AffordPose")
    } else {
        root.to_path_buf()
    };
    // class/object/object_Affordance/k.json, with the interaction folder named after its
    // object.
    let object_of = |path: &Path| -> Option<String> {
        let relative = path.strip_prefix(&root).ok()?;
        let parts: Vec<_> = relative.iter().map(|c| c.to_string_lossy()).collect();
        (parts.len() == 4
            && parts[2].starts_with(&format!("{}_", parts[1]))
            && path.extension().is_some_and(|e| e == "json"))
        .then(|| parts[1].to_string())
    };
    let listing = files::regular_files(&root, |p| object_of(p).is_some());
    let found: Vec<_> = listing
        .files
        .into_iter()
        .filter_map(|f| object_of(&f).map(|id| (f, id)))
        .collect();
    if found.is_empty() {
        return Err(err(
            &shown,
            format!("no interaction files found ({layout})"),
        ));
    }
    let skipped = listing
        .skipped
        .into_iter()
        .map(|why| err(&shown, format!("skipped {why}")))
        .collect();
    Ok((found, skipped))
}

/// Reads every interaction under `root`. A file that does not parse is skipped and
/// reported, or with `strict` is an error.
pub fn load(root: &Path, strict: bool) -> Result<Dataset, FormatError> {
    let (files, unreadable) = files(root)?;
    if strict && let Some(e) = unreadable.first() {
        return Err(e.clone());
    }
    let mut dataset = Dataset {
        skipped: unreadable,
        ..Dataset::default()
    };
    for (file, object_id) in files {
        let shown = file.display().to_string();
        let parsed = std::fs::read_to_string(&file)
            .map_err(|e| err(&shown, e.to_string()))
            .and_then(|text| parse(&shown, &text));
        match parsed {
            Ok(mut i) => {
                i.object_id = object_id;
                dataset.interactions.push(i);
            }
            Err(e) if strict => return Err(e),
            Err(e) => dataset.skipped.push(e),
        }
    }
    Ok(dataset)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On the official sample, found through VOLGRASP_AFFORDPOSE_SAMPLE (its licence
    /// forbids copying it into the project). Ignored unless asked for: `.ci/run` runs it
    /// with `--ignored` wherever the sample is, so it can fail there rather than pass
    /// without reading anything.
    #[test]
    #[ignore = "needs the official AffordPose sample: set VOLGRASP_AFFORDPOSE_SAMPLE and run with --ignored"]
    fn reads_the_official_sample() {
        let dir = PathBuf::from(
            std::env::var_os("VOLGRASP_AFFORDPOSE_SAMPLE")
                .expect("VOLGRASP_AFFORDPOSE_SAMPLE names the affordpose-sample folder"),
        );
        let dataset = load(&dir, true).unwrap();
        assert_eq!(dataset.interactions.len(), 1);
        let i = &dataset.interactions[0];
        assert_eq!(
            (
                i.class_name.as_str(),
                i.object_id.as_str(),
                i.affordance.as_str()
            ),
            ("bottle", "sample", "Wrap-grasp")
        );
        assert_eq!(i.hand.vertices.len(), 946);
        assert_eq!(i.dofs.len(), 16);
        let parts = i.parts();
        assert_eq!(
            parts.keys().copied().collect::<Vec<_>>(),
            vec![5, 6],
            "wrap-grasp body and twist cap"
        );
        assert!(parts[&5].area() > parts[&6].area());
        // 24.2139 mm, -6.34088 mm, -60.7976 mm.
        assert!(
            (i.palm_translation[0] - 0.0242139).abs() < 1e-12
                && (i.palm_translation[2] + 0.0607976).abs() < 1e-12
        );
        assert!((i.palm_rotation.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-12);
        // The palm sits near the object, in the same metric frame.
        let (lo, hi) = i.object.bounds().unwrap();
        assert!((0..3).all(|k| i.palm_translation[k] > lo[k] - 0.1 && i.palm_translation[k] < hi[k] + 0.1));
    }

    fn valid() -> Interaction {
        let cube = volgrasp_geometry::shapes::cuboid([0.0; 3], [0.1; 3]);
        Interaction {
            class_name: "box".into(),
            object_id: String::new(),
            affordance: "Lift".into(),
            labels: vec![4; cube.vertices.len()],
            object: cube.clone(),
            hand: cube,
            dofs: vec![0.1; 16],
            palm_translation: [0.01, 0.02, 0.03],
            palm_rotation: [1.0, 0.0, 0.0, 0.0],
        }
    }

    #[test]
    fn writes_what_it_reads() {
        let i = valid();
        let back = parse("x.json", &to_json(&i)).unwrap();
        assert_eq!(back.labels, i.labels);
        assert_eq!(back.object.triangles, i.object.triangles);
        assert!((back.palm_translation[1] - 0.02).abs() < 1e-12);
    }

    #[test]
    fn bad_files_are_named_with_what_is_wrong() {
        let good: Value = serde_json::from_str(&to_json(&valid())).unwrap();
        let with = |key: &str, v: Value| {
            let mut d = good.clone();
            d[key] = v;
            d.to_string()
        };
        let without = |key: &str| {
            let mut d = good.clone();
            d.as_object_mut().unwrap().remove(key);
            d.to_string()
        };
        let cases = [
            ("{\"dofs\": [1, 2", "not valid JSON".to_string()),
            (
                without("rhand_quat").as_str(),
                "missing key `rhand_quat`".into(),
            ),
            (
                with("rhand_trans", json!("12 3 4")).as_str(),
                "`rhand_trans` must be a list".into(),
            ),
            (
                with("dofs", json!([1, "x"])).as_str(),
                "`dofs` must hold finite numbers".into(),
            ),
            (
                with("object_mesh", json!(["v 0 0 nan 4\n"])).as_str(),
                "three finite coordinates".into(),
            ),
            (
                with("object_mesh", json!(["v 0 0 0\n"])).as_str(),
                "fifth token".into(),
            ),
            (
                with("rhand_quat", json!([0, 0, 0, 0])).as_str(),
                "is zero".into(),
            ),
            (
                with("afford_name", json!("Juggle")).as_str(),
                "not an AffordPose affordance".into(),
            ),
        ]
        .map(|(t, m)| (t.to_string(), m));
        for (text, expected) in cases {
            let e = parse("dir/7.json", &text).unwrap_err();
            assert!(
                e.to_string().starts_with("dir/7.json: ") && e.message.contains(&expected),
                "{e} (expected {expected})"
            );
        }
    }

    #[test]
    fn folders_without_the_layout_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("loose.json"), "{}").unwrap();
        let e = load(dir.path(), false).unwrap_err();
        assert!(
            e.message.contains("no interaction files found")
                && e.message.contains("<object_id>_<Affordance>"),
            "{e}"
        );
        let e = load(&dir.path().join("missing"), false).unwrap_err();
        assert!(e.message.contains("no such folder"), "{e}");
        // One broken file among good ones is skipped and counted, or an error when strict.
        let good = dir.path().join("AffordPose/box/b1/b1_Lift");
        std::fs::create_dir_all(&good).unwrap();
        std::fs::write(good.join("1.json"), to_json(&valid())).unwrap();
        std::fs::write(good.join("2.json"), "{\"truncated\": ").unwrap();
        let d = load(dir.path(), false).unwrap();
        assert_eq!((d.interactions.len(), d.skipped.len()), (1, 1));
        assert!(d.skipped[0].path.ends_with("2.json"));
        assert!(load(dir.path(), true).is_err());
    }
}
