//! The strict unpickler behind CALVIN's object `.npy` side files.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = calvin_tool::source::calvin::pickle::loads(data);
});
