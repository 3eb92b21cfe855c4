//! The reading half of every frame-reading command: a split's pieces of episodes, read in
//! parallel and delivered in order with their feature rows ([`rows`]); and independent output
//! units (one MCAP file each) written one per core at a time, results in unit order
//! ([`parallel`]). Threads, order, bounded queues and errors live here; commands and sinks
//! only say what to do with each chunk or unit.

use crate::derive::features::{self, WIDTH};
use crate::error::{Error, Result};
use crate::model::{BlockOrder, Episode, Frame, Piece};
use crate::schema::DiffDirection;
use crate::sink::Written;
use crate::source::Split;

type RowChunk = (usize, Vec<Frame>, Vec<[f64; WIDTH]>);

/// Frames read per parallel batch: small, so the writer starts early.
pub const PIPE_CHUNK: u64 = 512;

/// Every episode's frames and feature rows, in order, a chunk at a time, through three stages
/// that overlap: a reader thread (inflating in parallel on the rayon pool), a thread computing
/// the feature rows, and `f` on this thread (encoding and compressing the output). The reader
/// never waits for rows or the writer unless their queues are full. Scene diffs need a frame's
/// neighbours: the last frame of each chunk is held back until the next one arrives.
pub fn rows(
    s: &Split,
    pieces: &[Piece],
    chunk: u64,
    order: BlockOrder,
    diff: DiffDirection,
    mut f: impl FnMut(&Episode, &[Frame], &[[f64; WIDTH]]) -> Result<()>,
) -> Result<()> {
    let stopped = || Error::msg("the writer stopped");
    std::thread::scope(|scope| {
        // (episode, frames, episode complete)
        // 32 chunks (~7 MB) of slack: the reader runs ahead while the writer flushes a row group.
        let (ftx, frx) = std::sync::mpsc::sync_channel::<Result<(usize, Vec<Frame>, bool)>>(32);
        let (rtx, rrx) = std::sync::mpsc::sync_channel::<Result<RowChunk>>(2);
        scope.spawn(move || {
            for (k, p) in pieces.iter().enumerate() {
                let ep = &s.episodes[p.episode];
                // One frame either side of a piece cut inside its episode: its diffs need them.
                let r = s
                    .for_each_chunk_in(ep, p.first.saturating_sub(1), p.last + 1, chunk, |c| {
                        ftx.send(Ok((k, c.to_vec(), false))).map_err(|_| stopped())
                    })
                    .and_then(|_| ftx.send(Ok((k, Vec::new(), true))).map_err(|_| stopped()));
                if let Err(e) = r {
                    let _ = ftx.send(Err(e));
                    return;
                }
            }
        });
        scope.spawn(move || {
            // `window`: the last emitted frame (if `has_prev`) followed by the pending ones.
            let mut window: Vec<Frame> = Vec::new();
            let mut has_prev = false;
            for m in frx {
                let (k, c, complete) = match m {
                    Ok(x) => x,
                    Err(e) => {
                        let _ = rtx.send(Err(e));
                        return;
                    }
                };
                window.extend(c);
                // Rows of all pending frames but the last (unless the episode is complete),
                // with the previous frame as the context of the first.
                let off = usize::from(has_prev);
                let n = (window.len() - off).saturating_sub(usize::from(!complete));
                if n > 0 {
                    let ep = &s.episodes[pieces[k].episode];
                    let mut rows = features::episode_rows(&window, ep.scene, order, diff);
                    rows.truncate(off + n);
                    rows.drain(..off);
                    let frames = window[off..off + n].to_vec();
                    window.drain(..off + n - 1);
                    has_prev = true;
                    if rtx.send(Ok((k, frames, rows))).is_err() {
                        return;
                    }
                }
                if complete {
                    window.clear();
                    has_prev = false;
                }
            }
        });
        for m in rrx {
            let (k, frames, rows) = m?;
            // Only the piece's own frames: the context frames read beside it belong to others.
            let p = &pieces[k];
            let keep = |fr: &Frame| p.first <= fr.frame && fr.frame <= p.last;
            let lo = frames.iter().position(keep).unwrap_or(frames.len());
            let hi = frames.iter().rposition(keep).map_or(lo, |i| i + 1);
            if lo < hi {
                f(&s.episodes[p.episode], &frames[lo..hi], &rows[lo..hi])?;
            }
        }
        Ok(())
    })
}

/// The feature rows of frames `lo..=hi` of `ep` (read with a neighbour either side for their
/// diffs), through [`rows`].
pub fn piece_rows(
    s: &Split,
    ep: &Episode,
    lo: u64,
    hi: u64,
    order: BlockOrder,
    diff: DiffDirection,
) -> Result<Vec<[f64; WIDTH]>> {
    let piece = Piece {
        split: 0,
        episode: ep.index,
        first: lo,
        last: hi,
    };
    let mut out = Vec::with_capacity((hi - lo + 1) as usize);
    rows(s, &[piece], PIPE_CHUNK, order, diff, |_, _, r| {
        out.extend_from_slice(r);
        Ok(())
    })?;
    Ok(out)
}

/// `n` independent units, `write(i)` each, at most one per rayon thread at a time (a unit's own
/// work, e.g. zstd, runs serially in its thread, and the shared pool reads and encodes). Stops
/// handing out units after the first error; results (the first error) in unit order.
pub fn parallel(
    n: usize,
    write: &(dyn Fn(usize) -> Result<Written> + Sync),
) -> Result<Vec<Written>> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let workers = rayon::current_num_threads().min(n).max(1);
    let results: Vec<Vec<(usize, Result<Written>)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    while !failed.load(SeqCst) {
                        let i = next.fetch_add(1, SeqCst);
                        if i >= n {
                            break;
                        }
                        let r = write(i);
                        failed.fetch_or(r.is_err(), SeqCst);
                        done.push((i, r));
                    }
                    done
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|p| {
                    let e =
                        Error::msg(format!("internal error: {}", crate::error::panic_text(&*p)));
                    vec![(usize::MAX, Err(e))]
                })
            })
            .collect()
    });
    let mut all: Vec<(usize, Result<Written>)> = results.into_iter().flatten().collect();
    all.sort_by_key(|(i, _)| *i);
    all.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::shard;
    use crate::source::Dataset;
    use std::path::Path;

    /// Chunk boundaries inside an episode must not change a row: the pipelined rows equal the
    /// rows of each whole episode, in both diff directions, whatever the chunk size.
    #[test]
    fn rows_match_whole_episodes_across_chunk_boundaries() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/mini_D");
        let ds = Dataset::open(&root, &Default::default()).unwrap();
        let s = ds.split("training").unwrap();
        for diff in [DiffDirection::Backward, DiffDirection::Forward] {
            let mut want: Vec<(u64, [f64; WIDTH])> = Vec::new();
            for ep in &s.episodes {
                let frames = s.episode_frames(ep, |_| ()).unwrap();
                let rows = features::episode_rows(&frames, ep.scene, BlockOrder::Colour, diff);
                want.extend(frames.iter().map(|f| f.frame).zip(rows));
            }
            assert!(want.iter().any(|(_, r)| r[53..].iter().any(|&d| d != 0.0)));
            let whole = shard::pieces(None, 0, s);
            // Pieces cut inside episodes (as shards cut them) give the same rows as well.
            let cut: Vec<Piece> = whole
                .iter()
                .flat_map(|p| {
                    let mid = p.first + (p.last - p.first) / 3;
                    [
                        Piece { last: mid, ..*p },
                        Piece {
                            first: mid + 1,
                            ..*p
                        },
                    ]
                })
                .collect();
            let mut got = Vec::new();
            rows(s, &cut, 5, BlockOrder::Colour, diff, |_, frames, rows| {
                got.extend(frames.iter().map(|f| f.frame).zip(rows.iter().copied()));
                Ok(())
            })
            .unwrap();
            let bits = |v: &[(u64, [f64; WIDTH])]| -> Vec<(u64, Vec<u64>)> {
                v.iter()
                    .map(|(f, r)| (*f, r.map(f64::to_bits).to_vec()))
                    .collect()
            };
            assert_eq!(bits(&got), bits(&want), "pieces {diff:?}");
            for chunk in [1, 2, 7, 64, crate::source::CHUNK] {
                let mut got = Vec::new();
                rows(
                    s,
                    &whole,
                    chunk,
                    BlockOrder::Colour,
                    diff,
                    |_, frames, rows| {
                        got.extend(frames.iter().map(|f| f.frame).zip(rows.iter().copied()));
                        Ok(())
                    },
                )
                .unwrap();
                assert_eq!(got.len(), want.len(), "chunk {chunk}");
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(g.0, w.0, "chunk {chunk}");
                    assert_eq!(
                        g.1.map(f64::to_bits),
                        w.1.map(f64::to_bits),
                        "frame {} chunk {chunk} {diff:?}",
                        g.0
                    );
                }
            }
        }
    }
}
