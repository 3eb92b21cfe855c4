//! Which frames make each LeRobot episode, and which task each frame carries (docs/lerobot.md).

use std::collections::HashMap;

use crate::error::{Error, Result};
use crate::model::Annotation;
use crate::source::Split;

/// `--lerobot-episodes`
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// One episode per language annotation, frames [start, end): what language-conditioned
    /// policies train on
    Annotations,
    /// One episode per CALVIN recording: every frame of the play data, for pretraining
    Recordings,
}

/// `--lerobot-task`: the text of an annotation's task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskText {
    /// The annotator's instruction ("push the red block to the left")
    Instruction,
    /// CALVIN's task name ("push_red_block_left")
    Name,
}

/// The task of recording frames no annotation covers.
pub const PLAY_TASK: &str = "play";

/// One LeRobot episode: frames `first..=last` of the split's recording `recording`.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub recording: usize,
    pub first: u64,
    pub last: u64,
    /// Position in `auto_lang_ann.npy` (annotations layout).
    pub annotation: Option<usize>,
    /// Task index (into [`Plan::tasks`]) of the frames from each offset on: runs, as an
    /// annotation's episode has one task (4 bytes a frame would be 10 MB for 40,000 windows).
    pub task_runs: Vec<(u64, u32)>,
}

impl Episode {
    /// Frames in the episode (never 0: an annotation covering none is refused).
    #[allow(clippy::len_without_is_empty)]
    pub fn len(&self) -> u64 {
        self.last - self.first + 1
    }

    /// Distinct task indices in order of first appearance (LeRobot's `tasks` column).
    pub fn tasks(&self) -> Vec<u32> {
        let mut out: Vec<u32> = Vec::new();
        for &(_, t) in &self.task_runs {
            if !out.contains(&t) {
                out.push(t);
            }
        }
        out
    }

    /// The task index of frame `first + offset`.
    pub fn task_at(&self, offset: u64) -> u32 {
        let k = self.task_runs.partition_point(|r| r.0 <= offset);
        self.task_runs[k.max(1) - 1].1
    }
}

/// Runs of equal tasks from one task per frame.
fn runs(per_frame: impl IntoIterator<Item = u32>) -> Vec<(u64, u32)> {
    let mut out: Vec<(u64, u32)> = Vec::new();
    for (i, t) in per_frame.into_iter().enumerate() {
        if out.last().is_none_or(|r| r.1 != t) {
            out.push((i as u64, t));
        }
    }
    out
}

#[derive(Debug)]
pub struct Plan {
    pub episodes: Vec<Episode>,
    /// Task texts by task index, numbered in order of first appearance.
    pub tasks: Vec<String>,
    /// The annotations of the language folder, in file order.
    pub annotations: Vec<Annotation>,
    /// Recordings no annotation falls in (annotations layout): left out, and said so.
    pub unannotated: Vec<usize>,
}

struct Tasks {
    names: Vec<String>,
    index: HashMap<String, u32>,
}

impl Tasks {
    fn id(&mut self, text: &str) -> u32 {
        if let Some(&i) = self.index.get(text) {
            return i;
        }
        let i = self.names.len() as u32;
        self.names.push(text.to_string());
        self.index.insert(text.to_string(), i);
        i
    }
}

fn text(a: &Annotation, t: TaskText) -> &str {
    match t {
        TaskText::Instruction => &a.instruction,
        TaskText::Name => &a.task,
    }
}

pub fn plan(s: &Split, lang_folder: &str, layout: Layout, task_text: TaskText) -> Result<Plan> {
    if s.episodes.is_empty() {
        return Err(Error::new(
            &s.dir,
            format!(
                "split {} has no frames: a LeRobot dataset needs at least one episode",
                s.name
            ),
        ));
    }
    let annotations: Vec<Annotation> = s
        .lang_folder(lang_folder)
        .map_or(Vec::new(), |l| l.annotations.clone());
    let mut tasks = Tasks {
        names: Vec::new(),
        index: HashMap::new(),
    };
    let mut episodes = Vec::new();
    let mut unannotated = Vec::new();
    match layout {
        Layout::Annotations => {
            if annotations.is_empty() {
                return Err(Error::new(
                    s.dir.join(lang_folder),
                    format!(
                        "split {} has no language annotations ({lang_folder}/auto_lang_ann.npy): \
                         --lerobot-episodes annotations makes one episode per annotation; \
                         --lerobot-episodes recordings keeps every frame without them",
                        s.name
                    ),
                ));
            }
            for a in &annotations {
                let rec = a.episode.ok_or_else(|| {
                    Error::new(
                        s.dir.join(lang_folder).join("auto_lang_ann.npy"),
                        format!(
                            "annotation {} [{}, {}) lies in no recording",
                            a.index, a.start, a.end
                        ),
                    )
                })?;
                if a.end <= a.start {
                    return Err(Error::new(
                        s.dir.join(lang_folder).join("auto_lang_ann.npy"),
                        format!(
                            "annotation {} [{}, {}) covers no frame",
                            a.index, a.start, a.end
                        ),
                    ));
                }
                let t = tasks.id(text(a, task_text));
                episodes.push(Episode {
                    recording: rec,
                    first: a.start,
                    last: a.end - 1,
                    annotation: Some(a.index),
                    task_runs: vec![(0, t)],
                });
            }
            let used: std::collections::BTreeSet<usize> =
                annotations.iter().filter_map(|a| a.episode).collect();
            unannotated = (0..s.episodes.len())
                .filter(|i| !used.contains(i))
                .collect();
        }
        Layout::Recordings => {
            for ep in &s.episodes {
                // The latest-starting annotation covering a frame gives its task: paint the
                // windows in start order (ties: file order), later ones over earlier ones.
                let mut own: Vec<&Annotation> = annotations
                    .iter()
                    .filter(|a| a.episode == Some(ep.index))
                    .collect();
                own.sort_by_key(|a| (a.start, a.index));
                let mut by_frame: Vec<Option<&Annotation>> = vec![None; ep.len() as usize];
                for a in own {
                    let (lo, hi) = (a.start.max(ep.start), a.end.min(ep.end + 1));
                    for f in lo..hi {
                        by_frame[(f - ep.start) as usize] = Some(a);
                    }
                }
                let task_runs = runs(
                    by_frame
                        .iter()
                        .map(|a| tasks.id(a.map_or(PLAY_TASK, |a| text(a, task_text)))),
                );
                episodes.push(Episode {
                    recording: ep.index,
                    first: ep.start,
                    last: ep.end,
                    annotation: None,
                    task_runs,
                });
            }
        }
    }
    Ok(Plan {
        episodes,
        tasks: tasks.names,
        annotations,
        unannotated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::Dataset;

    fn mini_d() -> Dataset {
        Dataset::open(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/mini_D"),
            &Default::default(),
        )
        .unwrap()
    }

    #[test]
    fn annotations_layout_is_one_episode_per_window_in_file_order() {
        let ds = mini_d();
        let s = ds.split("training").unwrap();
        let p = plan(
            s,
            crate::source::DEFAULT_LANG,
            Layout::Annotations,
            TaskText::Name,
        )
        .unwrap();
        let anns = &s
            .lang_folder(crate::source::DEFAULT_LANG)
            .unwrap()
            .annotations;
        assert_eq!(p.episodes.len(), anns.len());
        for (e, a) in p.episodes.iter().zip(anns) {
            assert_eq!(
                (e.first, e.last, e.annotation),
                (a.start, a.end - 1, Some(a.index))
            );
            assert_eq!(e.len(), a.end - a.start);
            assert_eq!(e.tasks().len(), 1);
            assert_eq!(p.tasks[e.tasks()[0] as usize], a.task);
        }
        assert!(p.unannotated.is_empty());
    }

    /// The latest-starting window covering a frame gives its task; equal starts: the later one
    /// in the file; frames no window covers are "play".
    #[test]
    fn recordings_layout_paints_the_latest_starting_window() {
        let mut ds = mini_d();
        let s = &mut ds.splits[0];
        let rec = s.episodes[0].clone();
        let lang = &mut s.lang[0];
        let proto = lang.annotations[0].clone();
        let ann = |index, start, end, text: &str| Annotation {
            index,
            start: rec.start + start,
            end: rec.start + end,
            instruction: text.to_string(),
            episode: Some(rec.index),
            ..proto.clone()
        };
        lang.annotations = vec![ann(0, 2, 10, "a"), ann(1, 5, 20, "b"), ann(2, 5, 8, "c")];
        let name = lang.name.clone();
        let p = plan(s, &name, Layout::Recordings, TaskText::Instruction).unwrap();
        let e = &p.episodes[0];
        assert_eq!((e.first, e.last), (rec.start, rec.end));
        let text: Vec<&str> = (0..e.len())
            .map(|i| p.tasks[e.task_at(i) as usize].as_str())
            .collect();
        let mut want = vec![PLAY_TASK; rec.len() as usize];
        want[2..5].fill("a");
        want[5..8].fill("c");
        want[8..20].fill("b");
        assert_eq!(text, want);
        assert_eq!(p.tasks, vec![PLAY_TASK, "a", "c", "b"]);
        assert_eq!(e.tasks(), vec![0, 1, 2, 3]);
        // the other recordings hold no window: one task, play
        assert!(p.episodes[1..].iter().all(|e| e.tasks() == vec![0]));
    }

    #[test]
    fn no_annotations_or_no_frames_is_an_error() {
        let mut ds = mini_d();
        let s = &mut ds.splits[0];
        s.lang.clear();
        let e = plan(
            s,
            crate::source::DEFAULT_LANG,
            Layout::Annotations,
            TaskText::Instruction,
        )
        .unwrap_err();
        assert!(e.to_string().contains("has no language annotations"), "{e}");
        assert!(plan(
            s,
            crate::source::DEFAULT_LANG,
            Layout::Recordings,
            TaskText::Instruction
        )
        .is_ok());
        s.episodes.clear();
        let e = plan(
            s,
            crate::source::DEFAULT_LANG,
            Layout::Recordings,
            TaskText::Instruction,
        )
        .unwrap_err();
        assert!(e.to_string().contains("has no frames"), "{e}");
    }
}
