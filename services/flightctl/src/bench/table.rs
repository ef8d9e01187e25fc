//! The bench's table: its rows, how values are formatted, and the Markdown text that is printed
//! and written.

use anyhow::Result;
use std::path::Path;

pub struct Row {
    pub name: String,
    pub value: String,
    pub note: String,
}

pub(super) fn row(name: &str, value: String, note: &str) -> Row {
    Row {
        name: name.into(),
        value,
        note: note.into(),
    }
}

/// p50, p99 and max of `v` (ns), in µs, halved when `half` (round trip / 2).
pub fn percentiles_us(v: &mut [u64], half: bool) -> [f64; 3] {
    if v.is_empty() {
        return [0.0; 3];
    }
    v.sort_unstable();
    let d = if half { 2e3 } else { 1e3 };
    let q = |p: f64| v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1] as f64 / d;
    [q(0.5), q(0.99), v[v.len() - 1] as f64 / d]
}

/// "p50 / p99 / max µs".
pub(super) fn fmt3(p: [f64; 3]) -> String {
    format!("{:.1} / {:.1} / {:.0} µs", p[0], p[1], p[2])
}

/// Prints the table with the `machine` it ran on and how long it took (`took_s`), and writes
/// it as a Markdown page to `out`.
pub(super) fn publish(rows: &[Row], machine: &str, took_s: u64, out: Option<&Path>) -> Result<()> {
    let mut table = String::from("| measure | value | note |\n|---|---|---|\n");
    for r in rows {
        table.push_str(&format!("| {} | {} | {} |\n", r.name, r.value, r.note));
    }
    let wall = format!("{} min {} s", took_s / 60, took_s % 60);
    println!("machine: {machine}; bench {wall}\n\n{table}");
    if let Some(path) = out {
        let text = format!(
            "# Benchmarks\n\nMeasured by `flightctl bench` (release build, {wall}) on: {machine}.\n\n{table}\n"
        );
        std::fs::write(path, text)?;
    }
    Ok(())
}
