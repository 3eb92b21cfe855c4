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
    Merge(cli::merge::Args),
    Report(cli::report::Args),
    Schema(cli::schema::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    calvin_tool::cancel::install();
    // A panic anywhere is a bug: say so in one line, let the run unwind (its staging folder is
    // removed on the way) and exit 2 like any other error.
    std::panic::set_hook(Box::new(|info| {
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!(
            "error: internal error: {}{at} (a bug; please report it)",
            calvin_tool::error::panic_text(info.payload())
        );
    }));
    let r = std::panic::catch_unwind(|| run(cli.cmd)).unwrap_or_else(|_| Ok(ExitCode::from(2)));
    if let Some(sig) = calvin_tool::cancel::signal() {
        eprintln!("error: {}", calvin_tool::cancel::outcome(sig));
        return ExitCode::from(128 + sig as u8);
    }
    match r {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

fn run(cmd: Cmd) -> calvin_tool::error::Result<ExitCode> {
    match cmd {
        Cmd::Info(a) => cli::info::run(a),
        Cmd::Validate(a) => cli::validate::run(a),
        Cmd::Convert(a) => cli::convert::run(a),
        Cmd::Dump(a) => cli::dump::run(a),
        Cmd::Windows(a) => cli::windows::run(a),
        Cmd::Stats(a) => cli::stats::run(a),
        Cmd::Split(a) => cli::split::run(a),
        Cmd::Merge(a) => cli::merge::run(a),
        Cmd::Report(a) => cli::report::run(a),
        Cmd::Schema(a) => cli::schema::run(a),
    }
}
