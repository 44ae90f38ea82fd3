//! The `usview` binary: parse, dispatch, print errors on one line, map to an exit code.
use clap::Parser;

fn main() {
    // before the first large allocation: a frame loop keeps its pages (src/util/alloc.rs)
    usview::util::alloc::keep_freed_pages();
    // A bug must still end in one readable line, not a backtrace dump (RUST_BACKTRACE=1 keeps
    // the full report for developers).
    if std::env::var_os("RUST_BACKTRACE").is_none() {
        std::panic::set_hook(Box::new(|info| {
            let at = info
                .location()
                .map(|l| format!(" at {}:{}", l.file(), l.line()))
                .unwrap_or_default();
            eprintln!(
                "usview: internal error{at}: {} (please report it with the command line)",
                usview::util::panic_message(info.payload())
            );
        }));
    }
    let cli = usview::cli::Cli::parse();
    match std::panic::catch_unwind(|| usview::cli::run(cli)) {
        Ok(Ok(())) => {}
        Ok(Err(e)) => {
            eprintln!("usview: error: {e:#}");
            std::process::exit(if usview::util::interrupted() { 130 } else { 1 });
        }
        Err(_) => std::process::exit(101),
    }
}
