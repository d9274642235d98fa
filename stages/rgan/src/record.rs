//! Networks as bytes: burn's burnpack records, made reproducible, and the `model` table
//! that carries them from `rgan.train` to `reconstruct`.

use std::sync::Mutex;

use arrow_array::{BinaryArray, RecordBatch, StringArray, UInt64Array};
use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor};
use volgrasp_api::{StageError, TableBuilder, column};

use crate::model::{Discriminator, Generator, NetworkConfig};

/// Gives a module's parameters the ids `first`, `first + 1`, … in traversal order. burn
/// draws parameter ids at random and writes them into its records and optimizer states,
/// so without this the same weights would not give the same bytes.
struct Renumber(u64);

impl ModuleMapper for Renumber {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (_, tensor, mapper) = param.consume();
        self.0 += 1;
        Param::from_mapped_value(ParamId::from(self.0), tensor, mapper)
    }
}

/// burn's random number generator is global to the backend, so every network built in
/// this process is built under this lock: two stages initialising networks at once would
/// otherwise interleave their draws.
static INIT: Mutex<()> = Mutex::new(());

/// A fresh generator and discriminator, the same for the same seed.
pub fn init_networks(
    config: &NetworkConfig,
    seed: u64,
    device: &Device,
) -> (Generator, Discriminator) {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    // Renumbering also draws every lazily initialised parameter now, under the lock.
    let generator = Generator::new(config, device).map(&mut Renumber(0));
    let discriminator = Discriminator::new(config, device).map(&mut Renumber(1 << 32));
    (generator, discriminator)
}

/// A generator to load a record into (its random initial weights are overwritten).
fn generator_shell(config: &NetworkConfig, device: &Device) -> Generator {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    Generator::new(config, device).map(&mut Renumber(0))
}

pub fn to_bytes<M: Module>(module: &M) -> Result<Vec<u8>, StageError> {
    let bytes = module
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| StageError::msg(format!("cannot serialise the network: {e}")))?;
    Ok(bytes.to_vec())
}

pub fn from_bytes<M: Module>(module: M, bytes: &[u8], what: &str) -> Result<M, StageError> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .map_err(|e| StageError::msg(format!("{what} is not a readable network record: {e}")))?;
    module.try_load_record(record).map_err(|e| {
        StageError::msg(format!(
            "{what} does not fit the network its config describes: {e}"
        ))
    })
}

/// The `model` table: one row per network with its config (JSON), parameter count and
/// burnpack record.
pub fn model_table(
    config: &NetworkConfig,
    generator: &Generator,
    discriminator: Option<&Discriminator>,
) -> Result<RecordBatch, StageError> {
    let mut names = vec!["generator"];
    let mut counts = vec![generator.num_params() as u64];
    let mut records = vec![to_bytes(generator)?];
    if let Some(d) = discriminator {
        names.push("discriminator");
        counts.push(d.num_params() as u64);
        records.push(to_bytes(d)?);
    }
    let config = serde_json::to_string(config).expect("a config serialises");
    TableBuilder::new()
        .column("network", StringArray::from_iter_values(&names))
        .column(
            "config",
            StringArray::from_iter_values(names.iter().map(|_| &config)),
        )
        .column("parameters", UInt64Array::from(counts))
        .column("record", BinaryArray::from_iter_values(&records))
        .build()
}

/// The generator of a `model` table, on `device`.
pub fn load_generator(
    model: &RecordBatch,
    device: &Device,
) -> Result<(NetworkConfig, Generator), StageError> {
    let names = column::<StringArray>(model, "network")?;
    let row = (0..model.num_rows())
        .find(|&r| names.value(r) == "generator")
        .ok_or_else(|| {
            StageError::msg("the `model` input has no generator: is it the `model` output of an `rgan.train` stage?")
        })?;
    let config: NetworkConfig =
        serde_json::from_str(column::<StringArray>(model, "config")?.value(row))
            .map_err(|e| StageError::msg(format!("the model's config is unreadable: {e}")))?;
    config.validate().map_err(StageError::msg)?;
    let bytes = column::<BinaryArray>(model, "record")?.value(row);
    let generator = from_bytes(
        generator_shell(&config, device),
        bytes,
        "the model's generator",
    )?;
    Ok((config, generator))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Aggregation;

    #[test]
    fn initial_weights_depend_only_on_the_seed_even_across_threads() {
        let config = NetworkConfig {
            size: 32,
            width: 4,
            latent: 32,
            hidden: 64,
            aggregation: Aggregation::Lstm,
            free_space: true,
            observations: true,
        };
        let bytes = move || {
            let (g, d) = init_networks(&config, 5, &Device::flex().autodiff());
            (to_bytes(&g).unwrap(), to_bytes(&d).unwrap())
        };
        let expected = bytes();
        let threads: Vec<_> = (0..4).map(|_| std::thread::spawn(bytes)).collect();
        for t in threads {
            assert!(t.join().unwrap() == expected);
        }
    }
}
