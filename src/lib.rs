//! calvin-tool: CALVIN dataset toolkit and log converter (library behind the binary).
//!
//! Data flows one way: `source` (CALVIN npz, our MCAP) -> `model` (frames, episodes, annotations) ->
//! `sink` (MCAP, Parquet) and `derive` (scene diffs, poses). MCAP is also a source. `pipeline` cuts runs into shards and merges them; `cli` only parses flags and wires them up.

pub mod cancel;
pub mod cli;
pub mod derive;
pub mod error;
pub mod fsx;
pub mod fuzzing;
pub mod model;
pub mod msg;
pub mod pipeline;
pub mod progress;
pub mod schema;
pub mod sink;
pub mod source;
pub mod testing;
