//! One module per subcommand; each opens with what it does and owns its flags.
pub mod convert;
pub mod dump;
pub mod info;
pub mod schema;
pub mod split;
pub mod stats;
pub mod validate;
pub mod windows;
