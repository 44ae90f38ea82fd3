//! The `usview` binary: parse, dispatch, print errors on one line, map to an exit code.
use clap::Parser;

fn main() {
    let cli = usview::cli::Cli::parse();
    if let Err(e) = usview::cli::run(cli) {
        eprintln!("usview: error: {e:#}");
        std::process::exit(if usview::util::interrupted() { 130 } else { 1 });
    }
}
