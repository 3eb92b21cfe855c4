//! One module per subcommand; each opens with what it does and owns its flags.
/// Print a line of a command's result to stdout: `say!(...)?`. A reader that went away
/// (`calvin-tool info ... | head`) ends the command quietly, as Unix tools end: the error makes
/// the command stop, and `main` exits 141 (SIGPIPE's status) without a message.
macro_rules! say {
    ($($t:tt)*) => { $crate::cli::say_text(&format!("{}\n", format_args!($($t)*))) };
}

pub mod convert;
pub mod dump;
pub mod info;
pub mod merge;
pub mod report;
pub mod schema;
pub mod split;
pub mod stats;
pub mod validate;
pub mod verify;
pub mod windows;

use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::{Error, Result};
use crate::model::Scene;
use crate::source::ReadOptions;

/// Options of reading a DATASET that every command shares (given before or after the command).
#[derive(clap::Args, Debug)]
pub struct Reading {
    /// Scene (A, B, C or D) of training recordings whose scene_info.npy is missing (a truncated
    /// archive's split): without it such a split is left out
    #[arg(long, global = true, value_name = "A|B|C|D")]
    pub scene: Option<String>,
    /// DATASET -: the SHA-256 (hex) that the bytes read from standard input must have; on a
    /// mismatch the run fails before anything is written
    #[arg(long, global = true, value_name = "HEX")]
    pub sha256: Option<String>,
    /// DATASET -: MiB of state rows held in memory (432 bytes a frame) before the rest spill to
    /// an unnamed file beside OUT
    #[arg(long, global = true, default_value_t = 512, value_name = "MIB")]
    pub stream_memory_mb: u64,
    /// DATASET http(s)://: range requests in flight at once (docs/http.md)
    #[arg(long, global = true, default_value_t = 8, value_parser = positive, value_name = "N")]
    pub connections: usize,
    /// DATASET http(s)://: where the bytes fetched are kept, so that a rerun fetches only the
    /// rest (default: $XDG_CACHE_HOME/calvin-tool/http, else ~/.cache/calvin-tool/http)
    #[arg(long, global = true, value_name = "DIR")]
    pub cache: Option<std::path::PathBuf>,
    /// DATASET http(s)://: read each frame's state vectors from the first bytes of its member
    /// (where CALVIN's writer puts them), checked by their CRC-32s; the whole member when they
    /// are not there. A later duplicate of a state member is not seen (docs/http.md)
    #[arg(long, global = true)]
    pub state_prefix: bool,
}

impl Reading {
    /// The options every command reads its DATASET with, built once from the flags (and
    /// checked, before any command runs) and passed down to the source readers.
    pub fn options(&self) -> Result<ReadOptions> {
        let scene = match &self.scene {
            None => None,
            Some(s) => Some(
                Scene::from_calvin(&s.to_uppercase())
                    .ok_or_else(|| Error::msg(format!("--scene {s:?}: expected A, B, C or D")))?,
            ),
        };
        if let Some(h) = &self.sha256 {
            if h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(Error::msg(format!(
                    "--sha256 {h:?}: expected 64 hexadecimal digits"
                )));
            }
        }
        Ok(ReadOptions {
            scene,
            sha256: self.sha256.as_ref().map(|h| h.to_lowercase()),
            stream_memory: self.stream_memory_mb.saturating_mul(1 << 20),
            connections: self.connections,
            cache: self.cache.clone(),
            state_prefix: self.state_prefix,
            // A pipe's: set by the commands that write OUT (`pipeline::before_reading`).
            ..ReadOptions::default()
        })
    }
}

/// What every command takes as DATASET (one text for every `--help`).
pub const DATASET_HELP: &str = "CALVIN root (task_D_D, task_ABC_D, task_ABCD_D, calvin_debug_dataset) or one training/ or validation/ folder; one of CALVIN's zip archives as downloaded (complete or truncated, or a folder holding it), or - for one read from standard input; our Parquet output (OUT of convert), or our MCAP (a .mcap file or a folder of them)";

/// clap parser for sizes that must be above 0 (`--lerobot-data-file-mb`).
pub fn positive_f64(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x > 0.0 && x.is_finite() => Ok(x),
        _ => Err(format!("{s:?} is not a positive number")),
    }
}

/// clap parser for counts that must be 1 or more (`--n`), with a plain message for 0 and -1.
pub fn positive(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<i64>() {
        Ok(n) if n >= 1 => Ok(n as usize),
        Ok(n) => Err(format!("must be 1 or more, got {n}")),
        Err(_) => Err(format!("must be a whole number of 1 or more, got {s:?}")),
    }
}

/// Set when stdout's reader went away while a command printed its result.
static STDOUT_CLOSED: AtomicBool = AtomicBool::new(false);

/// Whether a command stopped because stdout's reader went away (a normal end, exit 141).
pub fn stdout_closed() -> bool {
    STDOUT_CLOSED.load(Ordering::SeqCst)
}

/// Write `text` to stdout (what `say!` calls).
pub fn say_text(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            STDOUT_CLOSED.store(true, Ordering::SeqCst);
            Err(Error::msg("stdout was closed"))
        }
        Err(e) => Err(Error::msg(format!("stdout: {e}"))),
    }
}
