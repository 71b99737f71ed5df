//! `ur2kid`: extract features, match photos, index and search collections, train the heads,
//! convert weights. `cli` reads the command line, `commands` runs each command, `files` reads
//! and writes.

mod cli;
mod commands;
mod files;

use std::process::ExitCode;

use cli::{Cli, Command, config_pairs, with_config_flags};
use commands::Pairs;
use ur2kid::Result;

/// Exit codes (docs/cli.md): 0 done; 2 an error, told in one line on stderr; 3 a batch
/// (`extract --out-dir`, `index`) finished its good inputs but some were bad, each told.
const EXIT_ERROR: u8 = 2;
const EXIT_SOME_BAD: u8 = 3;

fn main() -> ExitCode {
    ur2kid::backend::retain_freed_memory();
    // Said once the panic reaches `main`: one the library catches (a damaged store's) is not.
    std::panic::set_hook(Box::new(|info| {
        *LAST_PANIC.lock().unwrap_or_else(|e| e.into_inner()) = info.to_string();
    }));
    let matches = match with_config_flags(<Cli as clap::CommandFactory>::command()).try_get_matches() {
        Ok(m) => m,
        Err(e) => return usage_error(e),
    };
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => return usage_error(e),
    };
    let pairs = config_pairs(&matches);
    match std::panic::catch_unwind(|| run(cli, &pairs)) {
        Ok(Ok(0)) => ExitCode::SUCCESS,
        Ok(Ok(bad)) => {
            eprintln!("ur2kid: {bad} input{} could not be used (see above)", if bad == 1 { "" } else { "s" });
            ExitCode::from(EXIT_SOME_BAD)
        }
        Ok(Err(e)) => {
            eprintln!("ur2kid: {e}");
            ExitCode::from(EXIT_ERROR)
        }
        Err(_) => {
            eprintln!("ur2kid: internal error: {}", LAST_PANIC.lock().unwrap_or_else(|e| e.into_inner()));
            ExitCode::from(EXIT_ERROR)
        }
    }
}

static LAST_PANIC: std::sync::Mutex<String> = std::sync::Mutex::new(String::new());

/// Help and version as clap prints them; a wrong command line in one line, not a page of usage.
fn usage_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    if matches!(
        e.kind(),
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
    ) {
        e.exit();
    }
    let text = e.render().to_string();
    let first = text.lines().next().unwrap_or_default().trim_start_matches("error: ");
    eprintln!("ur2kid: {first} (ur2kid --help)");
    ExitCode::from(EXIT_ERROR)
}

/// Runs a command; returns how many inputs of a batch were bad.
fn run(cli: Cli, pairs: &Pairs) -> Result<usize> {
    match &cli.command {
        Command::Extract { paths, out_dir: Some(dir) } => commands::extract_batch(&cli, pairs, paths, dir),
        Command::Extract { paths, out_dir: None } => commands::extract_one(&cli, pairs, paths),
        Command::Match { a, b, json, viz, warp } => {
            commands::match_pair(&cli, pairs, (a, b), json.as_deref(), [viz.as_deref(), warp.as_deref()])
        }
        Command::Index { dirs, out, descriptor_bits, keypoints_kept } => {
            commands::index(&commands::load(&cli, pairs)?, dirs, out, (*descriptor_bits, *keypoints_kept))
        }
        Command::Export { index, out } => commands::export(index, out),
        Command::Search { index, query, top, rerank, json } => {
            commands::search(&cli, pairs, (index, query), (*top, *rerank), json.as_deref())
        }
        Command::Classify { image } => commands::classify(&cli, pairs, image),
        Command::Train(config) => commands::train(&cli, pairs, config),
        Command::Calibrate { data, out, log_dir, pairs: n, whiten } => {
            commands::calibrate(&cli, (data, out, log_dir), *n, *whiten)
        }
        Command::Convert { checkpoint, variant, out_dir } => commands::convert(checkpoint, variant, out_dir),
    }
}
