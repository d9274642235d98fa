//! The one place where the engine learns which stage kinds exist.

use std::collections::BTreeMap;
use std::sync::Arc;

use volgrasp_api::{DynStage, Stage};

/// Stage kinds by name. [`Registry::builtin`] has every kind volgrasp ships; add your own
/// with [`Registry::with`] (see `examples/custom_stage.rs`).
#[derive(Clone, Default)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Arc<dyn DynStage>>,
}

impl Registry {
    pub fn empty() -> Self {
        Self::default()
    }

    pub fn builtin() -> Self {
        Registry::empty()
            .with(volgrasp_objects::Objects)
            .with(volgrasp_scans::Scans)
            .with(volgrasp_voxels::Voxels)
            .with(volgrasp_voxels::Partials)
            .with(volgrasp_voxels::GridChamfer)
            .with(volgrasp_dataset::Split)
            .with(volgrasp_reconstruction::PartialInput)
            .with(volgrasp_reconstruction::SpaceCarving)
            .with(volgrasp_reconstruction::Metrics)
            .with(volgrasp_rgan::RganTrain)
            .with(volgrasp_rgan::Reconstruct)
            .with(volgrasp_affordance::Kb)
            .with(volgrasp_affordance::Retrieve)
            .with(volgrasp_grasp::GraspTrain)
            .with(volgrasp_grasp::GraspEval)
    }

    /// Adds a stage kind.
    ///
    /// # Panics
    /// If a kind of the same name is registered: the two would share cache keys, so one
    /// would be served the other's results. Give a kind of your own its own `KIND`.
    pub fn with<S: Stage>(mut self, stage: S) -> Self {
        let previous = self.kinds.insert(S::KIND, Arc::new(stage));
        assert!(
            previous.is_none(),
            "stage kind `{}` is registered twice; give your stage kind a name of its own",
            S::KIND
        );
        self
    }

    pub fn get(&self, kind: &str) -> Option<&Arc<dyn DynStage>> {
        self.kinds.get(kind)
    }

    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.kinds.keys().copied()
    }

    pub fn iter(&self) -> impl Iterator<Item = &Arc<dyn DynStage>> {
        self.kinds.values()
    }
}
