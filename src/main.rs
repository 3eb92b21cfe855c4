//! calvin-tool: CALVIN dataset toolkit and log converter.
//!
//! Data flows one way: `source` (CALVIN npz) -> `model` (frames, episodes, annotations) ->
//! `sink` (Parquet) and `derive` (scene diffs). `cli` only parses flags and wires them up.

mod cli;
mod derive;
mod error;
mod model;
mod progress;
mod schema;
mod sink;
mod source;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "calvin-tool",
    version,
    about = "CALVIN dataset toolkit: inspect, validate and convert CALVIN to Parquet"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    Info(cli::info::Args),
    Validate(cli::validate::Args),
    Convert(cli::convert::Args),
    Dump(cli::dump::Args),
    Schema(cli::schema::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Info(a) => cli::info::run(a),
        Cmd::Validate(a) => cli::validate::run(a),
        Cmd::Convert(a) => cli::convert::run(a),
        Cmd::Dump(a) => cli::dump::run(a),
        Cmd::Schema(a) => cli::schema::run(a),
    };
    match r {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
