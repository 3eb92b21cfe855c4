//! Our Parquet output read back as a source. The input is a length-prefixed episodes.parquet
//! (u32 little-endian) followed by one frames part: both tables a reader trusts.
#![no_main]
use calvin_tool::source::Dataset;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 4 {
        return;
    }
    let n = (u32::from_le_bytes(data[..4].try_into().unwrap()) as usize).min(data.len() - 4);
    let (episodes, part) = data[4..].split_at(n);
    let d = std::env::temp_dir().join(format!("calvin-fuzz-parquet-{}", std::process::id()));
    let frames = d.join("parquet/frames/split=training");
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::write(d.join("parquet/episodes.parquet"), episodes).unwrap();
    std::fs::write(frames.join("part-00000.parquet"), part).unwrap();
    if let Ok(ds) = Dataset::open_lenient(&d) {
        for s in &ds.splits {
            for ep in &s.episodes {
                let _ = s.for_each_chunk(ep, |_| Ok(()));
            }
        }
    }
});
