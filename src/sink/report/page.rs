//! The report page: one self-contained HTML file (inline CSS and SVG, no script, nothing fetched).
//! Every figure has a title and its numbers beside it (a table, or one in `<details>`). Numbers a
//! test or a script may want carry `data-k` (what it is) and, for floats, `data-v` (the exact
//! value, shortest round-trip text; the cell shows it rounded).

use std::fmt::Write;

use serde_json::Value;

use super::charts::{self, hex, scene_colour};
use super::html::esc;
use crate::derive::report::{ColumnReport, Gathered, Tracks};
use crate::derive::stats::QUANTILES;
use crate::model::{Annotation, Scene, TASKS};
use crate::source::skip::Problem;
use crate::source::{Dataset, FrameStore, Split, DEFAULT_LANG};

/// Everything the page shows.
pub struct Inputs<'a> {
    /// `info --json`'s document of the same dataset (the summary's numbers).
    pub info: &'a Value,
    pub ds: &'a Dataset,
    pub gathered: &'a Gathered,
    /// What `--skip-bad` left out.
    pub problems: &'a [Problem],
    /// `windows/features.json` and the few-shot split files, when DATASET holds them.
    pub windows: Option<Value>,
    pub fewshot: Vec<Value>,
    pub eval: Option<Value>,
    pub source: String,
    pub bins: usize,
    pub points: usize,
}

/// A float as shown: 5 significant digits.
fn show(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    if v.abs() >= 1e-3 && v.abs() < 1e5 {
        let digits = (4 - v.abs().max(1e-300).log10().floor() as i32).clamp(0, 8) as usize;
        format!("{v:.digits$}")
    } else {
        format!("{v:.4e}")
    }
}

/// A table cell holding an exact float.
fn fcell(key: &str, v: f64) -> String {
    format!(
        "<td data-k=\"{}\" data-v=\"{v:?}\">{}</td>",
        esc(key),
        show(v)
    )
}

fn icell(key: &str, v: impl std::fmt::Display) -> String {
    format!("<td data-k=\"{}\">{}</td>", esc(key), esc(&v.to_string()))
}

/// A value from one of our JSON outputs (features.json, fewshot_*.json), escaped: these are
/// inputs too (a DATASET may be anybody's folder), and serde_json's Display escapes quotes for
/// JSON, not `<` for HTML.
fn jv(v: &Value) -> String {
    esc(&v.as_str().map_or_else(|| v.to_string(), str::to_string))
}

/// One split's figure under its heading (id `{kind}-{split}`).
fn split_figure(o: &mut String, kind: &str, split: &str, svg: &str, caption: &str, details: &str) {
    let _ = writeln!(o, "<h3>{}</h3>", esc(split));
    o.push_str(&figure(&format!("{kind}-{split}"), svg, caption, details));
}

fn figure(id: &str, svg: &str, caption: &str, details: &str) -> String {
    format!(
        "<figure id=\"{id}\">{svg}<figcaption>{caption}</figcaption>{details}</figure>\n",
        id = esc(id)
    )
}

fn legend_scenes(missing: bool) -> String {
    let mut o = String::from("<p class=\"legend\">");
    for s in Scene::ALL {
        let _ = write!(
            o,
            "<span><i style=\"background:{}\"></i>scene {}</span>",
            hex(scene_colour(s)),
            s.letter()
        );
    }
    if missing {
        let _ = write!(
            o,
            "<span><i style=\"background:{}\"></i>frames left out (--skip-bad)</span>",
            hex(charts::MISSING)
        );
    }
    o + "</p>"
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:0 auto;max-width:1000px;padding:0 16px 48px;color:#111;line-height:1.4}
h1{font-size:1.6em}h2{border-bottom:2px solid #0072B2;padding-bottom:2px;margin-top:2em}
table{border-collapse:collapse;margin:8px 0;font-size:.85em}th,td{border:1px solid #bbb;padding:2px 6px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}figure{margin:12px 0}figcaption{font-size:.9em;color:#333}
svg{max-width:100%;height:auto}details{margin:6px 0}summary{cursor:pointer;color:#0057a0}
.legend span{margin-right:14px;font-size:.9em}.legend i{display:inline-block;width:12px;height:12px;margin-right:4px;vertical-align:-1px}
nav a{margin-right:12px}.wide{overflow-x:auto;width:calc(100vw - 48px);margin-left:calc(50% - 50vw + 24px)}.wide table{margin:8px auto}td:nth-child(2),td[data-v]{white-space:nowrap}.note{color:#555;font-size:.9em}.tracks{display:flex;flex-wrap:wrap;gap:8px}";

/// The whole page.
pub fn render(i: &Inputs) -> Result<String, String> {
    let mut o = String::with_capacity(1 << 20);
    let _ = write!(
        o,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>CALVIN dataset report: {src}</title><style>{STYLE}</style></head><body>\n\
         <h1>CALVIN dataset report</h1>\n<p>Source <code data-k=\"source\">{src}</code>, \
         written by calvin-tool <span data-k=\"version\">{ver}</span>. Statistics are exact \
         (population std, numpy's linear quantiles), the same numbers as <code>calvin-tool stats \
         --split NAME</code>; histograms have {bins} equal bins between each column's min and max \
         (numpy's <code>np.histogram</code>).</p>\n<nav><a href=\"#summary\">Summary</a>\
         <a href=\"#tasks\">Annotations per task</a><a href=\"#timeline\">Timeline</a>\
         <a href=\"#distributions\">Distributions</a><a href=\"#tracks\">Top view</a>\
         <a href=\"#windows\">Windows and splits</a><a href=\"#defects\">Data defects</a></nav>\n",
        src = esc(&i.source),
        ver = env!("CARGO_PKG_VERSION"),
        bins = i.bins
    );
    summary(&mut o, i);
    tasks(&mut o, i)?;
    timeline(&mut o, i)?;
    distributions(&mut o, i)?;
    tracks(&mut o, i)?;
    windows(&mut o, i);
    defects(&mut o, i);
    o.push_str("</body></html>\n");
    Ok(o)
}

/// What `calvin-tool validate` would report that does not stop a report: states shared by two
/// splits, side-file warnings, and what `--skip-bad` left out.
fn defects(o: &mut String, i: &Inputs) {
    o.push_str("<section id=\"defects\"><h2>Data defects</h2>\n");
    let mut items: Vec<String> = Vec::new();
    for d in &i.gathered.duplicates {
        items.push(format!(
            "<li data-k=\"defects.duplicates.{}.{}\" data-v=\"{}\">{}</li>",
            esc(&d.a),
            esc(&d.b),
            d.count,
            esc(&d.to_string())
        ));
    }
    for s in &i.ds.splits {
        for w in &s.warnings {
            items.push(format!("<li>{}</li>", esc(&w.to_string())));
        }
    }
    for p in i.problems {
        items.push(format!(
            "<li>left out by --skip-bad: {} {} {}-{} ({}): {}</li>",
            esc(&p.split),
            p.kind,
            p.first_frame,
            p.last_frame,
            esc(&p.file),
            esc(&p.reason)
        ));
    }
    if items.is_empty() {
        o.push_str(
            "<p id=\"no-defects\">None found: no frame's state appears in two splits, the side \
             files read cleanly, nothing was left out (<code>calvin-tool validate</code> also \
             decodes every member of every frame).</p>\n",
        );
    } else {
        let _ = writeln!(o, "<ul id=\"defect-list\">{}</ul>", items.concat());
    }
    o.push_str("</section>\n");
}

fn default_lang(split: &Value) -> Option<&Value> {
    split["lang_folders"]
        .as_array()?
        .iter()
        .find(|l| l["name"] == DEFAULT_LANG)
}

fn summary(o: &mut String, i: &Inputs) {
    o.push_str(
        "<section id=\"summary\"><h2>Summary</h2>\n<table><tr><th>split</th><th>scenes</th>\
        <th>recordings</th><th>frames</th><th>npz files</th><th>gaps</th><th>frames in gaps</th>\
        <th>stray files</th><th>annotations</th><th>tasks annotated</th><th>language folders</th>\
        <th>problems</th></tr>\n",
    );
    let splits = i.info["splits"].as_array().cloned().unwrap_or_default();
    for s in &splits {
        let name = s["name"].as_str().unwrap_or("");
        let k = |f: &str| format!("summary.{name}.{f}");
        let mut scenes: Vec<&str> = s["episode_list"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|e| e["scene"].as_str())
            .collect();
        scenes.sort_unstable();
        scenes.dedup();
        let gaps = s["gaps"].as_array().cloned().unwrap_or_default();
        let gap_frames: u64 = gaps
            .iter()
            .map(|g| g[1].as_u64().unwrap_or(0) + 1 - g[0].as_u64().unwrap_or(0))
            .sum();
        let lang = default_lang(s);
        let ann = lang.map_or(0, |l| l["annotations"].as_u64().unwrap_or(0));
        let tasks = lang.map_or(0, |l| {
            l["tasks"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|t| t["annotations"].as_u64().unwrap_or(0) > 0)
                .count()
        });
        let folders: Vec<String> = s["lang_folders"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|l| {
                format!(
                    "{} ({}, width {})",
                    l["name"].as_str().unwrap_or(""),
                    l["annotations"],
                    l["embedding_dim"]
                )
            })
            .collect();
        let problems = s["problems"].as_array().map_or(0, |p| p.len())
            + i.problems.iter().filter(|p| p.split == name).count();
        let npz = s["npz_files"]
            .as_u64()
            .map_or("-".to_string(), |n| n.to_string());
        let _ = writeln!(
            o,
            "<tr><td>{}</td>{}{}{}{}{}{}{}{}{}<td>{}</td>{}</tr>",
            esc(name),
            icell(&k("scenes"), scenes.join(" ")),
            icell(&k("episodes"), &s["episodes"]),
            icell(&k("frames"), &s["frames"]),
            icell(&k("npz_files"), npz),
            icell(&k("gaps"), gaps.len()),
            icell(&k("gap_frames"), gap_frames),
            icell(
                &k("stray_frames"),
                s["stray_frames"].as_array().map_or(0, |a| a.len())
            ),
            icell(&k("annotations"), ann),
            icell(&k("tasks"), tasks),
            esc(&folders.join(", ")),
            icell(&k("problems"), problems)
        );
    }
    o.push_str("</table>\n<p class=\"note\">Recordings: CALVIN's episodes (<code>ep_start_end_ids.npy</code>). \
        Gaps: frame ids between recordings that this folder does not hold (in CALVIN, the other split's). \
        Annotations: the <code>lang_annotations</code> folder.</p>\n");
    let listed: Vec<String> = splits
        .iter()
        .flat_map(|s| s["problems"].as_array().cloned().unwrap_or_default())
        .filter_map(|p| p.as_str().map(esc))
        .chain(i.problems.iter().map(|p| {
            esc(&format!(
                "{} {} {}-{} ({}): {}",
                p.split, p.kind, p.first_frame, p.last_frame, p.file, p.reason
            ))
        }))
        .collect();
    if listed.is_empty() {
        o.push_str("<p data-k=\"problems\">No problems found: every frame of every recording was read.</p>\n");
    } else {
        let _ = write!(
            o,
            "<details open data-k=\"problems\"><summary>{} problems (left out of every number below)</summary><ul>",
            listed.len()
        );
        for p in listed {
            let _ = write!(o, "<li>{p}</li>");
        }
        o.push_str("</ul></details>\n");
    }
    o.push_str("</section>\n");
}

/// The split's annotations in the default language folder (none without one).
fn annotations(split: &Split) -> &[Annotation] {
    split
        .lang_folder(DEFAULT_LANG)
        .map_or(&[][..], |l| &l.annotations[..])
}

/// Task names in CALVIN's order, then tasks CALVIN does not list (as `info` orders them).
fn task_rows(split: &Split) -> (Vec<String>, Vec<[u64; 4]>, Vec<u64>) {
    let mut names: Vec<String> = TASKS.iter().map(|t| t.to_string()).collect();
    let anns = annotations(split);
    let mut unknown: Vec<String> = anns
        .iter()
        .filter(|a| a.task_id.is_none())
        .map(|a| a.task.clone())
        .collect();
    unknown.sort_unstable();
    unknown.dedup();
    names.extend(unknown);
    let mut counts = vec![[0u64; 4]; names.len()];
    // annotations whose window lies in no recording have no scene: counted in the total only
    let mut totals = vec![0u64; names.len()];
    for a in anns {
        let t = a
            .task_id
            .unwrap_or_else(|| names.iter().position(|n| *n == a.task).expect("listed"));
        totals[t] += 1;
        if let Some(ep) = a.episode.and_then(|e| split.episodes.get(e)) {
            let s = Scene::ALL
                .iter()
                .position(|&s| s == ep.scene)
                .expect("scene");
            counts[t][s] += 1;
        }
    }
    (names, counts, totals)
}

fn tasks(o: &mut String, i: &Inputs) -> Result<(), String> {
    o.push_str("<section id=\"tasks\"><h2>Annotations per task</h2>\n");
    o.push_str(&legend_scenes(false));
    for s in &i.ds.splits {
        let (names, counts, totals) = task_rows(s);
        let svg = charts::task_bars(
            &format!("Annotations per task, {} split, by scene", s.name),
            &names,
            &counts,
        )?;
        let mut t = String::from(
            "<details><summary>Numbers</summary><table><tr><th>task</th><th>A</th><th>B</th><th>C</th><th>D</th><th>total</th></tr>",
        );
        for (n, (c, tot)) in names.iter().zip(counts.iter().zip(&totals)) {
            let _ = write!(t, "<tr><td>{}</td>", esc(n));
            for (sc, k) in Scene::ALL.iter().zip(c) {
                t += &icell(&format!("tasks.{}.{n}.{}", s.name, sc.letter()), k);
            }
            t += &icell(&format!("tasks.{}.{n}", s.name), tot);
            t += "</tr>";
        }
        t += "</table></details>";
        let total: u64 = totals.iter().sum();
        split_figure(
            o,
            "tasks",
            &s.name,
            &svg,
            &format!(
                "{}: {total} annotations of {} tasks ({DEFAULT_LANG}), stacked by the scene of their recording.",
                esc(&s.name),
                totals.iter().filter(|&&k| k > 0).count()
            ),
            &t,
        );
    }
    o.push_str("</section>\n");
    Ok(())
}

fn timeline(o: &mut String, i: &Inputs) -> Result<(), String> {
    o.push_str("<section id=\"timeline\"><h2>Timeline</h2>\n<p class=\"note\">Each split's frame ids \
        left to right: its recordings coloured by scene (frames left out by <code>--skip-bad</code> in \
        vermillion), and below, how many language windows (CALVIN's <code>[start, end)</code>) cover \
        the frames at each point (the most over any frame of a pixel-wide span).</p>\n");
    o.push_str(&legend_scenes(true));
    for s in &i.ds.splits {
        let missing: Vec<(u64, u64)> = i
            .problems
            .iter()
            .filter(|p| p.split == s.name && p.kind != "annotation")
            .map(|p| (p.first_frame, p.last_frame))
            .collect();
        let lo = s
            .episodes
            .iter()
            .map(|e| e.start)
            .chain(missing.iter().map(|m| m.0))
            .min();
        let hi = s
            .episodes
            .iter()
            .map(|e| e.end)
            .chain(missing.iter().map(|m| m.1))
            .max();
        let (Some(lo), Some(hi)) = (lo, hi) else {
            let _ = writeln!(o, "<p>{}: no recordings.</p>", esc(&s.name));
            continue;
        };
        let anns = annotations(s);
        let cov = crate::derive::report::coverage(anns, lo, hi, 800);
        let recs: Vec<(u64, u64, Scene)> = s
            .episodes
            .iter()
            .map(|e| (e.start, e.end, e.scene))
            .collect();
        let svg = charts::timeline(
            &format!(
                "Timeline of the {} split: recordings and language windows",
                s.name
            ),
            &recs,
            &missing,
            &cov,
            lo,
            hi,
        )?;
        let mut t = String::from("<details><summary>Recordings</summary><table><tr><th>recording</th><th>first frame</th><th>last frame</th><th>frames</th><th>scene</th><th>annotations</th></tr>");
        for e in &s.episodes {
            let n = anns.iter().filter(|a| a.episode == Some(e.index)).count();
            let k = |f: &str| format!("recording.{}.{}.{f}", s.name, e.index);
            let _ = write!(
                t,
                "<tr><td>{}</td>{}{}{}<td>{}</td>{}</tr>",
                e.index,
                icell(&k("first"), e.start),
                icell(&k("last"), e.end),
                icell(&k("frames"), e.len()),
                e.scene.letter(),
                icell(&k("annotations"), n)
            );
        }
        t += "</table>";
        let gaps = s.gaps();
        if !gaps.is_empty() {
            let g: Vec<String> = gaps.iter().map(|(a, b)| format!("{a}-{b}")).collect();
            let _ = write!(t, "<p>Gaps (frame ids, inclusive): {}</p>", g.join(", "));
        }
        t += "</details>";
        split_figure(
            o,
            "timeline",
            &s.name,
            &svg,
            &format!(
                "{}: frame ids {lo} to {hi}, {} recordings, {} windows, at most {} over one frame.",
                esc(&s.name),
                s.episodes.len(),
                anns.len(),
                cov.iter().max().unwrap_or(&0)
            ),
            &t,
        );
    }
    o.push_str("</section>\n");
    Ok(())
}

fn stats_table(split: &str, cols: &[&ColumnReport]) -> String {
    let mut t = String::from("<div class=\"wide\"><table><tr><th>column</th><th>unit</th><th>count</th><th>mean</th><th>std</th><th>min</th>");
    for (k, _) in QUANTILES {
        let _ = write!(t, "<th>{k}</th>");
    }
    t += "<th>max</th></tr>";
    for c in cols {
        let n = &c.field.name;
        let key = |st: &str| format!("stats.{split}.{n}.{st}");
        let _ = write!(
            t,
            "<tr><td>{}</td><td>{}</td>{}",
            esc(n),
            esc(&c.field.unit),
            icell(&key("count"), &c.summary["count"])
        );
        let mut stats = vec!["mean", "std", "min"];
        stats.extend(QUANTILES.iter().map(|(k, _)| *k));
        stats.push("max");
        for st in stats {
            t += &fcell(&key(st), c.summary[st].as_f64().unwrap_or(f64::NAN));
        }
        t += "</tr>";
    }
    t += "</table></div>";
    t
}

fn hist_table(split: &str, cols: &[&ColumnReport]) -> String {
    let mut t = String::from("<details><summary>Histogram counts</summary><table><tr><th>column</th><th>first edge</th><th>last edge</th><th>counts, bin by bin</th></tr>");
    for c in cols {
        let h = &c.hist;
        let counts: Vec<String> = h.counts.iter().map(|k| k.to_string()).collect();
        let edges: Vec<String> = h.edges.iter().map(|e| format!("{e:?}")).collect();
        let _ = write!(
            t,
            "<tr data-k=\"hist.{split}.{n}\" data-edges=\"{}\" data-counts=\"{}\"><td>{n}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            edges.join(" "),
            counts.join(" "),
            show(h.edges[0]),
            show(*h.edges.last().unwrap()),
            counts.join(" "),
            n = esc(&c.field.name),
            split = esc(split)
        );
    }
    t += "</table></details>";
    t
}

fn distributions(o: &mut String, i: &Inputs) -> Result<(), String> {
    o.push_str("<section id=\"distributions\"><h2>Distributions</h2>\n<p class=\"note\">Histograms of \
        every RO, SO (blocks by colour) and relative-action column, per split; black line: mean, grey \
        lines: the 1 % and 99 % quantiles.</p>\n");
    for s in &i.gathered.splits {
        let _ = writeln!(o, "<h3>{} ({} frames)</h3>", esc(&s.name), s.frames);
        for (group, per_row) in [("RO", 5), ("SO", 6), ("relative actions", 4)] {
            let cols: Vec<&ColumnReport> = s.columns.iter().filter(|c| c.group == group).collect();
            let svg = charts::histograms(
                &format!("Histograms of the {group} columns, {} split", s.name),
                &cols,
                per_row,
            )?;
            let details = stats_table(&s.name, &cols) + &hist_table(&s.name, &cols);
            o.push_str(&figure(
                &format!("hist-{}-{}", s.name, group.replace(' ', "-")),
                &svg,
                &format!("{group}, {} split: {} columns.", esc(&s.name), cols.len()),
                &details,
            ));
        }
    }
    o.push_str("</section>\n");
    Ok(())
}

fn bounds(tracks: &[Tracks]) -> ((f64, f64), (f64, f64)) {
    let mut b = (
        (f64::INFINITY, f64::NEG_INFINITY),
        (f64::INFINITY, f64::NEG_INFINITY),
    );
    for t in tracks {
        for (_, lines) in &t.series {
            for &(x, y) in lines.iter().flatten() {
                if x.is_finite() && y.is_finite() {
                    b.0 = (b.0 .0.min(x), b.0 .1.max(x));
                    b.1 = (b.1 .0.min(y), b.1 .1.max(y));
                }
            }
        }
    }
    let pad = |(a, z): (f64, f64)| {
        if !a.is_finite() {
            return (-1.0, 1.0);
        }
        let p = ((z - a) * 0.05).max(0.01);
        (a - p, z + p)
    };
    (pad(b.0), pad(b.1))
}

fn tracks(o: &mut String, i: &Inputs) -> Result<(), String> {
    let ts = &i.gathered.tracks;
    let _ = write!(
        o,
        "<section id=\"tracks\"><h2>Top view: TCP and blocks per scene</h2>\n<p class=\"note\">x-y \
         in CALVIN's world frame (metres), all splits, one line per recording and object, every \
         k-th frame of the scene so that each object has at most {} points; same axes in every \
         scene. The lines: TCP in black, the red block in vermillion, the blue block in blue, the \
         pink block in reddish purple.</p>\n<p class=\"legend\">",
        i.points
    );
    for (n, name) in ["TCP", "red block", "blue block", "pink block"]
        .iter()
        .enumerate()
    {
        let _ = write!(
            o,
            "<span><i style=\"background:{}\"></i>{name}</span>",
            hex(charts::series_colour(n))
        );
    }
    o.push_str("</p><div class=\"tracks\">\n");
    let b = bounds(ts);
    let mut table = String::from("<table><tr><th>scene</th><th>object</th><th>frames</th><th>every k-th</th><th>points drawn</th><th>x min</th><th>x max</th><th>y min</th><th>y max</th></tr>");
    for t in ts {
        let svg = charts::tracks(
            &format!(
                "Top view of scene {}: TCP and block positions",
                t.scene.letter()
            ),
            t,
            b,
        )?;
        let _ = write!(o, "<div>{svg}</div>");
        for (name, lines) in &t.series {
            let pts: Vec<(f64, f64)> = lines.iter().flatten().copied().collect();
            let mm = |f: fn(&(f64, f64)) -> f64| {
                let v: Vec<f64> = pts.iter().map(f).collect();
                (
                    v.iter().copied().fold(f64::INFINITY, f64::min),
                    v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                )
            };
            let (x, y) = (mm(|p| p.0), mm(|p| p.1));
            let k = |f: &str| format!("tracks.{}.{name}.{f}", t.scene.letter());
            let _ = write!(
                table,
                "<tr><td>{}</td><td>{}</td>{}{}{}{}{}{}{}</tr>",
                t.scene.letter(),
                esc(name),
                icell(&k("frames"), t.frames),
                icell(&k("stride"), t.stride),
                icell(&k("points"), pts.len()),
                fcell(&k("x_min"), x.0),
                fcell(&k("x_max"), x.1),
                fcell(&k("y_min"), y.0),
                fcell(&k("y_max"), y.1)
            );
        }
    }
    table += "</table>";
    let _ = writeln!(
        o,
        "</div><details><summary>Numbers (over the points drawn)</summary>{table}</details></section>"
    );
    Ok(())
}

fn windows(o: &mut String, i: &Inputs) {
    o.push_str("<section id=\"windows\"><h2>Windows and few-shot splits</h2>\n");
    match &i.windows {
        None if i
            .ds
            .splits
            .iter()
            .any(|s| matches!(s.store, FrameStore::Npz(_))) =>
        {
            let _ = writeln!(
                o,
                "<p class=\"note\" id=\"windows-elsewhere\">This report was made from CALVIN's own \
                 files ({}): windows and few-shot splits are not read from there. <code>calvin-tool \
                 windows</code> and <code>calvin-tool split</code> write them into a converted \
                 folder (the OUT of <code>convert</code>); run <code>calvin-tool report OUT</code> \
                 to see them here.</p>",
                esc(&i.source)
            );
            o.push_str("</section>\n");
            return;
        }
        None => o.push_str(
            "<p>No windows here (<code>calvin-tool windows</code> writes them into a \
            converted folder; give that folder as DATASET to see them).</p>\n",
        ),
        Some(w) => {
            let _ = write!(
                o,
                "<table><tr><th>split</th><th>labeled windows ({} frames)</th><th>unlabeled windows ({} frames, stride {})</th></tr>",
                jv(&w["labeled"]["length"]),
                jv(&w["unlabeled"]["length"]),
                jv(&w["unlabeled"]["stride"])
            );
            if let Some(c) = w["counts"].as_object() {
                for (split, n) in c {
                    let _ = write!(
                        o,
                        "<tr><td>{}</td>{}{}</tr>",
                        esc(split),
                        icell(&format!("windows.{split}.labeled"), &n["labeled"]),
                        icell(&format!("windows.{split}.unlabeled"), &n["unlabeled"])
                    );
                }
            }
            o.push_str("</table>\n");
        }
    }
    if i.fewshot.is_empty() && i.eval.is_none() {
        o.push_str("<p>No few-shot splits here (<code>calvin-tool split</code>).</p>\n");
    } else {
        o.push_str("<table><tr><th>file</th><th>split</th><th>N per task</th><th>seed</th><th>windows</th><th>tasks with fewer than N</th></tr>");
        for f in &i.fewshot {
            let name = esc(&format!("fewshot_n{}_seed{}", f["n"], f["seed"]));
            let _ = write!(
                o,
                "<tr><td>{name}.json</td><td>{}</td><td>{}</td><td>{}</td>{}{}</tr>",
                esc(f["split"].as_str().unwrap_or("")),
                jv(&f["n"]),
                jv(&f["seed"]),
                icell(
                    &format!("splits.{name}.windows"),
                    f["window_ids"].as_array().map_or(0, |a| a.len())
                ),
                icell(
                    &format!("splits.{name}.short"),
                    f["short_tasks"].as_array().map_or(0, |a| a.len())
                )
            );
        }
        if let Some(e) = &i.eval {
            let _ = write!(
                o,
                "<tr><td>eval.json</td><td>{}</td><td>all</td><td>-</td>{}<td>-</td></tr>",
                esc(e["split"].as_str().unwrap_or("")),
                icell(
                    "splits.eval.windows",
                    e["window_ids"].as_array().map_or(0, |a| a.len())
                )
            );
        }
        o.push_str("</table>\n");
    }
    o.push_str("</section>\n");
}
