//! The `calvin-tool` binary: parses the command line and runs one subcommand (see `cli/`).

use std::process::ExitCode;

use calvin_tool::cli;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "calvin-tool",
    version,
    about = "CALVIN dataset toolkit: inspect, validate and convert CALVIN to MCAP and Parquet"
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
    Windows(cli::windows::Args),
    Stats(cli::stats::Args),
    Split(cli::split::Args),
    Schema(cli::schema::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Info(a) => cli::info::run(a),
        Cmd::Validate(a) => cli::validate::run(a),
        Cmd::Convert(a) => cli::convert::run(a),
        Cmd::Dump(a) => cli::dump::run(a),
        Cmd::Windows(a) => cli::windows::run(a),
        Cmd::Stats(a) => cli::stats::run(a),
        Cmd::Split(a) => cli::split::run(a),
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
