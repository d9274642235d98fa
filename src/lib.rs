//! The volgrasp engine: pipeline files, the content-addressed cache, the scheduler, and
//! the command line. What each stage computes lives in the `stages/` crates; the engine
//! meets them only through `volgrasp_api` and [`registry`].

pub mod cache;
pub mod cli;
pub mod compare;
pub mod diagnostic;
pub mod executor;
pub mod export;
mod file_index;
mod noop;
mod output;
pub mod pipeline;
pub mod progress;
pub mod registry;
pub mod remote;
pub mod report;
pub mod run;
pub mod slurm;
pub mod store;
mod tables;

pub use registry::Registry;
pub use volgrasp_api as api;
