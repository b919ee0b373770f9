//! The `dpvl` binary: parses the command line and reports errors without a panic.

use clap::Parser;

fn main() {
    let cli = dpvl::cli::Cli::parse();
    if let Err(e) = dpvl::cli::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
