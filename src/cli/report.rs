//! `calvin-tool report DATASET --out report.html [--bins 40] [--points 2000] [--skip-bad]`
//!
//! One self-contained HTML page about a dataset (docs/report.md): a summary (the numbers of
//! `info --json`), annotations per task and scene, a timeline of each split's recordings and
//! language windows, histograms and exact statistics of every RO, SO and relative-action column
//! per split (the numbers of `stats --split NAME`), top-view tracks of the TCP and the blocks per
//! scene, and the windows and few-shot splits DATASET holds. Reads the state members of every
//! frame once; inline SVG (plotters), no script, nothing fetched. Written atomically: an earlier
//! report stays as it was until the new one is complete.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use serde_json::Value;

use crate::derive::report;
use crate::error::{Error, Result};
use crate::progress;
use crate::sink::report::{check_target, page, write_atomic};
use crate::source::calvin::npz;
use crate::source::describe;
use crate::source::Dataset;

/// A dataset report as one HTML page.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// The HTML file to write (e.g. OUT/report.html)
    #[arg(long)]
    pub out: PathBuf,
    /// Histogram bins per column
    #[arg(long, default_value_t = 40, value_parser = crate::cli::positive)]
    pub bins: usize,
    /// Most points drawn per object and scene in the top view
    #[arg(long, default_value_t = 2000, value_parser = crate::cli::positive)]
    pub points: usize,
    /// Leave out missing or corrupt frames and list them in the report
    #[arg(long)]
    pub skip_bad: bool,
    /// Replace a report an earlier run wrote
    #[arg(long)]
    pub force: bool,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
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

pub fn run(a: Args) -> Result<ExitCode> {
    check_target(&a.out, a.force)?;
    crate::pipeline::refuse_out_inside(&a.dataset, &a.out, true)?;
    // info's numbers describe the dataset as it is on disk, before --skip-bad cuts anything
    let info = describe::document(&Dataset::open_lenient(&a.dataset)?)?;
    let (ds, problems) = Dataset::open_frames(&a.dataset, a.skip_bad, &npz::STATE, a.quiet)?;
    let splits: Vec<&crate::source::Split> = ds.splits.iter().collect();
    let total: u64 = splits.iter().map(|s| s.frame_count()).sum();
    let pb = progress::bar(total, "report", a.quiet);
    let gathered = report::gather(&splits, a.bins, a.points, |n| pb.inc(n))?;
    pb.finish_and_clear();
    crate::pipeline::warn_notes(&splits);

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
    if !a.quiet {
        crate::note!(
            "wrote {} ({} KB; {total} frames of {} splits)",
            a.out.display(),
            html.len().div_ceil(1024),
            splits.len()
        );
    }
    crate::pipeline::report_skipped(&problems, &a.out);
    Ok(ExitCode::SUCCESS)
}
