//! The MCAP messages calvin-tool writes and reads back: topics, ROS 2 (CDR) vectors and
//! annotations. Foxglove's well-known protobuf messages come from the `foxglove` crate.
pub mod cdr;
pub mod scene;
pub mod topics;
