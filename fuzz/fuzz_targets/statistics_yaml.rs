//! The structural check of `statistics.yaml`.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = calvin_tool::source::calvin::side::statistics_yaml(data);
});
