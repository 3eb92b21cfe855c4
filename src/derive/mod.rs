//! Values computed from the frame model.
pub mod pose;
pub mod scene_diff;
