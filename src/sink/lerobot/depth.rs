//! Depth cameras as LeRobot stores depth (`--depth`): upstream's `DepthEncoderConfig` and
//! `quantize_depth` (huggingface/lerobot `datasets/depth_utils.py`, `configs/video.py`, v0.6).
//!
//! A depth map in metres becomes 12-bit codes, logarithmic: `code = rint((ln(d + shift) - ln(min +
//! shift)) / (ln(max + shift) - ln(min + shift)) * 4095)`, clipped to 0..4095, with upstream's
//! defaults min 0.01 m, max 10 m, shift 3.5 m; the codes go to HEVC Main 12 (`libx265`,
//! `gray12le`, lossless), so a decoded frame holds exactly the codes, and LeRobot's reader turns
//! them back into depth (`depth_unit` "m": CALVIN's depth is float32 metres). The arithmetic is
//! numpy's: float32, as upstream computes it.

use serde_json::{json, Value};

pub const DEPTH_MIN: f64 = 0.01;
pub const DEPTH_MAX: f64 = 10.0;
pub const SHIFT: f64 = 3.5;
pub const QMAX: u16 = 4095;
/// The codes' pixel format and the encoder (upstream's depth defaults).
pub const PIX_FMT: &str = "gray12le";
pub const CODEC: &str = "libx265";

fn logs() -> (f32, f32) {
    let lo = (DEPTH_MIN + SHIFT).ln();
    let hi = (DEPTH_MAX + SHIFT).ln();
    (lo as f32, (hi - lo) as f32)
}

/// A depth in metres as its 12-bit code (float32 arithmetic, as numpy does it).
pub fn quantize(d: f32) -> u16 {
    let (lo, span) = logs();
    let norm = ((d + SHIFT as f32).ln() - lo) / span;
    let q = (norm * QMAX as f32).round_ties_even();
    if q.is_nan() {
        0
    } else {
        q.clamp(0.0, QMAX as f32) as u16
    }
}

/// The depth (metres) a code stands for: upstream's dequantization.
pub fn dequantize(code: u16) -> f64 {
    let lo = (DEPTH_MIN + SHIFT).ln();
    let scale = ((DEPTH_MAX + SHIFT).ln() - lo) / QMAX as f64;
    (code as f64 * scale + lo).exp() - SHIFT
}

/// The largest error of a decoded depth inside [min, max]: half a code, at the far end.
#[cfg(test)]
pub fn bound_m() -> f64 {
    dequantize(QMAX) - dequantize(QMAX - 1)
}

/// The depth fields of a video feature's `info` (what LeRobot's reader dequantizes with).
pub fn info(mut v: Value) -> Value {
    if let Some(m) = v.as_object_mut() {
        m.remove("video.is_depth_map");
        m.insert("video.channels".into(), json!(1));
        m.insert("video.depth_min".into(), json!(DEPTH_MIN));
        m.insert("video.depth_max".into(), json!(DEPTH_MAX));
        m.insert("video.shift".into(), json!(SHIFT));
        m.insert("video.use_log".into(), json!(true));
        m.insert("is_depth_map".into(), json!(true));
        m.insert("depth_unit".into(), json!("m"));
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Codes cover the range monotonically; a depth comes back within half a step.
    #[test]
    fn depth_round_trips_within_half_a_code() {
        assert_eq!(quantize(DEPTH_MIN as f32), 0);
        assert_eq!(quantize(DEPTH_MAX as f32), QMAX);
        assert_eq!(quantize(0.0), 0);
        assert_eq!(quantize(50.0), QMAX);
        let mut prev = 0;
        for i in 0..10_000 {
            let d = 0.01 + i as f32 * 0.000999;
            let q = quantize(d);
            assert!(q >= prev);
            prev = q;
            assert!(
                (dequantize(q) - d as f64).abs() <= bound_m() / 2.0 + 1e-6,
                "{d} {q}"
            );
        }
    }
}
