//! One entry point per fuzz target (fuzz/fuzz_targets/*.rs call these; so do the regression
//! tests in tests/fuzz_regressions.rs, on every input the fuzzer ever found). Each takes arbitrary
//! bytes and must return, never panic, hang or allocate what a lying length claims.
#![doc(hidden)]

use std::path::{Path, PathBuf};

use crate::source::calvin::npy::{header_len_from_preamble, parse_header, Npy};
use crate::source::calvin::npz::{Npz, KEYS};
use crate::source::calvin::{pickle, side};
use crate::source::{Dataset, ReadOptions};

/// A per-process scratch folder for the targets that read files.
fn scratch(what: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("calvin-fuzz-{what}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("scratch folder");
    d
}

/// Removes this process's scratch folders: a libFuzzer run exits without unwinding, so fuzz/run.sh
/// points TMPDIR at a folder it removes; the regression test calls this when it is done.
pub fn remove_scratch() {
    let suffix = format!("-{}", std::process::id());
    if let Ok(rd) = std::fs::read_dir(std::env::temp_dir()) {
        for e in rd.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.starts_with("calvin-fuzz-") && name.ends_with(&suffix) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

/// An `episode_*.npz`: our zip central-directory reader, every member's npy header, inflate,
/// and the frame model.
pub fn npz(data: &[u8]) {
    let path = scratch("npz").join("episode_0000000.npz");
    std::fs::write(&path, data).expect("scratch write");
    if let Ok(mut z) = Npz::open(&path) {
        let _ = z.keys();
        let _ = z.members(&KEYS);
        for k in KEYS {
            let _ = z.member_header(k.name);
            let _ = z.check_key(k);
        }
        let _ = z.frame(0);
    }
}

/// One `.npy` buffer: header, then every typed view of its payload.
pub fn npy(data: &[u8]) {
    let _ = header_len_from_preamble(data);
    let _ = parse_header(data);
    if let Ok(n) = Npy::parse(data) {
        let _ = n.header.count();
        let _ = n.header.shape_str();
        let _ = n.header.item_size();
        let _ = n.to_f64();
        let _ = n.to_f32();
        let _ = n.to_i64();
        let _ = n.to_u8();
        let _ = n.pickle_body();
    }
}

/// The strict unpickler.
pub fn pickle(data: &[u8]) {
    let _ = pickle::loads(data);
}

/// Every side-file reader on the same bytes.
pub fn side_files(data: &[u8]) {
    let p = Path::new("side.npy");
    let _ = side::ep_start_end_ids(p, data.to_vec());
    let _ = side::ep_lens(p, data.to_vec());
    let _ = side::scene_info(p, data.to_vec());
    let _ = side::auto_lang_ann(p, data.to_vec());
    let _ = side::task_embeddings(p, data.to_vec());
}

pub fn statistics_yaml(data: &[u8]) {
    let _ = side::statistics_yaml(data);
}

fn read_everything(root: &Path) {
    if let Ok(ds) = Dataset::open_lenient(root, &ReadOptions::default()) {
        for s in &ds.splits {
            for ep in &s.episodes {
                let _ = s.for_each_chunk(ep, |_| Ok(()));
            }
        }
    }
}

/// Our MCAP as a source: open (summary, metadata, attachments) and every episode's frames.
pub fn mcap_source(data: &[u8]) {
    let p = scratch("mcap").join("episode_0000000_0000001.mcap");
    std::fs::write(&p, data).expect("scratch write");
    read_everything(&p);
}

/// Our Parquet as a source: a u32-LE-length-prefixed episodes.parquet, then one frames part.
pub fn parquet_source(data: &[u8]) {
    if data.len() < 4 {
        return;
    }
    let n = (u32::from_le_bytes(data[..4].try_into().unwrap()) as usize).min(data.len() - 4);
    let (episodes, part) = data[4..].split_at(n);
    let d = scratch("parquet");
    let frames = d.join("parquet/frames/split=training");
    std::fs::create_dir_all(&frames).expect("scratch folder");
    std::fs::write(d.join("parquet/episodes.parquet"), episodes).expect("scratch write");
    std::fs::write(frames.join("part-00000.parquet"), part).expect("scratch write");
    read_everything(&d);
}

/// A fuzz target's entry point.
pub type Target = fn(&[u8]);

/// The targets by name (fuzz/Cargo.toml's bins, fuzz/regressions/<name>/).
pub const TARGETS: [(&str, Target); 11] = [
    ("npz", npz),
    ("npy", npy),
    ("pickle", pickle),
    ("side_files", side_files),
    ("statistics_yaml", statistics_yaml),
    ("mcap_source", mcap_source),
    ("parquet_source", parquet_source),
    ("zip_archive", zip_archive),
    ("zip_stream", zip_stream),
    ("merge_npy", merge_npy),
    ("http_range", http_range),
];

/// A server's answer to range requests, as `source::http` parses it: the first line a
/// `Content-Range` value, the second a `Content-Type`, the rest a `multipart/byteranges` body.
/// Every part found must lie inside the body and be as long as its range says.
pub fn http_range(data: &[u8]) {
    use crate::source::http::range;
    let mut it = data.splitn(3, |&b| b == b'\n');
    let cr = String::from_utf8_lossy(it.next().unwrap_or_default()).into_owned();
    let ct = String::from_utf8_lossy(it.next().unwrap_or_default()).into_owned();
    let body = it.next().unwrap_or_default();
    if let Ok(r) = range::parse_content_range(&cr) {
        if let Some((a, b)) = r.range {
            assert!(a <= b && r.total.is_none_or(|t| b < t));
        }
    }
    let boundary = range::byteranges_boundary(&ct).unwrap_or("00000000000000000036");
    if let Ok(parts) = range::parse_byteranges(body, boundary) {
        for p in parts {
            assert!(p.data.end <= body.len());
            assert_eq!(p.data.len() as u64, p.last - p.first + 1);
        }
    }
}

/// A shard's `.npy` as `merge` reads it: the one checked header parser, the table layout
/// against the file's length (no products of its own), the shard-to-shard table comparison,
/// and its rows read back.
pub fn merge_npy(data: &[u8]) {
    let path = scratch("merge").join("labeled.npy");
    std::fs::write(&path, data).expect("scratch write");
    crate::pipeline::merge::read_shard_npy(&path);
}

/// A CALVIN release archive: the central directory (or, without one, the local-header scan),
/// the index, every member read back (side files, frames through their npz), the CRC check of
/// `verify`, and the dataset built from it, every frame read.
pub fn zip_archive(data: &[u8]) {
    use crate::source::zip::Zip;
    let path = scratch("zip").join("task_D_D.zip");
    std::fs::write(&path, data).expect("scratch write");
    if let Ok(z) = Zip::open(&path) {
        for m in 0..z.members.len().min(64) as u32 {
            let _ = z.read(m, 1 << 20);
            let _ = z.npz(m);
        }
        let _ = z.check_members(&|_| ());
        let _ = z.names();
    }
    if let Ok(z) = crate::source::zip::open_archive(&path) {
        let t = crate::source::calvin::Tree::Zip(z);
        if let Ok(ds) = crate::source::calvin::open_archive(&t, None, &ReadOptions::default()) {
            read_dataset(&ds);
        }
    }
}

/// The same bytes arriving through a pipe (DATASET `-`): the streaming scan, data descriptors,
/// the state rows kept, and the dataset built from them.
pub fn zip_stream(data: &[u8]) {
    use crate::source::calvin::Tree;
    use crate::source::zip::stream;
    let root = Path::new("<stdin>");
    let opts = ReadOptions {
        quiet: true,
        ..ReadOptions::default()
    };
    if let Ok(s) = stream::read(data, root, &opts) {
        let t = Tree::Stream(std::sync::Arc::new(s));
        if let Ok(ds) = crate::source::calvin::open_archive(&t, None, &opts) {
            read_dataset(&ds);
        }
    }
}

fn read_dataset(ds: &Dataset) {
    for s in &ds.splits {
        for ep in s.episodes.iter().take(8) {
            let _ = s.for_each_chunk(ep, |_| Ok(()));
        }
    }
}
