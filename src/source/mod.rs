//! Where frames come from: CALVIN's own npz layout (and, later, our MCAP).
pub mod calvin;
