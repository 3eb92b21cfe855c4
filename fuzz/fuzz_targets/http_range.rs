//! libFuzzer target: `calvin_tool::fuzzing::http_range` (what it reads is documented there).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| calvin_tool::fuzzing::http_range(data));
