//! `report`'s run: the dataset described (`info`'s document, before `--skip-bad` cuts anything),
//! the state members of every frame read once into the page's numbers (derive/report.rs), what
//! `windows` and `split` wrote into DATASET, and the page rendered and written atomically
//! (sink/report). cli/report.rs parses the flags and tells what was written.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::derive::report;
use crate::error::{Error, Result};
use crate::progress;
use crate::sink::report::{check_target, page, write_atomic};
use crate::source::calvin::npz;
use crate::source::describe;
use crate::source::skip::Problem;
use crate::source::{Dataset, ReadOptions};

/// One report run: the flags of `calvin-tool report` (cli/report.rs documents each).
pub struct Request {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub bins: usize,
    pub points: usize,
    pub skip_bad: bool,
    pub force: bool,
    pub quiet: bool,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
}

/// What a report run wrote.
pub struct Summary {
    /// Bytes of the page.
    pub bytes: usize,
    /// Frames of the splits reported.
    pub frames: u64,
    pub splits: usize,
    /// What `--skip-bad` left out.
    pub problems: Vec<Problem>,
}

/// A JSON file DATASET holds (our converted folder), when it is there.
fn json_in(dir: Option<&Path>, rel: &str) -> Result<Option<Value>> {
    let Some(p) = dir.map(|d| d.join(rel)) else {
        return Ok(None);
    };
    if !p.is_file() {
        return Ok(None);
    }
    let text = crate::fsx::read_input_text(&p).map_err(|e| Error::new(&p, e.to_string()))?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| Error::new(&p, format!("is not valid JSON ({e})")))
}

/// Write the report of `a.dataset` to `a.out`.
pub fn run(a: &Request) -> Result<Summary> {
    check_target(&a.out, a.force)?;
    super::refuse_out_inside(&a.dataset, &a.out, true)?;
    // info's numbers describe the dataset as it is on disk, before --skip-bad cuts anything
    let info = describe::open(&a.dataset, &a.read)?;
    let (ds, problems) =
        Dataset::open_frames(&a.dataset, a.skip_bad, &npz::STATE, a.quiet, &a.read)?;
    let splits: Vec<&crate::source::Split> = ds.splits.iter().collect();
    let total: u64 = splits.iter().map(|s| s.frame_count()).sum();
    let pb = progress::bar(total, "report", a.quiet);
    let gathered = report::gather(&splits, a.bins, a.points, |n| pb.inc(n))?;
    pb.finish_and_clear();
    super::warn_notes(&splits);

    // what `windows` and `split` wrote into DATASET (a converted folder), if anything
    let here = a.dataset.is_dir().then_some(a.dataset.as_path());
    let windows = json_in(here, "windows/features.json")?;
    let mut fewshot = Vec::new();
    if let Some(m) = json_in(here, "splits/manifest.json")? {
        for f in m["files"].as_array().into_iter().flatten() {
            let f = f.as_str().unwrap_or("");
            if f.starts_with("splits/fewshot_") && f.ends_with(".json") {
                fewshot.extend(json_in(here, f)?);
            }
        }
    }
    let eval = json_in(here, "splits/eval.json")?;
    let source = std::fs::canonicalize(&a.dataset)
        .unwrap_or(a.dataset.clone())
        .display()
        .to_string();
    let html = page::render(&page::Inputs {
        info: &info,
        ds: &ds,
        gathered: &gathered,
        problems: &problems,
        windows,
        fewshot,
        eval,
        source,
        bins: a.bins,
        points: a.points,
    })
    .map_err(|e| Error::new(&a.out, e))?;
    write_atomic(&a.out, &html, a.force)?;
    Ok(Summary {
        bytes: html.len(),
        frames: total,
        splits: splits.len(),
        problems,
    })
}
