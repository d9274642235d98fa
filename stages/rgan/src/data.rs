//! Objects as the networks see them: each object's partial view grids and its solid grid,
//! turned into batches of 0/1 tensors.

use std::collections::BTreeMap;

use arrow_array::{RecordBatch, StringArray, UInt32Array};
use burn::tensor::{Device, Tensor, TensorData};
use volgrasp_api::{StageError, column};
use volgrasp_geometry::{GridSpec, VoxelGrid};
use volgrasp_reconstruction::{Member, ViewProtocol, view_subset};
use volgrasp_voxels::{grid_specs, read_grid, read_grid_column};

use crate::model::Generator;

/// One object: its views in scan order (each view's surface and the space it sees to be
/// empty) and its solid.
pub struct Example {
    pub object_id: String,
    pub member: Member,
    pub spec: GridSpec,
    pub views: Vec<VoxelGrid>,
    pub free: Vec<VoxelGrid>,
    pub truth: VoxelGrid,
}

/// The objects of `wanted`, sorted by id, from a `partials` grids table
/// and a `voxels` grids table.
pub fn examples(
    partials: &RecordBatch,
    truth: &RecordBatch,
    wanted: &BTreeMap<String, Member>,
) -> Result<Vec<Example>, StageError> {
    let ids = column::<StringArray>(partials, "object_id")?;
    let view_index = column::<UInt32Array>(partials, "view")?;
    let mut views: BTreeMap<&str, Vec<(u32, VoxelGrid, VoxelGrid)>> = BTreeMap::new();
    for row in 0..partials.num_rows() {
        if wanted.contains_key(ids.value(row)) {
            views.entry(ids.value(row)).or_default().push((
                view_index.value(row),
                read_grid(partials, row)?,
                read_grid_column(partials, "free", row)?,
            ));
        }
    }
    let truth_ids = column::<StringArray>(truth, "object_id")?;
    let truth_rows: BTreeMap<&str, usize> = (0..truth.num_rows())
        .map(|r| (truth_ids.value(r), r))
        .collect();
    let specs = grid_specs(truth)?;
    wanted
        .iter()
        .map(|(id, member)| {
            let mut object_views = views.remove(id.as_str()).ok_or_else(|| {
                StageError::msg(format!(
                    "object `{id}` is in the split but has no partial views: are `partials` and `split` fed by the same objects?"
                ))
            })?;
            object_views.sort_by_key(|(v, ..)| *v);
            let row = *truth_rows.get(id.as_str()).ok_or_else(|| {
                StageError::msg(format!("object `{id}` has no solid grid in `targets`"))
            })?;
            let truth = read_grid(truth, row)?;
            if object_views.iter().any(|(_, g, _)| g.size() != truth.size()) {
                return Err(StageError::msg(format!(
                    "object `{id}`: its partial grids and its solid grid differ in size"
                )));
            }
            let (views, free) = object_views.into_iter().map(|(_, g, f)| (g, f)).unzip();
            Ok(Example {
                object_id: id.clone(),
                member: member.clone(),
                spec: specs[id],
                views,
                free,
                truth,
            })
        })
        .collect()
}

/// One of the eight symmetries of the grid that keep the vertical (z) axis: a rotation by
/// `quarter_turns` × 90° about z, after a mirror in x if `mirror`. Training applies the
/// same one to an object's views and its solid, which multiplies the training shapes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Symmetry {
    pub quarter_turns: u8,
    pub mirror: bool,
}

impl Symmetry {
    pub const ALL: usize = 8;

    pub fn nth(i: usize) -> Self {
        Symmetry {
            quarter_turns: (i % 4) as u8,
            mirror: i >= 4,
        }
    }

    fn apply(self, [x, y, z]: [usize; 3], m: usize) -> [usize; 3] {
        let (mut x, mut y) = (if self.mirror { m - 1 - x } else { x }, y);
        for _ in 0..self.quarter_turns {
            (x, y) = (m - 1 - y, x);
        }
        [x, y, z]
    }
}

/// Writes `value` at the voxels of `grid`, transformed by `symmetry`, in `out` (length
/// m³), indexed [z][y][x].
fn fill(grid: &VoxelGrid, symmetry: Symmetry, value: f32, out: &mut [f32]) {
    let m = grid.size();
    for voxel in grid.occupied() {
        let [x, y, z] = symmetry.apply(voxel, m);
        out[x + m * (y + m * z)] = value;
    }
}

/// One training or inference sample: an object, the indices of the views it is shown, and
/// the symmetry applied to it.
pub struct Sample<'a> {
    pub example: &'a Example,
    pub views: Vec<usize>,
    pub symmetry: Symmetry,
}

/// Views [b, views, m, m, m]: for each sample, its views in order, +1 on each view's
/// surface and, with `free_space`, −1 where it sees empty space (0 elsewhere).
pub fn views_tensor(batch: &[Sample], free_space: bool, device: &Device) -> Tensor<5> {
    let m = batch[0].example.truth.size();
    let n = batch[0].views.len();
    let cube = m * m * m;
    let mut data = vec![0f32; batch.len() * n * cube];
    for (b, sample) in batch.iter().enumerate() {
        for (k, &view) in sample.views.iter().enumerate() {
            let out = &mut data[(b * n + k) * cube..(b * n + k + 1) * cube];
            if free_space {
                fill(&sample.example.free[view], sample.symmetry, -1.0, out);
            }
            fill(&sample.example.views[view], sample.symmetry, 1.0, out);
        }
    }
    Tensor::from_data(TensorData::new(data, [batch.len(), n, m, m, m]), device)
}

/// Solids [b, m, m, m].
pub fn truth_tensor(batch: &[Sample], device: &Device) -> Tensor<4> {
    let m = batch[0].example.truth.size();
    let cube = m * m * m;
    let mut data = vec![0f32; batch.len() * cube];
    for (b, sample) in batch.iter().enumerate() {
        fill(
            &sample.example.truth,
            sample.symmetry,
            1.0,
            &mut data[b * cube..(b + 1) * cube],
        );
    }
    Tensor::from_data(TensorData::new(data, [batch.len(), m, m, m]), device)
}

/// The generator's occupancy probabilities (one m³ vector each) for `examples`, each
/// shown `views` of its views chosen by `protocol`, in batches of at most `batch_size`. Objects
/// are batched with neighbours that have as many views scanned.
pub fn predict(
    generator: &Generator,
    examples: &[&Example],
    (views, protocol): (usize, ViewProtocol),
    batch_size: usize,
    free_space: bool,
    device: &Device,
) -> Result<Vec<Vec<f32>>, StageError> {
    let mut out = Vec::with_capacity(examples.len());
    for chunk in examples.chunks(batch_size) {
        for group in chunk.chunk_by(|a, b| a.views.len() == b.views.len()) {
            let picked = view_subset(group[0].views.len(), views, protocol);
            let batch: Vec<Sample> = group
                .iter()
                .map(|example| Sample {
                    example,
                    views: picked.clone(),
                    symmetry: Symmetry::default(),
                })
                .collect();
            out.extend(probabilities(
                generator.probabilities(views_tensor(&batch, free_space, device)),
            )?);
        }
    }
    Ok(out)
}

/// Probabilities [b, m, m, m] back to host memory, one m³ vector per example.
fn probabilities(p: Tensor<4>) -> Result<Vec<Vec<f32>>, StageError> {
    let [b, m, ..] = p.dims();
    let values: Vec<f32> = p
        .into_data()
        .try_to_vec()
        .map_err(|e| StageError::msg(format!("cannot read the network's output: {e:?}")))?;
    Ok(values
        .chunks(m * m * m)
        .take(b)
        .map(<[f32]>::to_vec)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_eight_symmetries_are_distinct_and_keep_the_vertical() {
        let m = 4;
        let probe = [0, 1, 2];
        let images: std::collections::BTreeSet<[usize; 3]> = (0..Symmetry::ALL)
            .map(|i| Symmetry::nth(i).apply(probe, m))
            .collect();
        assert_eq!(images.len(), 8);
        assert!(images.iter().all(|p| p[2] == 2));
        assert_eq!(Symmetry::default().apply(probe, m), probe);
    }
}
