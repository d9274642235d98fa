//! `reconstruct`: a trained generator applied to held-out objects from 1..n views.

use serde::{Deserialize, Serialize};
use volgrasp_api::{Context, Inputs, Outputs, ParamError, Slot, Stage, StageError};
use volgrasp_reconstruction::baselines::ViewsParams;
use volgrasp_reconstruction::{
    Reconstruction, ViewProtocol, check_views_and_subset, selected, table, threshold_grid,
};

use crate::compute_device;
use crate::data::{Example, examples, predict};
use crate::record::load_generator;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReconstructParams {
    /// Numbers of views to reconstruct from, evenly spread over the scanned ones; counts
    /// beyond the views scanned are left out.
    pub views: Vec<usize>,
    /// Splits to reconstruct.
    pub subset: Vec<String>,
    /// `"spread"` (default) or `"sequential"` views, as for `partial_input`; sequential
    /// rows are labelled `METHOD+sequential`.
    pub protocol: ViewProtocol,
    /// The `method` label of the rows (name each ablation differently).
    pub method: String,
    /// A voxel is occupied when its probability exceeds this (`metrics` may rethreshold
    /// from the probabilities, which are kept).
    pub threshold: f32,
    /// Objects per forward pass.
    pub batch_size: usize,
}

impl Default for ReconstructParams {
    fn default() -> Self {
        let shared = ViewsParams::default();
        ReconstructParams {
            views: shared.views,
            subset: shared.subset,
            protocol: shared.protocol,
            method: "rgan".into(),
            threshold: 0.5,
            batch_size: 8,
        }
    }
}

pub struct Reconstruct;

impl Stage for Reconstruct {
    type Params = ReconstructParams;
    const KIND: &'static str = "reconstruct";
    const RESOURCES: volgrasp_api::Resources = volgrasp_api::Resources::HEAVY;
    const VERSION: u32 = 2;
    const DOC: &'static str = "Reconstructs each held-out object from 1..n of its partial views with a trained generator: occupancy probabilities and the thresholded grid, as a `reconstructions` table.";
    const INPUTS: &'static [Slot] = &[
        Slot::new("model", "the `model` output of an `rgan.train` stage"),
        Slot::new("partials", "the `grids` table of a `partials` stage")
            .with_columns(volgrasp_api::columns::PARTIALS),
        Slot::new(
            "targets",
            "the `grids` table of a `voxels` stage (for the grid boxes)",
        )
        .with_columns(volgrasp_api::columns::GRIDS),
        Slot::new("split", "the `split` table of a `split` stage")
            .with_columns(volgrasp_api::columns::SPLIT),
    ];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "reconstructions",
        "object_id, category, split, method, views, grid box, grid (bit-packed), occupied, probabilities",
    ).with_columns(volgrasp_api::columns::RECONSTRUCTIONS)];

    fn backend(&self) -> Option<&'static str> {
        Some(crate::BACKEND)
    }

    fn validate(&self, p: &ReconstructParams) -> Result<(), ParamError> {
        check_views_and_subset(&p.views, &p.subset)?;
        if p.method.is_empty() {
            return Err(ParamError::new("method", "name the method"));
        }
        if !(p.threshold > 0.0 && p.threshold < 1.0) {
            return Err(ParamError::new(
                "threshold",
                "must lie strictly between 0 and 1",
            ));
        }
        if p.batch_size == 0 {
            return Err(ParamError::new("batch_size", "must be at least 1"));
        }
        Ok(())
    }

    fn run(
        &self,
        p: &ReconstructParams,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let device = compute_device();
        let (config, generator) = load_generator(inputs.get("model")?, &device)?;
        let objects = examples(
            inputs.get("partials")?,
            inputs.get("targets")?,
            &selected(inputs, &p.subset)?,
        )?;
        if let Some(e) = objects.iter().find(|e| e.truth.size() != config.size) {
            return Err(StageError::msg(format!(
                "object `{}` has a {}³ grid but the model was trained on {}³",
                e.object_id,
                e.truth.size(),
                config.size
            )));
        }
        let progress = ctx.progress("objects", objects.len() as u64);
        let mut rows = Vec::new();
        for chunk in objects.chunks(p.batch_size) {
            ctx.check_cancelled()?;
            for &k in &p.views {
                // Objects scanned with fewer than k views are left out at k.
                let able: Vec<&Example> = chunk.iter().filter(|e| e.views.len() >= k).collect();
                let predicted = predict(
                    &generator,
                    &able,
                    (k, p.protocol),
                    p.batch_size,
                    config.free_space,
                    &device,
                )?;
                for (e, probs) in able.iter().zip(predicted) {
                    rows.push(Reconstruction {
                        object_id: e.object_id.clone(),
                        category: e.member.category.clone(),
                        split: e.member.split.clone(),
                        method: p.protocol.label(&p.method),
                        views: k,
                        spec: e.spec,
                        grid: threshold_grid(&probs, e.truth.size(), p.threshold),
                        probabilities: Some(probs),
                    });
                }
            }
            progress.advance(chunk.len() as u64);
        }
        // One order whatever the batching: by object, then view count.
        rows.sort_by(|a, b| (&a.object_id, a.views).cmp(&(&b.object_id, b.views)));
        Ok(Outputs::new()
            .with("reconstructions", table(&rows)?)
            .summary(format!(
                "{} reconstructions of {} objects by `{}`",
                rows.len(),
                objects.len(),
                p.method
            )))
    }
}
