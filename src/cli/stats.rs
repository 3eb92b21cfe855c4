//! `calvin-tool stats DATASET --out OUT [--split training] [--scene-diff backward|forward]
//!  [--block-order colour|raw] [--calvin-yaml]`
//!
//! For every numeric frame column (RO, SO, actions, relative actions, raw and scaled scene
//! diffs) over one split (training by default): count, mean, std (population, ddof 0, as numpy
//! and CALVIN), min, max, and exact 1/10/50/90/99 % quantiles (numpy's `linear`). Writes
//! `OUT/stats.json`: `{"split", "frames", "columns": {name: {count, mean, std, min, max, q01,
//! q10, q50, q90, q99}}, "partials": {name: exact mergeable sums}, ...}`. `--calvin-yaml` also
//! writes `OUT/statistics.yaml` in CALVIN's structure (robot_obs and scene_obs NormalizeVector
//! mean/std over CALVIN's raw vectors, act_min_bound/act_max_bound over `actions`).
//!
//! Sharded runs: `--episodes A..B` describes only those episodes (indices, end exclusive);
//! `stats --merge S1/stats.json S2/stats.json ... --out OUT` combines their exact partials into the
//! same mean/std/min/max/count, bit for bit, as one run over all of them. Quantiles cannot be merged
//! exactly and are written as null by a merge.

use std::path::PathBuf;
use std::process::ExitCode;

use rayon::prelude::*;
use serde_json::{json, Map, Value};

use crate::derive::features;
use crate::derive::stats::{Column, Partial};
use crate::error::{Error, IoContext, Result};
use crate::model::BlockOrder;
use crate::progress;
use crate::schema::DiffDirection;
use crate::sink::output::{Output, Spec};
use crate::sink::temp_name;
use crate::sink::write_json;
use crate::source::calvin::npz;
use crate::source::Dataset;

/// stats' outputs in OUT; stats.json is its manifest, moved into place last.
const SPEC: Spec = Spec {
    manifest: "stats.json",
    owns: &["statistics.yaml", "stats_problems.json"],
};

/// Column statistics (and CALVIN's statistics.yaml) over a split.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Output folder: OUT/stats.json (and OUT/statistics.yaml with --calvin-yaml)
    #[arg(long)]
    pub out: PathBuf,
    /// The split to describe (default: training, or the one split DATASET has)
    #[arg(long)]
    pub split: Option<String>,
    /// Only these episodes (a shard): START..END, indices sorted by start frame, END exclusive
    #[arg(long, value_parser = parse_range)]
    pub episodes: Option<(usize, usize)>,
    /// Combine the stats.json files of shards (DATASET is then the first of them)
    #[arg(long, num_args = 1.., value_name = "STATS_JSON")]
    pub merge: Vec<PathBuf>,
    /// Scene-diff convention of the diff columns: backward (diff_*, sdiff_*) or forward (fdiff_*, fsdiff_*)
    #[arg(long, value_enum, default_value = "backward")]
    pub scene_diff: DiffDirection,
    /// Block columns by colour (default) or in CALVIN's raw per-scene slot order
    #[arg(long, value_enum, default_value = "colour")]
    pub block_order: BlockOrder,
    /// Also write OUT/statistics.yaml in CALVIN's own structure
    #[arg(long)]
    pub calvin_yaml: bool,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
    /// Replace the stats.json (and statistics.yaml) an earlier run wrote into OUT
    #[arg(long)]
    pub force: bool,
    /// Leave out missing or corrupt frames and list them in OUT/stats_problems.json
    #[arg(long)]
    pub skip_bad: bool,
}

fn yaml_list(v: &[f64], indent: &str) -> String {
    // `{:?}` prints the shortest text that parses back to the same f64 (YAML reads it as a float)
    v.iter().map(|x| format!("{indent}- {x:?}\n")).collect()
}

fn parse_range(s: &str) -> std::result::Result<(usize, usize), String> {
    let (a, b) = s.split_once("..").ok_or("expected START..END")?;
    let (a, b) = (
        a.parse::<usize>().map_err(|e| e.to_string())?,
        b.parse::<usize>().map_err(|e| e.to_string())?,
    );
    if a >= b {
        return Err("START must be below END".into());
    }
    Ok((a, b))
}

/// `--merge`: add the shards' partials; mean/std/min/max/count as a single run gives them.
fn merge(a: &Args) -> Result<ExitCode> {
    let files: Vec<PathBuf> = std::iter::once(a.dataset.clone())
        .chain(a.merge.iter().cloned())
        .collect();
    let mut total: Vec<(String, Partial)> = Vec::new();
    let mut frames = 0;
    let mut split: Option<String> = a.split.clone();
    for f in &files {
        let text = std::fs::read_to_string(f).at(f)?;
        let doc: Value = serde_json::from_str(&text).map_err(|e| Error::new(f, e.to_string()))?;
        frames += doc["frames"].as_u64().unwrap_or(0);
        let s = doc["split"].as_str().unwrap_or("training").to_string();
        match &split {
            Some(want) if *want != s => {
                return Err(Error::new(
                    f,
                    format!("describes split {s:?}, not {want:?}"),
                ))
            }
            _ => split = Some(s),
        }
        let parts = doc["partials"]
            .as_object()
            .ok_or_else(|| Error::new(f, "no partials (not a calvin-tool stats.json)"))?;
        if total.is_empty() {
            total = parts
                .keys()
                .map(|k| (k.clone(), Partial::default()))
                .collect();
        }
        for (name, p) in total.iter_mut() {
            let q = parts
                .get(name)
                .and_then(Partial::from_json)
                .ok_or_else(|| Error::new(f, format!("no partial for {name}")))?;
            p.merge(&q);
        }
    }
    let mut columns = Map::new();
    let mut partials = Map::new();
    for (name, p) in &total {
        let mut c =
            json!({"count": p.count, "mean": p.mean(), "std": p.std(), "min": p.min, "max": p.max});
        for (k, _) in crate::derive::stats::QUANTILES {
            c[k] = Value::Null;
        }
        columns.insert(name.clone(), c);
        partials.insert(name.clone(), p.to_json());
    }
    let out = Output::begin(&a.out, SPEC, a.force)?;
    write_json(
        &out.dir().join(SPEC.manifest),
        &json!({
            "files": [SPEC.manifest],
            "split": split, "frames": frames, "merged_from": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
            "quantiles": "null: exact quantiles cannot be merged from shards; run stats over the whole split for them",
            "std": "population (ddof = 0)", "columns": Value::Object(columns), "partials": Value::Object(partials),
        }),
    )?;
    out.commit()?;
    Ok(ExitCode::SUCCESS)
}

pub fn run(a: Args) -> Result<ExitCode> {
    if !a.merge.is_empty() {
        return merge(&a);
    }
    let (ds, problems) = Dataset::open_frames(&a.dataset, a.skip_bad, &npz::STATE, a.quiet)?;
    let s = match &a.split {
        Some(name) => ds.split(name).ok_or_else(|| {
            let have: Vec<&str> = ds.splits.iter().map(|s| s.name.as_str()).collect();
            Error::new(
                &ds.root,
                format!(
                    "no split {name:?} here (it has {}; choose one with --split)",
                    have.join(", ")
                ),
            )
        })?,
        None if ds.splits.len() == 1 => &ds.splits[0],
        None => ds.split("training").ok_or_else(|| {
            Error::new(&ds.root, "no training split here: choose one with --split")
        })?,
    };
    let split_name = s.name.clone();
    let fields = features::all_fields(a.block_order, a.scene_diff);
    let mut cols: Vec<Column> = (0..fields.len()).map(|_| Column::default()).collect();
    let mut raw_scene: Vec<Partial> = vec![Partial::default(); 24];
    let (lo, hi) = a.episodes.unwrap_or((0, s.episodes.len()));
    let episodes = s.episodes.get(lo..hi.min(s.episodes.len())).unwrap_or(&[]);
    if episodes.is_empty() {
        return Err(Error::new(
            &ds.root,
            format!(
                "no episodes in {lo}..{hi} of {} ({} episodes)",
                split_name,
                s.episodes.len()
            ),
        ));
    }
    let n_frames: u64 = episodes.iter().map(|e| e.len()).sum();
    let pb = progress::bar(n_frames, &split_name, a.quiet);
    for ep in episodes {
        let frames = s.episode_frames(ep, |n| pb.inc(n))?;
        let rows = features::episode_rows(&frames, ep.scene, a.block_order, a.scene_diff);
        // Columns are independent (and exact sums do not depend on order): one task each.
        cols.par_iter_mut().enumerate().for_each(|(j, c)| {
            c.values.reserve(rows.len());
            rows.iter().for_each(|r| c.add(r[j]));
        });
        raw_scene.par_iter_mut().enumerate().for_each(|(j, p)| {
            frames.iter().for_each(|f| p.add(f.scene_obs[j]));
        });
    }
    pb.finish_and_clear();
    let summaries: Vec<Value> = cols.par_iter_mut().map(|c| c.summary()).collect();
    let mut columns = Map::new();
    let mut partials = Map::new();
    for ((f, c), summary) in fields.iter().zip(&cols).zip(summaries) {
        partials.insert(f.name.clone(), c.partial.to_json());
        columns.insert(f.name.clone(), summary);
    }
    let ro: Vec<&Partial> = cols[..15].iter().map(|c| &c.partial).collect();
    let act: Vec<&Partial> = cols[39..46].iter().map(|c| &c.partial).collect();
    let calvin = json!({
        "robot_obs": {"mean": ro.iter().map(|p| p.mean()).collect::<Vec<_>>(), "std": ro.iter().map(|p| p.std()).collect::<Vec<_>>()},
        "scene_obs": {"mean": raw_scene.iter().map(|p| p.mean()).collect::<Vec<_>>(), "std": raw_scene.iter().map(|p| p.std()).collect::<Vec<_>>(),
                      "note": "CALVIN's raw scene_obs (scene-dependent block slots), as CALVIN's loaders normalise it"},
        "act_min_bound": act.iter().map(|p| p.min).collect::<Vec<_>>(),
        "act_max_bound": act.iter().map(|p| p.max).collect::<Vec<_>>(),
    });
    crate::cli::warn_notes(&[s], a.quiet);
    let out = Output::begin(&a.out, SPEC, a.force)?;
    let mut files = vec![SPEC.manifest.to_string()];
    if a.calvin_yaml {
        files.push("statistics.yaml".into());
    }
    if a.skip_bad {
        files.push("stats_problems.json".into());
        crate::cli::write_problems(&out.dir().join("stats_problems.json"), &problems)?;
    }
    let mut doc = json!({
        "split": split_name,
        "frames": n_frames,
        "episodes": episodes.len(),
        "episode_range": [lo, lo + episodes.len()],
        "source": ds.root.display().to_string(),
        "tool": "calvin-tool", "version": env!("CARGO_PKG_VERSION"),
        "scene_diff": a.scene_diff,
        "block_order": a.block_order,
        "std": "population (ddof = 0)",
        "quantiles": "exact, numpy's linear method",
        "columns": Value::Object(columns),
        "calvin": calvin,
        "partials": Value::Object(partials),
        "skip_bad": a.skip_bad,
        "problems": problems,
    });
    if a.calvin_yaml {
        let target = "calvin_models.calvin_agent.utils.transforms.NormalizeVector";
        let c = &doc["calvin"];
        let v = |x: &Value| {
            x.as_array()
                .unwrap()
                .iter()
                .map(|y| y.as_f64().unwrap())
                .collect::<Vec<_>>()
        };
        let mut y = String::new();
        for key in ["robot_obs", "scene_obs"] {
            y += &format!(
                "{key}:\n- _target_: {target}\n  mean:\n{}  std:\n{}",
                yaml_list(&v(&c[key]["mean"]), "  "),
                yaml_list(&v(&c[key]["std"]), "  ")
            );
        }
        y += &format!(
            "act_min_bound:\n{}act_max_bound:\n{}",
            yaml_list(&v(&c["act_min_bound"]), ""),
            yaml_list(&v(&c["act_max_bound"]), "")
        );
        let path = out.dir().join("statistics.yaml");
        let tmp = temp_name(&path);
        std::fs::write(&tmp, y).at(&tmp)?;
        std::fs::rename(&tmp, &path).at(&path)?;
    }
    doc["files"] = json!(files);
    write_json(&out.dir().join(SPEC.manifest), &doc)?;
    out.commit()?;
    crate::cli::report_skipped(&problems, &a.out.join("stats_problems.json"));
    if !a.quiet {
        eprintln!(
            "wrote {} ({} columns over {n_frames} {} frames)",
            a.out.join("stats.json").display(),
            fields.len(),
            split_name
        );
    }
    Ok(ExitCode::SUCCESS)
}
