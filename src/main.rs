//! The `indoor-geonet` binary: parse, run, report the error chain, exit 2 on failure.

use clap::Parser;

fn main() {
    indoor_geonet::cpu::allocator::retain_freed_memory();
    let cli = indoor_geonet::cli::Cli::parse();
    if let Err(err) = indoor_geonet::cli::run(cli) {
        let mut message = format!("indoor-geonet: error: {err}");
        let mut source = std::error::Error::source(&err);
        while let Some(cause) = source {
            let text = cause.to_string();
            if !message.contains(&text) {
                message.push_str(&format!("\n  caused by: {text}"));
            }
            source = cause.source();
        }
        eprintln!("{message}");
        std::process::exit(2);
    }
}
