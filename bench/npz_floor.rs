//! The benchmark's lower bound: open every `episode_*.npz` of a split and inflate the members a job
//! needs, in parallel (rayon, all cores), and nothing else: no npy parsing, no checks, no output.
//! It uses calvin-tool's own npz reader (few syscalls, zlib-rs), so the gap to a calvin-tool
//! command is what the command adds; `--zip-crate` reads through the `zip` crate instead, to show
//! what a generic zip reader costs on the same inflater.
//!
//!     cargo run --release --example npz_floor -- SPLIT_DIR state|images|all [--zip-crate]
//!
//! state: the four vectors (a state-only convert); images: those plus the four camera images
//! (convert --to mcap); all: every member (convert --to mcap --tactile).

#[cfg(feature = "zip-bound")]
use std::fs::File;
#[cfg(feature = "zip-bound")]
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use calvin_tool::source::calvin::archive::Archive;
use rayon::prelude::*;

const STATE: [&str; 4] = ["actions", "rel_actions", "robot_obs", "scene_obs"];
const CAMERAS: [&str; 4] = ["rgb_static", "rgb_gripper", "depth_static", "depth_gripper"];
const TACTILE: [&str; 2] = ["rgb_tactile", "depth_tactile"];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let zip_crate = args.iter().any(|a| a == "--zip-crate");
    let pos: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let (dir, job) = match pos.as_slice() {
        [d, j] => (PathBuf::from(d), j.as_str()),
        _ => {
            eprintln!("usage: npz_floor SPLIT_DIR state|images|all [--zip-crate]");
            std::process::exit(2);
        }
    };
    let members: Vec<&str> = match job {
        "state" => STATE.to_vec(),
        "images" => STATE.iter().chain(&CAMERAS).copied().collect(),
        "all" => STATE
            .iter()
            .chain(&CAMERAS)
            .chain(&TACTILE)
            .copied()
            .collect(),
        _ => {
            eprintln!("npz_floor: job must be state, images or all");
            std::process::exit(2);
        }
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "npz"))
        .collect();
    files.sort();
    let names: Vec<String> = members.iter().map(|m| m.to_string()).collect();
    let bytes: u64 = if zip_crate {
        zip_bound(&files, &names)
    } else {
        files.par_iter().map(|p| with_archive(p, &names)).sum()
    };
    println!("{} files, {bytes} bytes inflated", files.len());
}

fn with_archive(p: &Path, names: &[String]) -> u64 {
    let a = Archive::open(p).expect("open");
    let limit = u64::MAX;
    let wanted: Vec<_> = names
        .iter()
        .map(|n| (a.npy_entry(n).expect("member"), limit))
        .collect();
    let bufs = a.read_members(&wanted).expect("inflate");
    bufs.iter().map(|b| b.len() as u64).sum()
}

#[cfg(not(feature = "zip-bound"))]
fn zip_bound(_: &[PathBuf], _: &[String]) -> u64 {
    eprintln!("npz_floor: --zip-crate needs `--features zip-bound`");
    std::process::exit(2);
}

#[cfg(feature = "zip-bound")]
fn zip_bound(files: &[PathBuf], names: &[String]) -> u64 {
    files
        .par_iter()
        .map_init(Vec::new, |buf, p| with_zip_crate(p, names, buf))
        .sum()
}

#[cfg(feature = "zip-bound")]
fn with_zip_crate(p: &Path, names: &[String], buf: &mut Vec<u8>) -> u64 {
    let f = File::open(p).expect("open");
    let mut z = zip::ZipArchive::new(BufReader::new(f)).expect("zip");
    let mut n = 0;
    for m in names {
        buf.clear();
        z.by_name(&format!("{m}.npy"))
            .expect("member")
            .read_to_end(buf)
            .expect("inflate");
        n += buf.len() as u64;
    }
    n
}
