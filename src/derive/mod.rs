//! Values computed from the frame model.
pub mod defects;
pub mod features;
pub mod pose;
pub mod report;
pub mod scene_diff;
pub mod split;
pub mod stats;
pub mod windows;
