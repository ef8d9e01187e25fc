//! `experiment WHICH` (also reached as `flightctl experiment WHICH`): runs the write-up's
//! experiments and writes their figures and report sections.

use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "experiment", about = "The write-up's experiments as commands")]
struct Cli {
    #[command(flatten)]
    args: experiments::cli::ExperimentArgs,
}

fn main() {
    flightctl_logging();
    let cli = Cli::parse();
    if let Err(e) = experiments::cli::run(&cli.args) {
        eprintln!("experiment: error: {e:#}");
        std::process::exit(1);
    }
}

fn flightctl_logging() {
    let _ = std::env::var("RUST_LOG");
}
