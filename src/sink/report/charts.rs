//! The report's figures, drawn by plotters' SVG backend into strings that the page inlines.
//! Colours are Okabe and Ito's colour-blind-safe palette; every figure gets a `<title>` and
//! the page puts its numbers in a table beside it.

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::derive::report::{ColumnReport, Tracks};
use crate::model::Scene;

const GREY: RGBColor = RGBColor(153, 153, 153);
/// Okabe-Ito: vermillion marks what is missing.
pub const MISSING: RGBColor = RGBColor(0xD5, 0x5E, 0x00);
const SKY: RGBColor = RGBColor(0x56, 0xB4, 0xE9);

/// Scene A-D: Okabe-Ito blue, orange, bluish green, reddish purple.
pub fn scene_colour(s: Scene) -> RGBColor {
    match s {
        Scene::A => RGBColor(0x00, 0x72, 0xB2),
        Scene::B => RGBColor(0xE6, 0x9F, 0x00),
        Scene::C => RGBColor(0x00, 0x9E, 0x73),
        Scene::D => RGBColor(0xCC, 0x79, 0xA7),
    }
}

/// Track series: TCP black, then red, blue, pink blocks as vermillion, blue, reddish purple.
pub fn series_colour(i: usize) -> RGBColor {
    [
        BLACK,
        MISSING,
        RGBColor(0x00, 0x72, 0xB2),
        RGBColor(0xCC, 0x79, 0xA7),
    ][i % 4]
}

pub fn hex(c: RGBColor) -> String {
    format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2)
}

type Res = Result<(), String>;

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("drawing a chart: {e:?}")
}

/// Draw into an SVG string of `w` x `h` pixels, with `title` as its accessible name.
fn svg(
    w: u32,
    h: u32,
    title: &str,
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Res,
) -> Result<String, String> {
    let mut s = String::new();
    {
        let root = SVGBackend::with_string(&mut s, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        draw(&root)?;
        root.present().map_err(err)?;
    }
    // an accessible name for screen readers: role and <title> right after the opening tag
    let open_end = s.find('>').ok_or("no svg element")?;
    let head = s[..open_end].replacen("<svg ", "<svg role=\"img\" ", 1);
    Ok(format!(
        "{head}><title>{}</title>{}",
        super::html::esc(title),
        &s[open_end + 1..]
    ))
}

/// Horizontal bars, one per task, stacked by scene (`counts[task][scene]`, scenes A-D).
pub fn task_bars(title: &str, tasks: &[String], counts: &[[u64; 4]]) -> Result<String, String> {
    let n = tasks.len().max(1);
    let max = counts
        .iter()
        .map(|c| c.iter().sum::<u64>())
        .max()
        .unwrap_or(0)
        .max(1);
    let h = 60 + 16 * n as u32;
    svg(960, h, title, |root| {
        let mut chart = ChartBuilder::on(root)
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(190)
            .build_cartesian_2d(0u64..max + max / 20 + 1, (0..n).into_segmented())
            .map_err(err)?;
        let names = tasks.to_vec();
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(n)
            .y_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => {
                    names.get(n - 1 - *i).cloned().unwrap_or_default()
                }
                SegmentValue::Last => String::new(),
            })
            .x_desc("annotations (count)")
            .label_style(("sans-serif", 12))
            .draw()
            .map_err(err)?;
        for (row, c) in counts.iter().enumerate() {
            // the first task at the top
            let i = n - 1 - row;
            let mut x = 0;
            for (s, &k) in c.iter().enumerate() {
                if k == 0 {
                    continue;
                }
                let style = scene_colour(Scene::ALL[s]).filled();
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [
                            (x, SegmentValue::Exact(i)),
                            (x + k, SegmentValue::Exact(i + 1)),
                        ],
                        style,
                    )))
                    .map_err(err)?;
                x += k;
            }
        }
        Ok(())
    })
}

/// One split's frame ids: recordings by scene (top), frames left out (vermillion), and how many
/// annotation windows cover each span (`coverage[bin]`, bottom).
pub fn timeline(
    title: &str,
    recordings: &[(u64, u64, Scene)],
    missing: &[(u64, u64)],
    coverage: &[u32],
    lo: u64,
    hi: u64,
) -> Result<String, String> {
    svg(960, 250, title, |root| {
        let (top, bottom) = root.split_vertically(90);
        let x = lo as f64..hi as f64 + 1.0;
        let mut c = ChartBuilder::on(&top)
            .margin_top(8)
            .margin_right(16)
            .y_label_area_size(70)
            .x_label_area_size(0)
            .build_cartesian_2d(x.clone(), 0f64..1f64)
            .map_err(err)?;
        c.configure_mesh()
            .disable_mesh()
            .y_labels(0)
            .y_desc("recordings")
            .draw()
            .map_err(err)?;
        c.draw_series(recordings.iter().map(|&(a, b, s)| {
            Rectangle::new(
                [(a as f64, 0.15), (b as f64 + 1.0, 0.85)],
                scene_colour(s).filled(),
            )
        }))
        .map_err(err)?;
        c.draw_series(recordings.iter().map(|&(a, b, _)| {
            Rectangle::new(
                [(a as f64, 0.15), (b as f64 + 1.0, 0.85)],
                WHITE.stroke_width(1),
            )
        }))
        .map_err(err)?;
        c.draw_series(missing.iter().map(|&(a, b)| {
            Rectangle::new([(a as f64, 0.0), (b as f64 + 1.0, 1.0)], MISSING.filled())
        }))
        .map_err(err)?;
        let top_c = coverage.iter().copied().max().unwrap_or(0).max(1) as f64;
        let mut c = ChartBuilder::on(&bottom)
            .margin_right(16)
            .margin_bottom(4)
            .y_label_area_size(70)
            .x_label_area_size(40)
            .build_cartesian_2d(x, 0f64..top_c * 1.1)
            .map_err(err)?;
        c.configure_mesh()
            .disable_x_mesh()
            .x_desc("frame id (episode_XXXXXXX.npz)")
            .y_desc("windows over a frame")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| integer(*v))
            .y_labels(5)
            .draw()
            .map_err(err)?;
        let w = (hi - lo + 1) as f64 / coverage.len().max(1) as f64;
        let mut steps = Vec::with_capacity(2 * coverage.len());
        for (i, &k) in coverage.iter().enumerate() {
            steps.push((lo as f64 + i as f64 * w, k as f64));
            steps.push((lo as f64 + (i + 1) as f64 * w, k as f64));
        }
        c.draw_series(
            AreaSeries::new(steps, 0.0, SKY.filled()).border_style(BLACK.stroke_width(1)),
        )
        .map_err(err)?;
        Ok(())
    })
}

/// Small multiples: one histogram per column, mean (black) and the 1 % and 99 % quantiles (grey).
pub fn histograms(title: &str, cols: &[&ColumnReport], per_row: usize) -> Result<String, String> {
    let per_row = per_row.max(1);
    let rows = cols.len().div_ceil(per_row).max(1);
    let (pw, ph) = (960 / per_row as u32, 150u32);
    svg(pw * per_row as u32, ph * rows as u32, title, |root| {
        let panels = root.split_evenly((rows, per_row));
        for (col, area) in cols.iter().zip(panels.iter()) {
            let h = &col.hist;
            let (lo, hi) = (h.edges[0], *h.edges.last().unwrap());
            let top = h.counts.iter().copied().max().unwrap_or(0).max(1) as f64;
            let mut c = ChartBuilder::on(area)
                .caption(
                    format!("{} ({})", col.field.name, col.field.unit),
                    ("sans-serif", 12),
                )
                .margin(6)
                .x_label_area_size(18)
                .y_label_area_size(34)
                .build_cartesian_2d(lo..hi, 0f64..top * 1.05)
                .map_err(err)?;
            c.configure_mesh()
                .disable_mesh()
                .x_labels(3)
                .y_labels(3)
                .label_style(("sans-serif", 9))
                .x_label_formatter(&|v| tick(*v, hi - lo))
                .y_label_formatter(&|v| integer(*v))
                .draw()
                .map_err(err)?;
            c.draw_series(
                h.counts
                    .iter()
                    .enumerate()
                    .filter(|(_, &k)| k > 0)
                    .map(|(i, &k)| {
                        Rectangle::new(
                            [(h.edges[i], 0.0), (h.edges[i + 1], k as f64)],
                            scene_colour(Scene::A).filled(),
                        )
                    }),
            )
            .map_err(err)?;
            let at = |k: &str| col.summary[k].as_f64().unwrap_or(f64::NAN);
            for (k, colour) in [("q01", GREY), ("q99", GREY), ("mean", BLACK)] {
                let v = at(k);
                if v.is_finite() {
                    c.draw_series(std::iter::once(PathElement::new(
                        vec![(v, 0.0), (v, top * 1.05)],
                        colour.stroke_width(1),
                    )))
                    .map_err(err)?;
                }
            }
        }
        Ok(())
    })
}

/// Tick text for counts: whole numbers only.
fn integer(v: f64) -> String {
    if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        String::new()
    }
}

/// Tick text on an axis spanning `span`: a tick computed as -1e-17 is 0.
fn tick(v: f64, span: f64) -> String {
    short(if v.abs() < span * 1e-9 { 0.0 } else { v })
}

/// Compact tick text: 3 significant digits.
fn short(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e-2 && v.abs() < 1e4 {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.1e}")
    }
}

/// Top view of one scene: the TCP and the blocks over the table, x-y in metres, same scale on
/// both axes (`bounds` = x range, y range, shared by all scenes so they compare).
pub fn tracks(title: &str, t: &Tracks, bounds: ((f64, f64), (f64, f64))) -> Result<String, String> {
    let ((x0, x1), (y0, y1)) = bounds;
    let plot_w = 420.0;
    let plot_h = (plot_w * (y1 - y0) / (x1 - x0)).clamp(120.0, 600.0);
    let (w, h) = (plot_w as u32 + 70, plot_h as u32 + 80);
    svg(w, h, title, |root| {
        let mut c = ChartBuilder::on(root)
            .caption(format!("scene {}", t.scene.letter()), ("sans-serif", 14))
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(50)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        c.configure_mesh()
            .x_desc("x (m, world)")
            .y_desc("y (m, world)")
            .x_labels(5)
            .y_labels(5)
            .x_label_formatter(&|v| tick(*v, x1 - x0))
            .y_label_formatter(&|v| tick(*v, y1 - y0))
            .draw()
            .map_err(err)?;
        // blocks first, the TCP on top
        for (i, (_, lines)) in t.series.iter().enumerate().rev() {
            let colour = series_colour(i);
            let width = if i == 0 { 1 } else { 2 };
            for l in lines {
                c.draw_series(LineSeries::new(
                    l.iter().copied(),
                    colour.mix(0.8).stroke_width(width),
                ))
                .map_err(err)?;
            }
            // a block mostly rests: a ring where each recording starts keeps it visible
            if i > 0 {
                c.draw_series(
                    lines
                        .iter()
                        .filter_map(|l| l.first())
                        .map(|&p| Circle::new(p, 4, colour.stroke_width(2))),
                )
                .map_err(err)?;
            }
        }
        Ok(())
    })
}
