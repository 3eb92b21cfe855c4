//! calvin-tool: CALVIN dataset toolkit and log converter (library behind the binary).
//!
//! Module map: data flows down this list and no module uses one above it.
//!
//! - `cli`: one module per subcommand: usage text, flags, and one call into `pipeline`.
//! - `pipeline`: runs. `convert` (a source's frames -> the sinks, inside the output
//!   transaction), `windows`, `stats`, `split`; `stream`, the reading half they share (ordered,
//!   bounded, parallel; units written one per core); `shard` and `merge` for sharded runs.
//! - `sink`: outputs. `Sink` + `Feed` (sink/mod.rs) are what a convert output implements
//!   (`mcap`, `parquet`, `lerobot`, `calvin`); `npy`, `report`; `output`, the transaction (lock,
//!   staging, commit). A new output: a module here with a `Sink` impl and a `--to` value.
//! - `derive`: values computed from frames: features and scene diffs, poses, windows, stats,
//!   few-shot draws, defects, the report's numbers.
//! - `source`: every readable form of a dataset as one `Dataset` (`source/calvin` npz and
//!   pickles, read from a folder, a zip archive or a pipe through `calvin::Tree`; `source/zip`
//!   the archives themselves: central directory, local-header scan, stream, verify;
//!   `source/zipfmt` the zip records both zip readers parse; `source/mcap`, `source/parquet`).
//!   A new source: a `FrameStore` variant here.
//! - `msg`: MCAP topics and message encodings (our MCAP is written by `sink` and read back by
//!   `source`). `schema`: the field lists (one source of truth).
//! - `model`: the frame model (Frame, Episode, Annotation, Piece, Scene, Shard, tasks).
//! - below them all, in this order: `progress`, `cancel` (signals), `fsx` (file-system rules and
//!   the OUT lock's name), `error`, `console` (`note!`: a line to stderr, for every layer);
//!   `testing` for tests.
//!
//! `tests/layers.rs` checks this order on every `crate::` reference outside tests.

pub mod cancel;
pub mod cli;
pub mod console;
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
