//! `validate`'s run: every frame of every episode opened and checked against the documented keys
//! (decoding each member, or with `headers_only` its npy header), the side files' problems, the
//! missing frames, and frames whose state appears in two splits (derive/defects.rs). cli/validate.rs
//! parses the flags and prints what [`run`] found.

use std::path::PathBuf;

use rayon::prelude::*;

use crate::derive::defects::{state_key, StateKeys};
use crate::error::{Error, Result};
use crate::progress;
use crate::source::calvin::npz::{frame_file, KEYS};
use crate::source::calvin::Tree;
use crate::source::{Dataset, FrameStore, ReadOptions, Split};

/// One validate run, as the command parsed it.
pub struct Request {
    pub dataset: PathBuf,
    pub headers_only: bool,
    pub quiet: bool,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
}

/// What a validate run found.
pub struct Found {
    /// Every problem, one line each, in the order they are printed.
    pub problems: Vec<String>,
    /// Frames of all episodes checked.
    pub frames: u64,
    /// The splits checked, by name.
    pub splits: Vec<String>,
}

/// A frame's problems, its state key for the check across splits (decoding, when it has no
/// problem), and the documented keys it lacks (`None`: it did not open): a dataset whose frames
/// all lack the same keys is valid (`convert --to calvin --keys`), a key only some lack is not.
type Checked = (Vec<Error>, Option<u64>, Option<Vec<&'static str>>);

fn check_frame(s: &Split, frame: u64, headers_only: bool) -> Checked {
    let path = &frame_file(&s.dir, frame);
    if let Tree::Stream(_) = s.tree {
        // From a pipe: the state vectors, parsed as they arrived, are all there is.
        return match s.tree.read_frame(&s.dir, frame) {
            Ok(fr) => (Vec::new(), Some(state_key(&fr)), Some(Vec::new())),
            Err(e) => (vec![e], None, None),
        };
    }
    if !headers_only {
        if let Err(e) = s.tree.check_member_crc(&s.dir, frame) {
            return (vec![e], None, None);
        }
    }
    let mut npz = match s.tree.npz(&s.dir, frame) {
        Ok(n) => n,
        Err(e) => return (vec![e], None, None),
    };
    let present = npz.keys();
    let mut out: Vec<Error> = npz
        .duplicate_members()
        .into_iter()
        .map(|m| {
            Error::new(
                path,
                format!("member {m} is stored more than once (numpy reads the last copy, as calvin-tool does)"),
            )
        })
        .collect();
    let mut lacks = Vec::new();
    for key in KEYS {
        if !present.iter().any(|k| k == key.name) {
            lacks.push(key.name);
            continue;
        }
        let r = if headers_only {
            npz.member_header(key.name)
                .and_then(|h| key.check(&h).map_err(|e| Error::new(path, e)))
        } else {
            npz.check_key(key)
        };
        if let Err(e) = r {
            out.push(e);
        }
    }
    let key = (out.is_empty() && !headers_only)
        .then(|| npz.frame(frame).ok().map(|fr| state_key(&fr)))
        .flatten();
    (out, key, Some(lacks))
}

/// Check `req.dataset`: every problem found, none printed (a note tells members every frame
/// lacks).
pub fn run(req: &Request) -> Result<Found> {
    let ds = Dataset::open_lenient(&req.dataset, &req.read)?;
    let mut problems: Vec<String> = Vec::new();
    let mut frames = 0u64;
    let mut keys = StateKeys::default();
    problems.extend(ds.truncation_error().map(|e| e.to_string()));
    for s in &ds.splits {
        problems.extend(s.problems.iter().map(|p| p.to_string()));
        problems.extend(s.warnings.iter().map(|p| p.to_string()));
        problems.extend(s.missing_errors().iter().map(|p| p.to_string()));
        if !matches!(s.store, FrameStore::Npz(_)) {
            // Our MCAP (chunk and data-section CRCs checked) or Parquet: stream every episode
            // through the reader, which checks names, counts and frame order.
            for ep in &s.episodes {
                frames += ep.len();
                let r = s.for_each_chunk(ep, |c| {
                    keys.add(&s.name, c.iter().map(|f| (f.frame, state_key(f))));
                    Ok(())
                });
                if let Err(e) = r {
                    problems.push(e.to_string());
                }
            }
            continue;
        }
        // Missing frames are reported above, as ranges.
        let ids = s.present_frames();
        frames = frames.saturating_add(s.frame_count());
        let pb = progress::bar(ids.len() as u64, &s.name, req.quiet);
        let read: Vec<(u64, Checked)> = ids
            .par_iter()
            .map(|&f| {
                let c = check_frame(s, f, req.headers_only);
                pb.inc(1);
                (f, c)
            })
            .collect();
        pb.finish_and_clear();
        // Members every frame that opened lacks: a subset (`convert --to calvin --keys`), not a
        // problem; a member only some frames lack is one.
        let lacked_by_all: Vec<&str> = KEYS
            .iter()
            .map(|k| k.name)
            .filter(|k| {
                let mut opened = read.iter().filter_map(|(_, c)| c.2.as_ref()).peekable();
                opened.peek().is_some() && opened.all(|l| l.contains(k))
            })
            .collect();
        if !lacked_by_all.is_empty() && !req.quiet {
            crate::note!(
                "note: {}: every frame lacks {} (a subset of CALVIN's members, as convert --to calvin --keys writes)",
                s.name,
                lacked_by_all.join(", ")
            );
        }
        let checked: Vec<(u64, Vec<Error>, Option<u64>)> =
            read.into_iter()
                .map(|(f, (mut errs, key, lacks))| {
                    let missing = lacks
                        .into_iter()
                        .flatten()
                        .filter(|k| !lacked_by_all.contains(k));
                    errs.extend(missing.map(|k| {
                        Error::new(frame_file(&s.dir, f), format!("missing member {k}.npy"))
                    }));
                    (f, errs, key)
                })
                .collect();
        // Interrupted: every frame after the signal "failed"; report the signal, not them.
        crate::cancel::check()?;
        keys.add(
            &s.name,
            checked.iter().filter_map(|&(f, _, k)| k.map(|k| (f, k))),
        );
        let mut found: Vec<(u64, Vec<Error>)> = checked
            .into_iter()
            .filter(|(_, e, _)| !e.is_empty())
            .map(|(f, e, _)| (f, e))
            .collect();
        found.sort_by_key(|(f, _)| *f);
        problems.extend(
            found
                .into_iter()
                .flat_map(|(_, e)| e.into_iter().map(|e| e.to_string())),
        );
    }
    problems.extend(keys.duplicates().iter().map(|d| d.to_string()));
    let splits = ds.splits.iter().map(|s| s.name.clone()).collect();
    Ok(Found {
        problems,
        frames,
        splits,
    })
}
