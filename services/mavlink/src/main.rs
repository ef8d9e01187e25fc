//! `quad-mavlink`: the MAVLink bridge process of a pipeline ([`quad_mavlink::run`]).

use clap::Parser;

fn main() {
    runtime::init_logging();
    let args = quad_mavlink::BridgeArgs::parse();
    if let Err(e) = quad_mavlink::run(&args) {
        eprintln!("quad-mavlink: error: {e:#}");
        std::process::exit(1);
    }
}
