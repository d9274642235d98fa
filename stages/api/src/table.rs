use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{Field, Schema};

use crate::StageError;

/// The tables a stage receives, by input slot name (a list for slots that take many).
#[derive(Default)]
pub struct Inputs {
    tables: BTreeMap<String, Vec<RecordBatch>>,
}

impl Inputs {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with(mut self, slot: &str, table: RecordBatch) -> Self {
        self.insert(slot, table);
        self
    }

    /// Adds a table to `slot` (after those already there).
    pub fn insert(&mut self, slot: &str, table: RecordBatch) {
        self.tables.entry(slot.to_string()).or_default().push(table);
    }

    /// The table of a single-table slot.
    pub fn get(&self, slot: &str) -> Result<&RecordBatch, StageError> {
        self.tables
            .get(slot)
            .and_then(|t| t.first())
            .ok_or_else(|| StageError::msg(format!("input `{slot}` was not connected")))
    }

    /// The tables of a slot that takes many, in the order the pipeline lists them.
    pub fn get_all(&self, slot: &str) -> &[RecordBatch] {
        self.tables.get(slot).map_or(&[], Vec::as_slice)
    }

    /// The table of an optional input: a slot that takes many, given none or one.
    pub fn optional(&self, slot: &str) -> Result<Option<&RecordBatch>, StageError> {
        match self.get_all(slot) {
            [] => Ok(None),
            [table] => Ok(Some(table)),
            more => Err(StageError::msg(format!(
                "input `{slot}` takes at most one table, not {}",
                more.len()
            ))),
        }
    }
}

/// The tables a stage produces, by output name, and a few lines for the run summary.
#[derive(Default)]
pub struct Outputs {
    pub tables: BTreeMap<String, RecordBatch>,
    pub summary: Vec<String>,
}

impl Outputs {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with(mut self, name: &str, table: RecordBatch) -> Self {
        self.tables.insert(name.to_string(), table);
        self
    }

    /// A line the engine prints after the run, e.g. "36 objects in 6 categories".
    pub fn summary(mut self, line: impl Into<String>) -> Self {
        self.summary.push(line.into());
        self
    }
}

/// Builds a table column by column; every column is non-nullable.
#[derive(Default)]
pub struct TableBuilder {
    fields: Vec<Field>,
    columns: Vec<ArrayRef>,
}

impl TableBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn column(mut self, name: &str, array: impl Array + 'static) -> Self {
        self.fields.push(Field::new(
            name,
            array.data_type().clone(),
            array.null_count() > 0,
        ));
        self.columns.push(Arc::new(array));
        self
    }

    pub fn build(self) -> Result<RecordBatch, StageError> {
        let schema = Arc::new(Schema::new(self.fields));
        if self.columns.is_empty() {
            return Ok(RecordBatch::new_empty(schema));
        }
        RecordBatch::try_new(schema, self.columns)
            .map_err(|e| StageError::msg(format!("building a table: {e}")))
    }
}

/// The column `name` of `table`, as the array type `A`, or an error that names both.
pub fn column<'t, A: Array + 'static>(
    table: &'t RecordBatch,
    name: &str,
) -> Result<&'t A, StageError> {
    let array = table.column_by_name(name).ok_or_else(|| {
        let have: Vec<_> = table
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect();
        StageError::msg(format!(
            "input table has no column `{name}` (it has: {})",
            have.join(", ")
        ))
    })?;
    array.as_any().downcast_ref::<A>().ok_or_else(|| {
        StageError::msg(format!(
            "column `{name}` has type {}, not the type this stage reads",
            array.data_type()
        ))
    })
}

/// A list column from one slice of values per row (e.g. a mesh's flattened vertices).
pub fn list_column<T: arrow_array::ArrowPrimitiveType>(
    rows: &[Vec<T::Native>],
) -> arrow_array::ListArray {
    let lengths = rows.iter().map(Vec::len);
    let offsets = arrow_buffer::OffsetBuffer::from_lengths(lengths);
    let values: arrow_array::PrimitiveArray<T> =
        arrow_array::PrimitiveArray::from_iter_values(rows.iter().flat_map(|r| r.iter().copied()));
    let field = Arc::new(Field::new("item", T::DATA_TYPE, false));
    arrow_array::ListArray::new(field, offsets, Arc::new(values), None)
}

/// Row `row` of a list column written by [`list_column`], as a slice.
pub fn list_values<T: arrow_array::ArrowPrimitiveType>(
    list: &arrow_array::ListArray,
    row: usize,
) -> Result<&[T::Native], StageError> {
    let values = list
        .values()
        .as_any()
        .downcast_ref::<arrow_array::PrimitiveArray<T>>()
        .ok_or_else(|| {
            StageError::msg(format!(
                "list column holds {}, not {}",
                list.values().data_type(),
                T::DATA_TYPE
            ))
        })?;
    let offsets = list.value_offsets();
    let (start, end) = (offsets[row] as usize, offsets[row + 1] as usize);
    Ok(&values.values()[start..end])
}

/// `rows` as lines of aligned text: the first column left-aligned (labels), the others
/// right-aligned (numbers), two spaces apart.
pub fn aligned(rows: &[Vec<String>]) -> Vec<String> {
    let columns = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..columns)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|cell| cell.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    rows.iter()
        .map(|row| {
            let cells: Vec<String> = row
                .iter()
                .zip(&widths)
                .enumerate()
                .map(|(c, (cell, &w))| {
                    let pad = " ".repeat(w - cell.chars().count());
                    if c == 0 {
                        format!("{cell}{pad}")
                    } else {
                        format!("{pad}{cell}")
                    }
                })
                .collect();
            cells.join("  ").trim_end().to_string()
        })
        .collect()
}
