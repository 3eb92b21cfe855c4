//! libFuzzer target: `calvin_tool::fuzzing::merge_npy` (what it reads is documented there).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| calvin_tool::fuzzing::merge_npy(data));
