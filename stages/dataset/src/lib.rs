//! The `split` stage: a seeded train/validation/test split by object, with whole
//! categories that can be held out as unseen.

use std::collections::BTreeMap;

use arrow_array::StringArray;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitParams {
    /// Fraction of each seen category's objects put in `test` (default 0.25).
    pub test_fraction: f64,
    /// Fraction of each seen category's remaining objects put in `validation` (default
    /// 0.2): what epochs, thresholds and other choices are made on, so that the test
    /// objects are only ever scored.
    pub validation_fraction: f64,
    /// Categories never trained on: all their objects are `unseen` (default: fasteners,
    /// as in the paper).
    pub unseen: Vec<String>,
}

impl Default for SplitParams {
    fn default() -> Self {
        SplitParams {
            test_fraction: 0.25,
            validation_fraction: 0.2,
            unseen: vec!["fasteners".into()],
        }
    }
}

pub struct Split;

impl Stage for Split {
    type Params = SplitParams;
    const KIND: &'static str = "split";
    const VERSION: u32 = 2;
    const DOC: &'static str = "A seeded split by object within each category: round(n * test_fraction) test objects (at least one when n >= 2), then round(rest * validation_fraction) validation objects (at least one when validation_fraction > 0 and two would stay to train on), the rest train; and whole unseen categories.";
    const INPUTS: &'static [Slot] =
        &[
            Slot::new("objects", "any table with object_id and category columns")
                .with_columns(volgrasp_api::columns::OBJECTS),
        ];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "split",
        "object_id, category, split (train, validation, test or unseen)",
    )
    .with_columns(volgrasp_api::columns::SPLIT)];

    fn validate(&self, p: &SplitParams) -> Result<(), ParamError> {
        for (name, value) in [
            ("test_fraction", p.test_fraction),
            ("validation_fraction", p.validation_fraction),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(ParamError::new(
                    name,
                    format!("{value} is not a fraction in [0, 1]"),
                ));
            }
        }
        Ok(())
    }

    fn run(&self, p: &SplitParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let table = inputs.get("objects")?;
        let ids = column::<StringArray>(table, "object_id")?;
        let categories = column::<StringArray>(table, "category")?;
        let mut by_category: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for row in 0..table.num_rows() {
            by_category
                .entry(categories.value(row))
                .or_default()
                .push(row);
        }
        for unseen in &p.unseen {
            if !by_category.contains_key(unseen.as_str()) {
                ctx.warn(&format!("split: unseen category `{unseen}` has no objects"));
            }
        }
        let mut split = vec!["train"; table.num_rows()];
        for (category, rows) in &mut by_category {
            if p.unseen.iter().any(|u| u == category) {
                rows.iter().for_each(|&r| split[r] = "unseen");
                continue;
            }
            let mut test = (rows.len() as f64 * p.test_fraction).round() as usize;
            if p.test_fraction > 0.0 && rows.len() >= 2 {
                test = test.clamp(1, rows.len() - 1);
            }
            let rest = rows.len() - test;
            let mut validation = (rest as f64 * p.validation_fraction).round() as usize;
            if p.validation_fraction > 0.0 && rest >= 3 {
                validation = validation.clamp(1, rest - 2);
            }
            validation = validation.min(rest);
            rows.shuffle(&mut ctx.rng(&[category.as_bytes()]));
            rows[..test].iter().for_each(|&r| split[r] = "test");
            // Test objects are drawn exactly as before validation existed, so adding a
            // validation split never moves an object into or out of test.
            rows[test..test + validation]
                .iter()
                .for_each(|&r| split[r] = "validation");
        }
        let count = |s: &str| split.iter().filter(|&&x| x == s).count();
        let summary = format!(
            "{} train, {} validation, {} test, {} unseen objects",
            count("train"),
            count("validation"),
            count("test"),
            count("unseen")
        );
        let out = TableBuilder::new()
            .column("object_id", ids.clone())
            .column("category", categories.clone())
            .column("split", StringArray::from(split))
            .build()?;
        Ok(Outputs::new().with("split", out).summary(summary))
    }
}
