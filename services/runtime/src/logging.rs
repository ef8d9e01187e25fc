//! Logging: `tracing` to stderr.

/// Installs the `tracing` subscriber (RUST_LOG, default `info`), writing to stderr.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // the recorder writes its .rrd without footer on purpose (bounded memory): rerun warns
    // about that on every run unless RUST_LOG asks for rerun's logs by name
    let asked = crate::settings::rust_log().is_some_and(|v| v.contains("re_log"));
    let filter = match "re_log_encoding=error".parse() {
        Ok(d) if !asked => filter.add_directive(d),
        _ => filter,
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}
