//! Report sections and `REPORT.md`.

use std::path::PathBuf;

/// One line of the report's table: the write-up's number beside ours.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Row {
    pub quantity: String,
    pub writeup: String,
    pub ours: String,
    pub comment: String,
}

/// What one experiment adds to the report.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Section {
    /// Short id (`imu`, `identify`, ...), also the file stem of its section.
    pub id: String,
    pub title: String,
    pub rows: Vec<Row>,
    /// Markdown body: what was run, the numbers, what they mean.
    pub text: String,
    /// Figures (PNG), relative to the report folder.
    pub figures: Vec<PathBuf>,
}
