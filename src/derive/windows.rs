//! Windows over episodes.
//!
//! Labeled: one per language annotation, `T` frames ending where the annotation ends: frames
//! `[end - T, end)` with CALVIN's `(start, end)`. Where that would start before the episode, the
//! episode's first frame is repeated at the front and the window is marked padded.
//! Unlabeled: length `W`, stride `S`, starting at each episode's first frame, never across an
//! episode boundary (episodes are contiguous; gaps lie between them). Frames left over after the
//! last full window are dropped, or with `keep_tail` covered by one more window padded by
//! repeating the episode's last frame, marked padded.

use crate::model::{Annotation, Episode};
use crate::source::Split;

/// Columns of `<kind>_index.npy`, int64 `[N, 8]`: the index for readers without Parquet
/// (`calvin_tool.data`). `scene` is 0-3 for A-D; `task_id` and `annotation` are -1 when unlabeled.
pub const INDEX_COLUMNS: [&str; 8] = [
    "window",
    "episode",
    "scene",
    "first_frame",
    "last_frame",
    "pad_frames",
    "task_id",
    "annotation",
];

/// Columns of `frames_index.npy`, int64 `[n, 2]`: the episode and frame id of each row of
/// `frames.npy` (every frame of the split's episodes, features as the windows have them).
pub const FRAMES_INDEX_COLUMNS: [&str; 2] = ["episode", "frame"];

/// Frame ids (within one episode) a window reads, in order, and how many of them are padding.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub frames: Vec<u64>,
    pub pad: usize,
}

pub fn labeled(ep: &Episode, a: &Annotation, t: u64) -> Window {
    let start = a.end as i64 - t as i64;
    let pad = (ep.start as i64 - start).max(0) as usize;
    let frames = (start..a.end as i64)
        .map(|f| f.max(ep.start as i64) as u64)
        .collect();
    Window { frames, pad }
}

/// Starts of the full unlabeled windows of an episode, and the start of the padded tail window.
pub fn unlabeled_starts(ep: &Episode, w: u64, s: u64, keep_tail: bool) -> (Vec<u64>, Option<u64>) {
    let n = ep.len();
    let full = if n >= w { (n - w) / s + 1 } else { 0 };
    let starts: Vec<u64> = (0..full).map(|k| ep.start + k * s).collect();
    let covered = if full == 0 { 0 } else { (full - 1) * s + w };
    let tail = (keep_tail && covered < n).then_some(ep.start + full * s);
    (starts, tail)
}

pub fn unlabeled(ep: &Episode, start: u64, w: u64) -> Window {
    let frames: Vec<u64> = (start..start + w).map(|f| f.min(ep.end)).collect();
    let pad = (start + w).saturating_sub(ep.end + 1) as usize;
    Window { frames, pad }
}

/// The labeled windows' order (and ids): episodes by start frame, then annotation index.
pub fn labeled_order<'a>(
    split: &'a Split,
    annotations: &'a [Annotation],
) -> Vec<(&'a Episode, &'a Annotation)> {
    let mut out: Vec<(&Episode, &Annotation)> = annotations
        .iter()
        .filter_map(|a| {
            a.episode
                .and_then(|e| split.episodes.get(e))
                .map(|e| (e, a))
        })
        .collect();
    out.sort_by_key(|(e, a)| (e.index, a.index));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Scene;

    fn ep(start: u64, end: u64) -> Episode {
        Episode {
            split: "training".into(),
            index: 0,
            scene: Scene::D,
            start,
            end,
        }
    }

    #[test]
    fn labeled_window_pads_at_the_episode_start() {
        let a = Annotation {
            split: "t".into(),
            lang_folder: "l".into(),
            index: 0,
            task: "open_drawer".into(),
            task_id: Some(14),
            instruction: String::new(),
            start: 74,
            end: 110,
            episode: Some(0),
            embedding: None,
        };
        let w = labeled(&ep(70, 149), &a, 64);
        assert_eq!(w.pad, 24);
        assert_eq!(w.frames.len(), 64);
        assert_eq!(&w.frames[..25], &[70; 25]);
        assert_eq!(*w.frames.last().unwrap(), 109);
    }

    #[test]
    fn unlabeled_windows_drop_or_pad_the_tail() {
        assert_eq!(
            unlabeled_starts(&ep(0, 99), 32, 32, false),
            (vec![0, 32, 64], None)
        );
        assert_eq!(
            unlabeled_starts(&ep(0, 99), 32, 32, true),
            (vec![0, 32, 64], Some(96))
        );
        assert_eq!(
            unlabeled_starts(&ep(0, 95), 32, 32, true),
            (vec![0, 32, 64], None)
        );
        assert_eq!(
            unlabeled_starts(&ep(10, 49), 64, 64, true),
            (vec![], Some(10))
        );
        let w = unlabeled(&ep(10, 49), 10, 64);
        assert_eq!((w.pad, w.frames[39], w.frames[63]), (24, 49, 49));
    }
}
