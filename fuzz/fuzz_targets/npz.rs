//! An `episode_*.npz`: our zip central-directory reader, every member's npy header, inflate,
//! and the frame model (what every command reads).
#![no_main]
use calvin_tool::source::calvin::npz::{Npz, KEYS};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = calvin_tool_fuzz_tmp("episode_0000000.npz");
    std::fs::write(&path, data).unwrap();
    if let Ok(mut z) = Npz::open(&path) {
        let _ = z.keys();
        let _ = z.members(&KEYS);
        for k in KEYS {
            let _ = z.member_header(k.name);
            let _ = z.check_key(k);
        }
        let _ = z.frame(0);
    }
});

fn calvin_tool_fuzz_tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("calvin-fuzz-npz-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}
