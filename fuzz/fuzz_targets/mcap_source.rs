//! Our MCAP read back as a source: open (summary, metadata, attachments) and every episode's
//! frames (chunks, CDR JointState decoding, frame order checks).
#![no_main]
use calvin_tool::source::Dataset;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let d = std::env::temp_dir().join(format!("calvin-fuzz-mcap-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("episode_0000000_0000001.mcap");
    std::fs::write(&p, data).unwrap();
    if let Ok(ds) = Dataset::open_lenient(&p) {
        for s in &ds.splits {
            for ep in &s.episodes {
                let _ = s.for_each_chunk(ep, |_| Ok(()));
            }
        }
    }
});
