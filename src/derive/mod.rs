//! Values computed from the frame model.
pub mod scene_diff;
