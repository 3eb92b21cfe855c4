//! The `calvin-tool` binary: parses the command line and runs one subcommand (see `cli/`).

use std::process::ExitCode;

use calvin_tool::cli;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "calvin-tool",
    version,
    about = "CALVIN dataset toolkit: inspect, validate and verify CALVIN (folders or zip archives), convert it to MCAP, Parquet and LeRobot, cut windows, stats and few-shot splits, report, merge shards"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
    #[command(flatten)]
    reading: cli::Reading,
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
    Verify(cli::verify::Args),
}

/// How a shell reports a process that SIGPIPE ended (128 + 13), as `cat` and `grep` end.
const CLOSED_PIPE_EXIT: u8 = 141;

fn main() -> ExitCode {
    let cli = Cli::parse();
    // `info ... | head`: a command that only reads and prints ends as Unix tools do, by
    // SIGPIPE, silently. Commands that write OUT keep ignoring it (Rust's default), so a closed
    // pipe can never stop them inside a commit; their final print then ends them quietly below.
    if matches!(
        cli.cmd,
        Cmd::Info(_) | Cmd::Validate(_) | Cmd::Dump(_) | Cmd::Schema(_) | Cmd::Verify(_)
    ) {
        // SAFETY: restoring the default disposition of one signal, before any thread exists.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    let way_forward = way_forward(&cli.cmd);
    calvin_tool::cancel::install();
    // A panic anywhere is a bug: say so in one line, let the run unwind (its staging folder is
    // removed on the way) and exit 2 like any other error. (Nothing prints with `println!` or
    // `eprintln!`, which panic on a closed pipe: `say!` and `note!` instead.)
    std::panic::set_hook(Box::new(|info| {
        let text = calvin_tool::error::panic_text(info.payload());
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        calvin_tool::note!("error: internal error: {text}{at} (a bug; please report it)");
    }));
    let reading = cli.reading;
    let r = std::panic::catch_unwind(|| reading.options().and_then(|opts| run(cli.cmd, &opts)))
        .unwrap_or_else(|_| Ok(ExitCode::from(2)));
    // Everything the run made is cleaned up by now; a forced stop under way finishes first.
    calvin_tool::cancel::exiting();
    if cli::stdout_closed() {
        return ExitCode::from(CLOSED_PIPE_EXIT);
    }
    if let Some(sig) = calvin_tool::cancel::signal() {
        calvin_tool::note!("error: {}", calvin_tool::cancel::outcome(sig));
        return ExitCode::from(128 + sig as u8);
    }
    match r {
        Ok(code) => code,
        Err(mut e) => {
            let frame = e
                .path
                .as_ref()
                .and_then(|p| p.file_name())
                .is_some_and(|n| {
                    let n = n.to_string_lossy();
                    n.starts_with("episode_") && n.ends_with(".npz")
                });
            if let Some(hint) = way_forward.filter(|_| frame && !e.advised) {
                e.detail.push_str(hint);
            }
            calvin_tool::note!("error: {e}");
            ExitCode::from(2)
        }
    }
}

/// What a user can do about a broken frame file, by command: leave it out, or list them all.
fn way_forward(cmd: &Cmd) -> Option<&'static str> {
    const SKIP: &str = "; rerun with --skip-bad to leave the bad frames out, or run \
                        `calvin-tool validate DATASET` for every problem";
    const VALIDATE: &str = "; run `calvin-tool validate DATASET` for every problem";
    match cmd {
        Cmd::Convert(a) if !a.skip_bad => Some(SKIP),
        Cmd::Windows(a) if !a.skip_bad => Some(SKIP),
        Cmd::Stats(a) if !a.skip_bad => Some(SKIP),
        Cmd::Report(a) if !a.skip_bad => Some(SKIP),
        Cmd::Validate(_) => None,
        _ => Some(VALIDATE),
    }
}

/// Run `cmd`; the commands that read a DATASET read it with `read`.
fn run(cmd: Cmd, read: &calvin_tool::source::ReadOptions) -> calvin_tool::error::Result<ExitCode> {
    match cmd {
        Cmd::Info(a) => cli::info::run(a, read),
        Cmd::Validate(a) => cli::validate::run(a, read),
        Cmd::Convert(a) => cli::convert::run(a, read),
        Cmd::Dump(a) => cli::dump::run(a, read),
        Cmd::Windows(a) => cli::windows::run(a, read),
        Cmd::Stats(a) => cli::stats::run(a, read),
        Cmd::Split(a) => cli::split::run(a, read),
        Cmd::Merge(a) => cli::merge::run(a, read),
        Cmd::Report(a) => cli::report::run(a, read),
        Cmd::Schema(a) => cli::schema::run(a),
        Cmd::Verify(a) => cli::verify::run(a),
    }
}
