//! One `.npy` buffer: header (dtype, shape, order), then every typed view of its payload.
#![no_main]
use calvin_tool::source::calvin::npy::{header_len_from_preamble, parse_header, Npy};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = header_len_from_preamble(data);
    let _ = parse_header(data);
    if let Ok(n) = Npy::parse(data) {
        let _ = n.count();
        let _ = n.shape_str();
        let _ = n.to_f64();
        let _ = n.to_f32();
        let _ = n.to_i64();
        let _ = n.to_u8();
        let _ = n.pickle_body();
    }
});
